"""eval and deploy-sim with a real (one-step) trained checkpoint: WAMPolicy through the harness,
the server, the CLI and its refusals. The run is trained once for the module (a minute or more on a loaded 2-core machine)."""

from __future__ import annotations

import functools
import json
import shutil

import numpy as np
import pytest

from geosem_common.schema import ACTION_DIM

TASK = "easy-pick"

# Training the run and spawning the policy server (torch import + checkpoint load) take tens of
# seconds on a loaded 2-core machine; `-m "not slow"` skips this module.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_dir(tiny_dataset, tmp_path_factory):
    import torch

    from model.training import train as T
    from model.training.runconfig import add_layout, resolve_run_config

    torch.set_num_threads(1)
    config = resolve_run_config([tiny_dataset], "geosem", "tiny", None,
                                {"steps": 1, "ae_steps": 1, "batch_size": 2, "val_windows": 2})
    config = add_layout(config)
    out = tmp_path_factory.mktemp("eval_run") / "run"
    T.run(out, config, progress=False)
    return out


@pytest.fixture(scope="module")
def policy(run_dir):
    from model.policy.policy import WAMPolicy

    return WAMPolicy(str(run_dir))


def _obs(policy, index=0):
    from sim.env import make_env
    from sim.seeds import episode_seed

    return make_env(TASK, resolution=policy.resolution).reset(episode_seed(0, index, "eval"))


def test_checkpoint_policy_is_seeded_per_episode(policy):
    obs = _obs(policy)
    policy.reset(seed=5)
    a = policy.act(obs)
    policy.act(obs)  # the generator moves on within an episode ...
    policy.reset(seed=5)
    b = policy.act(obs)  # ... and a reset with the episode's seed starts it over
    policy.reset(seed=6)
    c = policy.act(obs)
    assert a.shape == (policy.chunk_size, ACTION_DIM) == (16, ACTION_DIM)  # the whole chunk; the loop runs a third
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_checkpoint_episode_replays_identically(policy):
    from sim.env import make_env
    from sim.evaluation.episode import run_episode
    from sim.seeds import episode_seed

    env = make_env(TASK, resolution=policy.resolution)
    seed = episode_seed(1, 0, "eval")
    runs = []
    for _ in range(2):
        frames = []
        rec = run_episode(TASK, "base", seed, policy, env=env, max_steps=6, frames=frames)
        runs.append((rec, np.stack(frames)))
    assert runs[0][0].inferences == 2 == runs[1][0].inferences  # 5 + 1 actions
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_served_checkpoint_matches_the_direct_call_and_drives_deploy(run_dir, policy, tmp_path):
    """One server for both checks: starting one (torch import, checkpoint load) is the slow part."""
    from model.policy.policy import WAMPolicy
    from sim.deploy import DeployLogger, run_deploy
    from sim.policy_server import PolicyServer
    from sim.seeds import episode_seed

    obs = _obs(policy, 1)
    policy.reset(seed=9)
    direct = policy.predict_chunk(obs)
    rrd = tmp_path / "ck.rrd"
    with PolicyServer(functools.partial(WAMPolicy, str(run_dir), device="cpu")) as server:
        client = server.client(timeout_s=300)
        assert client.info["chunk_size"] == 16 and client.info["resolution"] == policy.resolution
        client.reset(seed=9)
        served = client.act(obs)
        # the whole chunk comes back, equal but for the rounding of the server's own thread count
        np.testing.assert_allclose(served, direct, rtol=1e-5, atol=1e-6)
        # A step folder still has its training heads: their future depth and classes come along.
        aux = client.last_aux
        assert aux is not None and aux["depth"].ndim == 3 and aux["seg"].shape == aux["depth"].shape

        logger = DeployLogger(str(rrd))
        reported = []  # the server's latency of each request, as its reply carried it

        def act(observation, real=client.act):
            chunk = real(observation)
            reported.append(client.last_latency_s)
            return chunk

        client.act = act
        report = run_deploy(TASK, "base", episode_seed(0, 0, "eval"), client, logger=logger,
                            resolution=policy.resolution, max_steps=7, realtime=False, label=str(run_dir))
        logger.close()
    assert report.steps == 7 and len(report.roundtrip_s) == 2  # 5 + 2 actions
    assert report.inference_s == reported[1:]  # the server's own latencies (the warm-up request first)

    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    points = []
    for c in RrdReader(str(rrd)).stream().to_chunks():
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
        if c.entity_path == "/world/action_chunk/points":
            points += c.to_record_batch().column("Points3D:positions").to_pylist()
    assert rows["/world/wrist/rgb"] == 8
    assert rows["/predictions/future_1/depth"] == 2 and rows["/predictions/future_2/seg"] == 2
    assert [len(p) for p in points] == [16, 16]  # the whole predicted chunk is drawn, not only the executed 5


