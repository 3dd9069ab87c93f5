"""Deployment on the simulated robot: a fixed-rate control loop driving a policy over a socket.

The loop is the one a real robot would run (the simulator stands in for the robot and its
cameras): every tick of the task's control rate (10 Hz) it takes the next action from the current
chunk, or, when the chunk is used up, sends the observation to the policy server and waits for a
new chunk; then it applies the action and sleeps until the next tick. The policy runs in its own
process (`sim.policy_server`), so the same client loop could talk to a policy on another machine.

Measured per episode: the end-to-end latency of each request (observation sent -> chunk
received), the policy's own inference time, and the loop's jitter (tick start times against the
ideal schedule). Everything is logged to a rerun recording (`DeployLogger`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geosem_common.lifetime import remove_stale_partials
from geosem_common.outputs import write_atomic
from geosem_common.policy import reset_policy
from geosem_common.schema import CAMERAS, CLASS_NAMES, DEFAULT_RESOLUTION, GEOSEM
from sim.env import CONTROL_HZ, make_env
from sim.loop import LoopHooks, run_loop
from sim.policy_server import limit_threads
from sim.visualize import log_action, log_cameras, log_class_table, log_observation

# --------------------------------------------------------------------------------------------
# rerun logging


class DeployLogger:
    """Writes one deployment episode to a rerun recording.

    Observations go through `sim.visualize` (the same layout and class colours as `geosem
    dataset view`); the deploy-specific entities are added here. Timelines: "step" (control
    tick) and "time" (simulated seconds).

        world/<cam> (Transform3D; Pinhole, static)                     every tick (the wrist moves)
        world/<cam>/rgb, world/<cam>/depth, world/<cam>/seg            every tick
        world/tcp (Points3D), world/tcp_path (LineStrips3D)            every tick
        world/action_chunk (LineStrips3D), world/action_chunk/points   each new chunk
        action/<component> (Scalars; action/gripper = the command)     every tick
        state/<key>/<i> (Scalars; e.g. state/gripper_opening/0)        every tick
        plots/latency_ms/end_to_end, plots/latency_ms/inference        each new chunk
        plots/loop_period_ms                                           every tick
        predictions/future_<k>/depth, predictions/future_<k>/seg       each new chunk, when the
                                                                       policy has its aux heads
    The annotation context (class id -> name, colour) is logged once at the root, so every
    segmentation image, observed or predicted, shows class names. Images sit under their camera's
    pinhole, so the 3D view shows each camera's frustum with its image in the robot's base frame.
    """

    def __init__(self, rrd: str | None = None, spawn: bool = False, application_id: str = "geosem_deploy"):
        import rerun as rr  # heavy (about a second to import), and only needed for a recording

        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        sinks = []
        self.rrd = Path(rrd) if rrd is not None else None
        self._stream = None
        if rrd is not None:
            remove_stale_partials(self.rrd)  # what killed deployments to this path (earlier versions) left
            # Held in memory and written by close(): a killed run leaves no .rrd, and a full disk is
            # an OSError here (rerun's FileSink only logs it, and its flush then waits forever).
            self._stream = self.rec.binary_stream()
            sinks.append(self._stream)
        if spawn:
            rr.spawn(connect=False)  # start a viewer; a GrpcSink then streams to it
            sinks.append(rr.GrpcSink())
        self.enabled = bool(sinks)
        if self.enabled:
            self.rec.set_sinks(*sinks)
        self.path: list[np.ndarray] = []
        self.intrinsics: dict[str, np.ndarray] = {}
        self._cameras_logged = False

    def start(self, task: str, scene: str, seed: int, instruction: str, policy: str, intrinsics=None,
              class_names: tuple[str, ...] = CLASS_NAMES) -> None:
        if not self.enabled:
            return
        rr = self.rr
        self.intrinsics = {c: np.asarray(k, np.float64) for c, k in (intrinsics or {}).items()}
        log_class_table(self.rec, names=class_names)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # robot base frame
        text = f"task: {task}  scene: {scene}  seed: {seed}\npolicy: {policy}\ninstruction: {instruction}"
        self.rec.log("episode", rr.TextDocument(text), static=True)

    def _time(self, step: int, hz: float) -> None:
        self.rec.set_time("step", sequence=step)
        self.rec.set_time("time", duration=step / hz)

    def observation(self, step: int, hz: float, obs: dict) -> None:
        if not self.enabled:
            return
        rr = self.rr
        if not self._cameras_logged and self.intrinsics:
            first = next(c for c in CAMERAS if f"{c}_rgb" in obs)
            log_cameras(self.rec, self.intrinsics, obs[f"{first}_rgb"].shape[:2], prefix="world")
            self._cameras_logged = True
        self._time(step, hz)
        log_observation(self.rec, obs, prefix="world")
        self.path.append(np.asarray(obs["ee_pos"], np.float32))
        if len(self.path) >= 2:
            self.rec.log("world/tcp_path", rr.LineStrips3D([np.stack(self.path)], radii=0.002, colors=[(255, 140, 0)]))

    def chunk(self, step: int, hz: float, chunk: np.ndarray, n_exec: int, latency_s: float, roundtrip_s: float, aux) -> None:
        if not self.enabled:
            return
        rr = self.rr
        self._time(step, hz)
        pos = chunk[:, :3]  # (n, 3) TCP targets, m, robot base frame
        self.rec.log("world/action_chunk", rr.LineStrips3D([pos], radii=0.003, colors=[(30, 144, 255)]))
        colors = [(30, 144, 255) if i < n_exec else (160, 160, 160) for i in range(len(pos))]  # executed vs not
        self.rec.log("world/action_chunk/points", rr.Points3D(pos, radii=0.005, colors=colors))
        self.rec.log("plots/latency_ms/end_to_end", rr.Scalars(1e3 * roundtrip_s))
        self.rec.log("plots/latency_ms/inference", rr.Scalars(1e3 * latency_s))
        if aux:
            self._aux(aux)

    def _aux(self, aux: dict) -> None:
        rr = self.rr
        depth, seg = aux.get("depth"), aux.get("seg")
        for k in range(len(depth) if depth is not None else 0):  # depth: (K, Ho, Wo) m, cameras side by side
            self.rec.log(f"predictions/future_{k + 1}/depth", rr.DepthImage(np.asarray(depth[k], np.float32), meter=1.0))
        for k in range(len(seg) if seg is not None else 0):  # seg: (K, Ho, Wo) class ids
            self.rec.log(f"predictions/future_{k + 1}/seg", rr.SegmentationImage(np.asarray(seg[k], np.uint8)))

    def action(self, step: int, hz: float, action: np.ndarray, period_s: float | None) -> None:
        if not self.enabled:
            return
        self._time(step, hz)
        log_action(self.rec, action, prefix="action")
        if period_s is not None:
            self.rec.log("plots/loop_period_ms", self.rr.Scalars(1e3 * period_s))

    def close(self) -> None:
        """Flush and end the recording; the .rrd appears only now, complete (also after an
        interrupted episode, whose steps so far it holds), or not at all: a full disk raises
        DiskFull and leaves no file."""
        if self.enabled:
            self.rec.flush()
            data = self._stream.read(flush=True) if self._stream is not None else None
            self.rec.disconnect()
            self.enabled = False
            if data:
                write_atomic(self.rrd, data, kept="the episode ran, but its recording was not written "
                                                  "(free some space and run it again)")


# --------------------------------------------------------------------------------------------
# The cores


def available_cores() -> int:
    """Cores this process may run on (its affinity mask, which a container or taskset narrows)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def split_cores(policy_threads: int | None = None, cores: int | None = None) -> tuple[int, int]:
    """(policy server threads, simulation threads) that together fit the cores.

    The simulation (MuJoCo, and Mesa's software rasterizer, which starts a thread per core by
    default) gets one core, the policy the rest. Oversubscribed, both slow down badly: 1.9 s per
    chunk measured with the defaults on a loaded 2-core machine, 86 ms with one policy thread.
    A user's --threads is kept and the simulation gets what is left, at least one thread.
    """
    cores = available_cores() if cores is None else int(cores)
    policy = policy_threads if policy_threads is not None else max(1, cores - 1)
    return policy, max(1, cores - policy)


