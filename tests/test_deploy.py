"""deploy-sim: the policy server/client interface, the control loop and its rerun recording."""

from __future__ import annotations

import numpy as np
import pytest

from fakes import Ticks
from geosem_common.policy import EXPERT
from geosem_common.schema import ACTION_DIM, CAMERAS, CLASS_NAMES
from sim.deploy import DeployLogger, run_deploy
from sim.policy_server import PolicyServer, handle
from sim.seeds import episode_seed

TASK = "easy-pick"


@pytest.fixture(autouse=True)
def _egl(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")


class ReachPolicy:
    """A deterministic stand-in for a trained policy: depends on the whole observation.

    Its chunk moves the TCP towards a point derived from the images and the state, so a chunk
    that went through the socket with a damaged observation would differ.
    """

    chunk_size = 12

    def __init__(self, gain: float = 0.5):
        self.gain = gain
        self.calls = 0
        self.seed = None

    def reset(self, seed: int | None = None):
        self.calls = 0
        self.seed = seed

    def act(self, obs):
        self.calls += 1
        ee = np.asarray(obs["ee_pos"], np.float64)
        shade = np.asarray(obs["third_rgb"], np.float64).mean((0, 1)) / 255.0 - 0.5  # (3,)
        depth = float(np.asarray(obs["wrist_depth"]).mean())
        target = ee + 0.02 * shade + 0.001 * depth + 0.001 * len(obs["instruction"])
        steps = np.linspace(1.0 / self.chunk_size, 1.0, self.chunk_size)[:, None]  # (n, 1)
        chunk = np.zeros((self.chunk_size, ACTION_DIM), np.float32)
        chunk[:, :3] = ee + self.gain * steps * (target - ee)
        chunk[:, 3:9] = obs["ee_rot6d"]
        chunk[:, 9] = float(self.calls % 2)
        H = np.asarray(obs["third_depth"]).shape[0]
        self.last_aux = {"depth": np.full((2, H, H), depth, np.float32), "seg": np.ones((2, H, H), np.uint8)}
        return chunk


class TimedReachPolicy(ReachPolicy):
    """ReachPolicy in a server process whose clock is a FakeClock (below) that only its act moves,
    by `cost` seconds: what the server measures inside the policy is then known exactly."""

    cost = 0.25

    def __init__(self):
        super().__init__()
        from types import SimpleNamespace

        from sim import policy_server

        self.clock = FakeClock()
        policy_server.time = SimpleNamespace(perf_counter=self.clock)  # the process is the server's alone

    def act(self, obs):
        self.clock.now += self.cost
        return super().act(obs)


class BrokenFactory:
    def __call__(self):
        raise ValueError("checkpoint /nowhere does not exist")


def _observation(seed_index: int = 0, resolution: int = 32):
    from sim.env import make_env

    env = make_env(TASK, resolution=resolution)
    return env.reset(episode_seed(0, seed_index, "eval"))


@pytest.mark.slow
def test_server_and_client_agree_on_a_chunk(monkeypatch):
    from sim import policy_server

    obs = _observation()
    direct = ReachPolicy().act(obs)
    with PolicyServer(TimedReachPolicy) as server:
        client = server.client(timeout_s=60)
        assert client.info["class"] == "TimedReachPolicy" and client.info["chunk_size"] == 12
        client.reset(seed=7)
        monkeypatch.setattr(policy_server, "time", Ticks(tick=0.5))  # the client's clock, in this process
        served = client.act(obs)
        assert served.dtype == np.float32 and served.shape == (12, ACTION_DIM)  # the whole chunk
        np.testing.assert_array_equal(served, direct)
        assert client.last_aux["depth"].shape == (2, 32, 32)
        # the reply's latency is the server's time inside the policy; the round trip, the client's
        # own clock from the request sent to the reply read
        assert client.last_latency_s == TimedReachPolicy.cost and client.last_roundtrip_s == 0.5
        # The server keeps the policy's state between requests, like an in-process policy.
        np.testing.assert_array_equal(client.act(obs)[:, 9], np.zeros(12))  # second call: calls % 2 == 0
        other = client.act(_observation(1))
        assert not np.array_equal(other[:, :3], direct[:, :3])


def test_server_reports_a_failing_policy_as_its_own_exception():
    with pytest.raises(ValueError, match="does not exist"):
        PolicyServer(BrokenFactory(), start_timeout_s=60).start()


def test_stop_ends_a_server_held_by_a_connection_that_never_finishes_its_handshake():
    """A client interrupted while it connected leaves its socket open (the traceback holds it) and
    the server waiting in that handshake: the close request could never be served, and stop()
    (which deploy-sim runs on its way out of a SIGTERM) must still end the server."""
    import socket
    import threading

    server = PolicyServer(ReachPolicy).start()
    process = server.process
    stuck = socket.create_connection(server.address)  # connected, never answers the challenge
    try:
        stopping = threading.Thread(target=server.stop, kwargs={"timeout_s": 1.0}, daemon=True)
        stopping.start()
        stopping.join(30)
        assert not stopping.is_alive(), "stop() waited on a server that cannot answer"
        assert not process.is_alive() and server.process is None
    finally:
        stuck.close()
        if process.is_alive():
            process.kill()


def test_server_rejects_unknown_requests_and_clients_without_the_key():
    reply = handle(ReachPolicy(), {"op": "teleport"})
    assert not reply["ok"] and "unknown request 'teleport'" in reply["error"]
    reply = handle(ReachPolicy(), {"op": "act", "obs": {}})  # an observation without keys
    assert not reply["ok"] and "KeyError" in reply["error"]
    from multiprocessing import AuthenticationError
    from multiprocessing.connection import Client

    with PolicyServer(ReachPolicy) as server:
        with pytest.raises(AuthenticationError):
            Client(server.address, authkey=b"not the key")
        # the server survives the intruder and still answers its own client
        assert server.client(timeout_s=60).info["class"] == "ReachPolicy"


def _entities(path):
    from rerun.chunk import RrdReader

    chunks = RrdReader(str(path)).stream().to_chunks()
    rows: dict[str, int] = {}
    columns: dict[str, set] = {}
    for c in chunks:
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
        columns.setdefault(c.entity_path, set()).update(c.to_record_batch().schema.names)
    return rows, columns, chunks


def test_deploy_recording_has_the_expected_entities(tmp_path):
    rrd = tmp_path / "deploy.rrd"
    logger = DeployLogger(str(rrd))
    clock = Ticks(tick=0.01)
    with PolicyServer(ReachPolicy) as server:
        client = server.client(timeout_s=60)
        report = run_deploy(TASK, "base", episode_seed(0, 0, "eval"), client, n_action_steps=4,
                            logger=logger, resolution=32, max_steps=6, realtime=False, clock=clock)
    logger.close()
    assert report.steps == 6 and not report.success and report.failure == "step limit (6) reached"
    assert len(report.roundtrip_s) == 2  # 4 + 2 actions: two requests (the warm-up not counted)
    # the warm-up request, timed by the loop's clock: one reading before it, one after
    assert report.warmup_s == pytest.approx(0.01) and report.roundtrip_s == pytest.approx([0.01, 0.01])

    rows, columns, chunks = _entities(rrd)
    for cam in CAMERAS:
        for mod in ("rgb", "depth", "seg"):
            assert rows[f"/world/{cam}/{mod}"] == 7  # the first observation + one per step
        assert any("Pinhole" in name for name in columns[f"/world/{cam}"])
        assert any("Transform3D" in name for name in columns[f"/world/{cam}"])
    assert "DepthImage:meter" in columns["/world/third/depth"]
    assert "SegmentationImage:buffer" in columns["/world/wrist/seg"]
    assert "LineStrips3D:strips" in columns["/world/tcp_path"] and rows["/world/tcp"] == 7
    assert rows["/world/action_chunk"] == 2 and "Points3D:positions" in columns["/world/action_chunk/points"]
    assert rows["/action/gripper"] == 6 and rows["/state/gripper_opening/0"] == 7
    assert rows["/plots/latency_ms/end_to_end"] == 2 and rows["/plots/latency_ms/inference"] == 2
    for k in (1, 2):
        assert rows[f"/predictions/future_{k}/depth"] == 2 and rows[f"/predictions/future_{k}/seg"] == 2
    # The class table reaches the viewer: every class name is in the annotation context.
    root = next(c for c in chunks if c.entity_path == "/" and "AnnotationContext:context" in c.to_record_batch().schema.names)
    context = str(root.to_record_batch().column("AnnotationContext:context").to_pylist())
    assert all(name in context for name in CLASS_NAMES)


class FakeClock:
    """Time that passes only when the loop sleeps or a policy says it computed: the pacing is then
    a fact about the loop's arithmetic, not about how fast this machine runs the simulator."""

    def __init__(self):
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


class SlowPolicy:
    """Holds the arm still with chunks of 4 and takes `cost` seconds of the fake clock per call."""

    def __init__(self, clock: FakeClock, cost: float):
        self.clock, self.cost = clock, cost

    def reset(self):
        pass

    def act(self, obs):
        self.clock.now += self.cost
        chunk = np.zeros((4, ACTION_DIM), np.float32)
        chunk[:, :3], chunk[:, 3:9] = obs["ee_pos"], obs["ee_rot6d"]
        return chunk


def test_deploy_sleeps_the_rest_of_each_control_period():
    clock = FakeClock()
    report = run_deploy(TASK, "base", episode_seed(0, 2, "eval"), SlowPolicy(clock, 0.03), n_action_steps=4,
                        resolution=32, max_steps=8, clock=clock, sleep=clock.sleep)
    assert report.steps == 8 and report.warmup_s == pytest.approx(0.03)
    # A tick that asks the policy (steps 0 and 4) sleeps what is left of its 0.1 s; the others all of it.
    assert clock.sleeps == pytest.approx([0.07, 0.1, 0.1, 0.1, 0.07, 0.1, 0.1, 0.1])
    assert report.periods_s == pytest.approx([0.1] * 7) and report.tick_error_s == pytest.approx([0.0] * 8)
    assert report.roundtrip_s == pytest.approx([0.03, 0.03]) and report.overruns == 0
    s = report.summary()
    assert s["requests"] == 2 and s["period_jitter_ms"]["max"] == pytest.approx(0.0, abs=1e-9)
    text = report.format()
    assert "end-to-end latency" in text and "jitter" in text


def test_deploy_restarts_the_schedule_after_an_overrun():
    clock = FakeClock()
    report = run_deploy(TASK, "base", episode_seed(0, 2, "eval"), SlowPolicy(clock, 0.25), n_action_steps=4,
                        resolution=32, max_steps=5, warmup=False, clock=clock, sleep=clock.sleep)
    # A 0.25 s request makes its tick late by more than a period: no burst of catch-up ticks, the
    # schedule starts again from then (no sleep), and the ticks after it keep the period again.
    assert report.overruns == 2 and report.steps == 5
    assert clock.sleeps == pytest.approx([0.1, 0.1, 0.1])
    assert report.periods_s == pytest.approx([0.25, 0.1, 0.1, 0.1])


def test_deploy_without_realtime_never_sleeps():
    clock = FakeClock()
    report = run_deploy(TASK, "base", episode_seed(0, 2, "eval"), EXPERT, resolution=32, max_steps=4,
                        realtime=False, clock=clock, sleep=clock.sleep)
    assert report.steps == 4 and clock.sleeps == [] and report.overruns == 0


def test_an_unpaced_loop_reports_its_tick_times_and_no_jitter_or_overruns():
    """The policy that overran the schedule twice above, unpaced: its 0.25 s ticks are what the
    loop took, not lateness against 10 Hz, so the report gives them as such."""
    clock = FakeClock()
    report = run_deploy(TASK, "base", episode_seed(0, 2, "eval"), SlowPolicy(clock, 0.25), n_action_steps=4,
                        resolution=32, max_steps=5, warmup=False, realtime=False, clock=clock, sleep=clock.sleep)
    assert clock.sleeps == [] and report.overruns == 0 and not report.paced
    assert report.periods_s == pytest.approx([0.25, 0.0, 0.0, 0.0])
    s = report.summary()
    assert s["paced"] is False and s["period_jitter_ms"] is None and s["overruns"] is None
    assert s["tick_ms"]["max"] == pytest.approx(250.0)
    text = report.format()
    assert "jitter median" not in text and "overrun ticks" not in text
    assert ("  loop not paced (--no-realtime): ticks took median 0.0 ms, p95 212.5 ms; no period jitter or "
            "overruns to report against 10 Hz") in text.splitlines()


def test_cli_deploy_sim_expert_writes_a_recording(tmp_path):
    from typer.testing import CliRunner

    from geosem_cli.main import app

    rrd = tmp_path / "run.rrd"
    res = CliRunner().invoke(app, ["deploy-sim", "--policy", "expert", "--task", TASK, "--max-steps", "3",
                                   "--resolution", "32", "--no-realtime", "--rrd", str(rrd)])
    assert res.exit_code == 0, res.output
    assert "after 3 steps" in res.output and "latency" in res.output and rrd.stat().st_size > 0
    assert "loop not paced (--no-realtime)" in res.output and "jitter median" not in res.output
    rows, _, _ = _entities(rrd)
    assert rows["/world/third/rgb"] == 4


def test_the_policy_and_the_simulation_share_the_cores_without_oversubscribing():
    from sim.deploy import split_cores

    assert split_cores(None, cores=2) == (1, 1)
    assert split_cores(None, cores=16) == (15, 1)
    assert split_cores(3, cores=8) == (3, 5)  # the user's count is kept, the simulation gets the rest
    for cores in range(2, 33):
        assert sum(split_cores(None, cores=cores)) == cores


def test_ctrl_c_is_left_to_the_parent_and_a_server_dies_with_it():
    """Ctrl-C reaches the whole process group: the server must not print a traceback of its own
    (the parent stops it), and a server whose parent was killed must exit."""
    import os
    import signal
    import subprocess
    import sys

    from fakes import wait_until

    with PolicyServer(ReachPolicy) as server:
        os.kill(server.process.pid, signal.SIGINT)
        client = server.client(timeout_s=60)  # still answering: the signal was ignored
        assert client.info["class"] == "ReachPolicy"
    code = ("import time; from sim.policy_server import PolicyServer; from test_deploy import ReachPolicy; "
            "s = PolicyServer(ReachPolicy).start(); print(s.process.pid, flush=True); time.sleep(600)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              cwd=os.path.dirname(__file__))
    child = int(parent.stdout.readline())
    parent.kill()
    parent.wait()

    def state() -> str:
        try:
            return open(f"/proc/{child}/stat").read().rsplit(")", 1)[1].split()[0]
        except OSError:
            return "gone"

    assert wait_until(lambda: state() in ("gone", "Z"), 60), state()  # exited (60 s: a bound, not a pace)
    assert b"Traceback" not in parent.stderr.read()