def test_cli_compares_a_checkpoint_and_the_expert_on_identical_seeds(run_dir, tmp_path):
    from typer.testing import CliRunner

    from geosem_cli.main import app

    out = tmp_path / "ev"
    res = CliRunner().invoke(app, ["eval", str(run_dir), "--policy", "expert", "--task", TASK, "--episodes", "2",
                                   "--max-steps", "6", "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    rows = [line.split()[0] for line in res.output.splitlines() if line.strip()]
    assert "expert" in rows and str(run_dir) in rows
    info = json.loads((out / "eval_info.json").read_text())
    seeds = {label: sorted(e["seed"] for e in info["episodes"] if e["policy"] == label) for label in ("expert", str(run_dir))}
    assert seeds["expert"] == seeds[str(run_dir)] and len(seeds["expert"]) == 2
    ck = [e for e in info["episodes"] if e["policy"] == str(run_dir)]
    # the latencies are those of the two calls, whose sum is the time inside the policy
    for e in ck:
        assert e["inferences"] == 2 and e["latency_ms_mean"] == pytest.approx(1e3 * e["policy_s"] / 2)
        assert e["latency_ms_median"] == pytest.approx(e["latency_ms_mean"])  # of two values, their mean
    assert info["policies"][str(run_dir)]["chunk_size"] == 16
    assert info["policies"][str(run_dir)]["n_action_steps"] == 5  # what ran of each chunk, as the file has always said
    assert info["config"]["resolution"] == 48  # taken from the checkpoint, not the default 96


def test_cli_refuses_damaged_or_mismatched_checkpoints(run_dir, tmp_path):
    from typer.testing import CliRunner

    from geosem_cli.main import app

    runner = CliRunner()

    def refuse(path, *extra):
        res = runner.invoke(app, ["eval", str(path), "--task", TASK, "--episodes", "1", *extra])
        assert res.exit_code == 2, res.output
        assert len(res.output.strip().splitlines()) == 1 and res.output.startswith("error: ")
        return res.output

    other = tmp_path / "other_layout"
    shutil.copytree(run_dir / "export", other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["layout"]["action_dim"] = 7
    (other / "config.json").write_text(json.dumps(cfg))
    assert "another layout: action_dim 7 (needed 10)" in refuse(other)

    damaged = tmp_path / "damaged"
    shutil.copytree(run_dir / "export", damaged)
    weights = damaged / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    assert "damaged weights" in refuse(damaged)

    # The count is checked against the chunk of the built policy, whose text encoder may announce
    # its loading first: the error is the last line, one sentence.
    for cmd in (["eval", str(run_dir), "--task", TASK, "--episodes", "1", "--n-action-steps", "20"],
                ["deploy-sim", str(run_dir), "--task", TASK, "--n-action-steps", "20", "--no-realtime"]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 2, res.output
        assert res.output.strip().splitlines()[-1] == "error: n_action_steps (20) must be in [1, chunk_size (16)]"
        assert "Traceback" not in res.output