def limit_simulation_threads(threads: int) -> None:
    """Cap this process's rendering and OpenMP threads; call before the first environment is made."""
    os.environ["LP_NUM_THREADS"] = str(threads)  # Mesa llvmpipe, read when EGL initializes
    limit_threads(threads)


# --------------------------------------------------------------------------------------------
# The control loop


@dataclass
class DeployReport:
    task: str
    scene: str
    seed: int
    success: bool
    steps: int
    failure: str | None
    control_hz: float
    roundtrip_s: list = field(default_factory=list)  # per request, observation sent -> chunk back
    inference_s: list = field(default_factory=list)  # per request, inside the policy
    tick_error_s: list = field(default_factory=list)  # per tick, start time - scheduled start
    periods_s: list = field(default_factory=list)  # per tick, time since the previous tick
    overruns: int = 0  # ticks that started late by more than a whole period
    warmup_s: float | None = None  # the discarded first request (lazy loading), if any
    # False: the loop ran unpaced (realtime=False), so its ticks have no schedule to keep and
    # there is no jitter or overrun to report, only how long the ticks took
    paced: bool = True

    def summary(self) -> dict:
        def stats_ms(xs):
            if not xs:
                return None
            a = 1e3 * np.asarray(xs)
            return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}

        period = 1.0 / self.control_hz
        jitter = [abs(p - period) for p in self.periods_s]
        return {
            "success": self.success,
            "steps": self.steps,
            "failure": self.failure,
            "requests": len(self.roundtrip_s),
            "end_to_end_ms": stats_ms(self.roundtrip_s),
            "inference_ms": stats_ms(self.inference_s),
            "paced": self.paced,
            # against the control period: only a paced loop has one to keep
            "period_jitter_ms": stats_ms(jitter) if self.paced else None,
            "overruns": self.overruns if self.paced else None,
            "tick_ms": stats_ms(self.periods_s),  # time from one tick's start to the next
            "warmup_s": self.warmup_s,
        }

    def format(self) -> str:
        s = self.summary()
        outcome = "success" if self.success else f"failure ({self.failure})"
        lines = [f"{self.task}/{self.scene} seed {self.seed}: {outcome} after {self.steps} steps"]
        if self.warmup_s is not None:
            lines.append(f"  warm-up request (before the loop): {1e3 * self.warmup_s:.0f} ms")
        for name, key in (("end-to-end latency", "end_to_end_ms"), ("policy inference", "inference_ms")):
            if s[key]:
                lines.append(f"  {name}: median {s[key]['median']:.1f} ms, p95 {s[key]['p95']:.1f} ms over {s['requests']} requests")
        if s["period_jitter_ms"]:
            j = s["period_jitter_ms"]
            lines.append(
                f"  loop at {self.control_hz:g} Hz: period jitter median {j['median']:.1f} ms, p95 {j['p95']:.1f} ms, "
                f"{self.overruns} overrun ticks"
            )
        elif not self.paced:
            t = s["tick_ms"]
            took = f"ticks took median {t['median']:.1f} ms, p95 {t['p95']:.1f} ms; " if t else ""
            lines.append(f"  loop not paced (--no-realtime): {took}no period jitter or overruns to report "
                         f"against {self.control_hz:g} Hz")
        return "\n".join(lines)


class _ControlLoop(LoopHooks):
    """What deployment adds to the episode loop: a warm-up request, the timings, the rerun
    recording, and the pacing to the control rate."""

    def __init__(self, report: DeployReport, logger: DeployLogger | None, seed: int, label: str, env,
                 warmup: bool, realtime: bool, clock: Callable[[], float], sleep: Callable[[float], None]):
        self.report, self.logger, self.seed, self.label, self.env = report, logger, seed, label, env
        self.warmup, self.realtime, self.clock, self.sleep = warmup, realtime, clock, sleep
        self.period = 1.0 / report.control_hz
        self.next_tick: float | None = None
        self.last_tick: float | None = None

    def started(self, obs: dict, actor) -> None:
        hz = self.report.control_hz
        if self.warmup:
            # One discarded request before the clock starts, as a robot would do: a policy's first
            # call loads what it builds lazily (a checkpoint's text encoder: seconds), which is
            # start-up, not control latency. The reset after it makes the episode the same as without.
            t0 = self.clock()
            actor.act(obs)
            self.report.warmup_s = self.clock() - t0
            reset_policy(actor, self.seed)
        if self.logger is not None:
            r = self.report
            self.logger.start(r.task, r.scene, r.seed, str(self.env.instruction), self.label,
                              getattr(self.env, "intrinsics", None), getattr(self.env, "suite", GEOSEM).class_names)
            self.logger.observation(0, hz, obs)
        self.next_tick = self.clock()

    def tick(self, step: int) -> None:
        tick = self.clock()
        self.report.tick_error_s.append(tick - self.next_tick)
        if self.last_tick is not None:
            self.report.periods_s.append(tick - self.last_tick)
        self.last_tick = tick

    def chunk(self, step: int, chunk: np.ndarray, n_exec: int, act_s: float, actor) -> None:
        inference = getattr(actor, "last_latency_s", None)
        self.report.roundtrip_s.append(act_s)
        self.report.inference_s.append(float(inference) if inference is not None else act_s)
        if self.logger is not None:
            self.logger.chunk(step, self.report.control_hz, chunk, n_exec, self.report.inference_s[-1], act_s,
                              getattr(actor, "last_aux", None))

    def stepped(self, step: int, action: np.ndarray, obs: dict) -> None:
        hz = self.report.control_hz
        if self.logger is not None:
            periods = self.report.periods_s
            self.logger.action(step - 1, hz, action, periods[-1] if periods else None)
            self.logger.observation(step, hz, obs)
        # Keep the schedule: sleep to the next tick; after an overrun, restart the schedule from
        # now instead of firing a burst of late ticks (a robot would see that burst as a jump).
        if not self.realtime:  # no schedule: the next tick starts now
            self.next_tick = self.clock()
            return
        self.next_tick += self.period
        now = self.clock()
        if now > self.next_tick + self.period:
            self.report.overruns += 1
            self.next_tick = now
        elif self.next_tick > now:
            self.sleep(self.next_tick - now)


def run_deploy(
    task: str,
    scene: str,
    seed: int,
    policy,
    n_action_steps: int | None = None,
    *,
    logger: DeployLogger | None = None,
    resolution: int = DEFAULT_RESOLUTION,
    max_steps: int | None = None,
    realtime: bool = True,
    warmup: bool = True,
    label: str = "",
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> DeployReport:
    """Run one episode at the task's control rate and return its outcome and timings.

    policy: a PolicyClient (or any policy; EXPERT for the scripted expert, which reads the
    simulator's privileged state and so runs in this process). realtime=False skips the sleeps
    (the same actions, as fast as the machine allows; for tests), and the report has no jitter
    or overruns, which only a paced loop has. warmup: send one discarded
    request before the loop so that lazy loading does not count as control latency.
    clock, sleep: the time source and the wait of the control loop (a test passes a fake pair).
    """
    env = make_env(task, scene=scene, resolution=resolution)
    hz = float(getattr(env, "control_hz", CONTROL_HZ))
    report = DeployReport(task, scene, int(seed), False, 0, None, hz, paced=realtime)
    hooks = _ControlLoop(report, logger, int(seed), label, env, warmup, realtime, clock, sleep)
    try:
        result = run_loop(env, seed, policy, n_action_steps, max_steps=max_steps, hooks=hooks, clock=clock)
    finally:
        env.close()
    report.success, report.steps, report.failure = result.success, result.steps, result.message
    return report
