"""Closed-loop evaluation: statistics, seeds, determinism, resume, failures, workers, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geosem_common.policy import EXPERT, actions_to_execute, default_n_action_steps
from geosem_common.schema import ACTION_DIM
from sim.evaluation.config import EvalConfig, plan_jobs
from sim.evaluation.episode import EpisodeRecord, run_episode
from sim.evaluation.evaluate import evaluate
from sim.evaluation.log import EvalResumeError
from sim.evaluation.stats import newcombe_diff, summarize, wilson_interval
from sim.evaluation.table import format_table
from sim.loop import Failure
from sim.seeds import episode_seed, split_of

TASK = "easy-pick"


@pytest.fixture(autouse=True)
def _egl(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")


# --- statistics -------------------------------------------------------------------------------


def test_wilson_interval_matches_published_values():
    # Reference values of the 95% Wilson score interval (Brown, Cai & DasGupta 2001, Table 1 style).
    np.testing.assert_allclose(wilson_interval(5, 10), (0.2366, 0.7634), atol=1e-4)
    np.testing.assert_allclose(wilson_interval(45, 50), (0.7864, 0.9565), atol=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0)
    # k successes and n-k failures are mirror images.
    for k in range(0, 11):
        a, b = wilson_interval(k, 10), wilson_interval(10 - k, 10)
        assert a[0] == pytest.approx(1 - b[1]) and a[1] == pytest.approx(1 - b[0])
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


def test_default_replan_follows_the_reference_ratio():
    assert default_n_action_steps(32) == 10  # Fast-WAM: predict 32, execute 10
    assert default_n_action_steps(16) == 5
    assert default_n_action_steps(1) == 1
    # One rule, whatever the policy: the user's count (at most the chunk), else a third of it.
    assert actions_to_execute(16, None) == 5 and actions_to_execute(16, 20) == 16 and actions_to_execute(1, None) == 1


def test_config_rejects_bad_values_with_the_value():
    with pytest.raises(ValueError, match="unknown task"):
        EvalConfig(tasks=("no-such-task",))
    with pytest.raises(ValueError, match=r"unknown scene 'b3'"):
        EvalConfig(tasks=(TASK,), scenes=("base", "b3"))
    with pytest.raises(ValueError, match=r"episodes \(0\)"):
        EvalConfig(tasks=(TASK,), episodes=0)
    with pytest.raises(ValueError, match=r"n_action_steps \(0\)"):
        EvalConfig(tasks=(TASK,), n_action_steps=0)


# --- seeds and determinism --------------------------------------------------------------------


def test_eval_seeds_never_overlap_training_seeds():
    config = EvalConfig(tasks=(TASK, "multi-pick"), scenes=("base", "b1"), episodes=200, seed=0)
    jobs = plan_jobs(config, ["a", "b"])
    eval_seeds = {j.seed for j in jobs}
    assert all(split_of(s) == "eval" for s in eval_seeds)
    train = {episode_seed(base, i, "train") for base in range(5) for i in range(500)}
    assert not eval_seeds & train
    # Every policy and every (task, scene) cell sees the same seeds: side-by-side comparison.
    by_policy = {p: sorted((j.task, j.scene, j.seed) for j in jobs if j.policy == p) for p in ("a", "b")}
    assert by_policy["a"] == by_policy["b"]
    assert len(eval_seeds) == 200


def test_same_seed_gives_the_same_episode():
    from sim.env import make_env

    env = make_env(TASK, resolution=32)
    seed = episode_seed(3, 0, "eval")
    runs = []
    for s in (seed, seed, episode_seed(3, 1, "eval")):
        frames = []
        rec = run_episode(TASK, "base", s, EXPERT, env=env, max_steps=12, frames=frames)
        runs.append((rec, np.stack(frames)))
    (a, fa), (b, fb), (c, fc) = runs
    assert (a.steps, a.success, a.instruction) == (b.steps, b.success, b.instruction)
    np.testing.assert_array_equal(fa, fb)
    assert not np.array_equal(fa, fc)  # another seed, another scene


# --- the scripted expert through the harness ---------------------------------------------------


@pytest.mark.slow
def test_expert_evaluation_succeeds_like_collection():
    """The harness drives the expert as collection does: it succeeds on unseen evaluation seeds.

    The simulator's own expert tests show >= 95% success on easy-pick; three eval seeds must all
    succeed (a broken loop, e.g. skipping actions, fails them) within the task's step limit.
    """
    config = EvalConfig(tasks=(TASK,), scenes=("base",), episodes=3, seed=11, resolution=32)
    result = evaluate(config, {EXPERT: EXPERT}, None, progress=False)
    assert [r.success for r in result.records] == [True, True, True], [r.failure for r in result.records]
    from sim.tasks import TASKS

    assert all(0 < r.steps < TASKS[TASK].max_steps for r in result.records)
    assert result.summary[EXPERT]["average"]["success_rate"] == 1.0


@pytest.mark.slow
def test_expert_through_the_harness_replays_the_collected_demos(tiny_dataset):
    """On the collection's own seeds, the harness's expert episodes are the demos: same outcome,
    same length, same actions (a harness that drops, repeats or reorders actions fails this)."""
    import h5py

    from sim.env import make_env

    with h5py.File(tiny_dataset, "r") as f:
        demos = [(int(g.attrs["seed"]), int(g.attrs["num_samples"]), bool(g.attrs["success"]), g["actions"][()])
                 for g in (f["data"][k] for k in sorted(f["data"]) if k.startswith("demo_"))]
        resolution = int(json.loads(f["data"].attrs["resolution"])[0])
    env = make_env(TASK, resolution=resolution)
    for seed, length, success, actions in demos[:2]:
        executed = []
        real_step = env.step

        def step(action, real_step=real_step, executed=executed):
            executed.append(np.array(action, np.float32))
            return real_step(action)

        env.step = step
        try:
            rec = run_episode(TASK, "base", seed, EXPERT, env=env)
        finally:
            env.step = real_step
        assert (rec.success, rec.steps) == (success, length)
        np.testing.assert_array_equal(np.stack(executed), actions)


# --- resume --------------------------------------------------------------------------------------


def _short(**kw):
    base = dict(tasks=(TASK,), scenes=("base", "d"), episodes=2, seed=5, resolution=32, max_steps=6)
    base.update(kw)
    return EvalConfig(**base)


def _outcome(records):
    return sorted((r.policy, r.task, r.scene, r.index, r.seed, r.success, r.steps, r.failure) for r in records)


@pytest.mark.slow
def test_interrupted_evaluation_continues_where_it_stopped(tmp_path, monkeypatch):
    from sim.evaluation.pool import EpisodeRunner

    ran = []  # (scene, seed) of every episode the runner really runs
    real_run = EpisodeRunner.run

    def run(self, job):
        ran.append((job.scene, job.seed))
        return real_run(self, job)

    monkeypatch.setattr(EpisodeRunner, "run", run)
    config = _short()
    first = evaluate(config, {EXPERT: EXPERT}, tmp_path / "a", progress=False, max_new_episodes=3)
    assert first.interrupted and len(first.records) == 3 and len(ran) == 3
    saved = json.loads((tmp_path / "a" / "eval_info.json").read_text())
    kept = {(r["variant"], r["seed"]): r for r in saved["episodes"]}  # the file's name for the scene
    assert set(kept) == set(ran)

    ran.clear()
    second = evaluate(config, {EXPERT: EXPERT}, tmp_path / "a", progress=False)
    assert not second.interrupted and len(second.records) == 4
    # Only the missing episode ran; the three finished ones are the stored records ...
    assert len(ran) == 1 and ran[0] not in kept
    assert all(r.to_json() == kept[r.scene, r.seed] for r in second.records if (r.scene, r.seed) in kept)
    # ... and the result equals an uninterrupted evaluation.
    whole = evaluate(config, {EXPERT: EXPERT}, tmp_path / "b", progress=False)
    assert _outcome(second.records) == _outcome(whole.records)
    stored = json.loads((tmp_path / "a" / "eval_info.json").read_text())["aggregates"][EXPERT]["cells"]
    fresh = summarize(whole.records)[EXPERT]["cells"]
    for cell in ("easy-pick/base", "easy-pick/d"):
        keys = ("episodes", "successes", "ci95", "mean_steps", "failures")
        assert {k: stored[cell][k] for k in keys} == {k: fresh[cell][k] for k in keys}


def test_eval_info_keeps_its_key_names(tmp_path):
    """eval_info.json (format version 1) names the scene "variant": files written before and after
    the code called it a scene read the same."""
    evaluate(_short(episodes=1), {EXPERT: EXPERT}, tmp_path, progress=False)
    saved = json.loads((tmp_path / "eval_info.json").read_text())
    assert saved["config"]["variants"] == ["base", "d"] and "scenes" not in saved["config"]
    first = saved["episodes"][0]
    assert list(first)[:4] == ["policy", "task", "variant", "index"] and "scene" not in first
    rec = EpisodeRecord.from_json(first)
    assert rec.scene == first["variant"] and rec.to_json() == first


def test_resume_refuses_another_protocol(tmp_path):
    evaluate(_short(episodes=1, scenes=("base",)), {EXPERT: EXPERT}, tmp_path, progress=False)
    with pytest.raises(EvalResumeError, match="n_action_steps=None there but 3 now"):
        evaluate(_short(episodes=1, scenes=("base",), n_action_steps=3), {EXPERT: EXPERT}, tmp_path, progress=False)


def test_the_grasp_hold_is_part_of_the_protocol_and_older_files_read_as_without_it(tmp_path):
    evaluate(_short(episodes=1, scenes=("base",)), {EXPERT: EXPERT}, tmp_path, progress=False)
    path = tmp_path / "eval_info.json"
    saved = json.loads(path.read_text())
    assert saved["protocol"]["grasp_hold"] == 0.0
    del saved["protocol"]["grasp_hold"]  # a file written before the setting existed
    path.write_text(json.dumps(saved))
    evaluate(_short(episodes=1, scenes=("base",)), {EXPERT: EXPERT}, tmp_path, progress=False)
    with pytest.raises(EvalResumeError, match="grasp_hold=0.0 there but 0.04 now"):
        evaluate(_short(episodes=1, scenes=("base",), grasp_hold=0.04), {EXPERT: EXPERT}, tmp_path, progress=False)


# --- failures ------------------------------------------------------------------------------------


class _DivergesAt:
    """A real environment whose physics 'diverges' at a given step (as MuJoCo's NaN check would)."""

    def __init__(self, env, at: int):
        self.env, self.at, self.t = env, at, 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, seed):
        self.t = 0
        return self.env.reset(seed)

    def step(self, action):
        from sim.env import SimulationDiverged

        self.t += 1
        if self.t == self.at:
            raise SimulationDiverged("non-finite qacc")
        return self.env.step(action)


def test_diverging_simulation_fails_the_episode_and_evaluation_goes_on(monkeypatch, tmp_path):
    import sim.evaluation.pool as pool

    real = pool.make_env
    monkeypatch.setattr(pool, "make_env", lambda task, scene, resolution, modalities: _DivergesAt(
        real(task, scene, resolution, modalities=modalities), 3))
    config = _short(scenes=("base",), max_steps=10)
    result = evaluate(config, {EXPERT: EXPERT}, tmp_path, progress=False)
    assert len(result.records) == 2
    for r in result.records:
        assert not r.success and r.steps == 2 and r.failure.startswith("simulation diverged at step 2")
        assert r.failure_kind is Failure.DIVERGED
    assert result.summary[EXPERT]["cells"]["easy-pick/base"]["failures"] == {"simulation diverged": 2}


class _NaNPolicy:
    def reset(self):
        pass

    def act(self, obs):
        chunk = np.zeros((4, ACTION_DIM), np.float32)
        chunk[1, 0] = np.nan
        return chunk


def test_non_finite_actions_fail_the_episode():
    rec = run_episode(TASK, "base", episode_seed(0, 0, "eval"), _NaNPolicy(), resolution=32, max_steps=5)
    assert not rec.success and rec.steps == 0 and rec.failure == "policy returned non-finite actions at step 0"
    assert rec.failure_kind is Failure.NON_FINITE_ACTIONS


class _CountingPolicy:
    """Holds the arm still and counts how often it is asked: checks the replanning cadence."""

    def __init__(self, chunk: int):
        self.chunk, self.calls = chunk, 0

    def reset(self):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        a = np.zeros((self.chunk, ACTION_DIM), np.float32)
        a[:, :3] = obs["ee_pos"]
        a[:, 3:9] = obs["ee_rot6d"]
        return a


def test_executes_a_third_of_each_chunk_then_replans():
    policy = _CountingPolicy(chunk=32)
    rec = run_episode(TASK, "base", episode_seed(0, 0, "eval"), policy, resolution=32, max_steps=25)
    assert rec.steps == 25 and rec.inferences == 3 == policy.calls  # 10 + 10 + 5
    rec = run_episode(TASK, "base", episode_seed(0, 0, "eval"), _CountingPolicy(32), 4, resolution=32, max_steps=10)
    assert rec.inferences == 3  # 4 + 4 + 2
    assert rec.failure == "step limit (10) reached" and rec.failure_kind is Failure.STEP_LIMIT


class _LookingPolicy:
    """Moves by what it sees (the mean of the third camera's RGB) and remembers what it was shown."""

    def __init__(self, modalities=None):
        if modalities is not None:
            self.modalities = modalities
        self.seen = []

    def reset(self):
        pass

    def act(self, obs):
        self.seen.append((sorted(k for k in obs if k.startswith("third_")), obs["third_rgb"].tobytes()))
        a = np.zeros((4, ACTION_DIM), np.float32)
        a[:, :3] = obs["ee_pos"] + np.float32(obs["third_rgb"].mean() / 255.0 - 0.5) * 0.02
        a[:, 3:9] = obs["ee_rot6d"]
        return a


def test_a_policy_that_reads_rgb_only_gets_the_same_rgb_without_the_second_render_pass():
    from geosem_common.policy import Prebuilt, RENDERED_MODALITIES, observation_modalities

    assert observation_modalities(EXPERT) == ("rgb",)
    assert observation_modalities(_LookingPolicy()) == RENDERED_MODALITIES  # undeclared: everything
    assert observation_modalities(_LookingPolicy(("seg",))) == ("rgb", "seg")  # rgb always, schema order
    with pytest.raises(ValueError, match="unknown ones"):
        observation_modalities(_LookingPolicy(("normals",)))
    rgb_only, everything = _LookingPolicy(("rgb",)), _LookingPolicy()
    config = _short(scenes=("base",), max_steps=12)
    result = evaluate(config, {"rgb-only": Prebuilt(rgb_only), "all": Prebuilt(everything)}, None, progress=False)
    assert rgb_only.seen[0][0] == ["third_extrinsics", "third_rgb"]
    assert everything.seen[0][0] == ["third_depth", "third_extrinsics", "third_instance", "third_rgb", "third_seg"]
    assert [x[1] for x in rgb_only.seen] == [x[1] for x in everything.seen] and len(rgb_only.seen) == 24  # 2 episodes x 12 replans
    by = {r.policy: r for r in result.records if r.index == 1}
    assert (by["rgb-only"].steps, by["rgb-only"].failure) == (by["all"].steps, by["all"].failure)
    assert by["rgb-only"].close_offset_m == by["all"].close_offset_m


# --- workers, videos, table -------------------------------------------------------------------


@pytest.mark.slow
def test_two_workers_give_the_same_episodes_as_one(tmp_path):
    config = _short(episodes=2, scenes=("base",), max_steps=8)
    one = evaluate(config, {EXPERT: EXPERT}, None, progress=False)
    config.workers = 2
    two = evaluate(config, {EXPERT: EXPERT}, tmp_path, progress=False)
    assert _outcome(one.records) == _outcome(two.records)


def test_videos_of_the_first_episodes(tmp_path):
    import cv2

    config = _short(episodes=2, scenes=("base",), videos=1, max_steps=5)
    result = evaluate(config, {EXPERT: EXPERT}, tmp_path, progress=False)
    with_video = [r for r in result.records if r.video]
    assert [r.index for r in with_video] == [0]
    cap = cv2.VideoCapture(with_video[0].video)
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and n == with_video[0].steps + 1  # the first observation, then one per step
    assert frame.shape == (3 * 32, 3 * 2 * 32, 3)  # both cameras side by side, upscaled 3x


def test_table_has_a_row_per_policy_and_the_average(tmp_path):
    recs = []
    for policy, wins in (("ckpt-a", (1, 1, 0, 1)), ("ckpt-b", (1, 0, 0, 0))):
        for scene, w in zip(("base", "base", "d", "d"), wins):
            recs.append(EpisodeRecord(policy, TASK, scene, len(recs), len(recs), bool(w), 3,
                                      None if w else "step limit (3) reached"))
    summary = summarize(recs)
    assert summary["ckpt-a"]["average"]["success_rate"] == pytest.approx((1.0 + 0.5) / 2)
    assert summary["ckpt-b"]["cells"][f"{TASK}/d"]["failures"] == {"step limit": 2}
    table = format_table(summary, [TASK], ["base", "d"], ["ckpt-a", "ckpt-b"])
    lines = table.splitlines()
    assert lines[0].split() == ["policy", "easy-pick", "easy-pick-d", "average"]
    row_b = next(line for line in lines if line.startswith("ckpt-b"))
    lo, hi = wilson_interval(1, 2)
    assert f"50 [{100 * lo:.0f},{100 * hi:.0f}]" in row_b and " 0 [0," in row_b
    assert row_b.split()[-2] == "25.0"  # the average: mean of 50% and 0%
    # below, the second policy's difference from the first, cell by cell, with Newcombe's interval
    at = lines.index("difference from ckpt-a, in points [95% Newcombe interval]:")
    diff_b = lines[at + 1]
    assert diff_b.startswith("ckpt-b")
    expected = [newcombe_diff(2, 2, 1, 2), newcombe_diff(1, 2, 0, 2), newcombe_diff(3, 4, 1, 4)]  # base, d, pooled
    assert diff_b.split()[1:] == [x for d, lo, hi in expected for x in (f"{100 * d:+.0f}", f"[{100 * lo:+.0f},{100 * hi:+.0f}]")]
    assert "difference from" not in format_table(summary, [TASK], ["base", "d"], ["ckpt-a"])


def test_cli_eval_expert_writes_records(tmp_path):
    from typer.testing import CliRunner

    from geosem_cli.main import app

    out = tmp_path / "ev"
    res = CliRunner().invoke(app, ["eval", "--policy", "expert", "--task", TASK, "--scene", "base,b2",
                                   "--episodes", "1", "--max-steps", "4", "--resolution", "32",
                                   "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "easy-pick-b2" in res.output and "expert" in res.output
    info = json.loads((out / "eval_info.json").read_text())
    assert {(e["variant"], e["steps"]) for e in info["episodes"]} == {("base", 4), ("b2", 4)}
    for e in info["episodes"]:
        assert set(e) >= {"policy", "task", "variant", "seed", "success", "steps", "latency_ms_median", "failure"}


# `geosem eval` itself, its expert stood in for by fakes.GatedHold (under the expert's name): the
# command, its workers and its signal handling are the real ones.
GATED_EVAL = """
import functools, sys
sys.path.insert(0, {tests!r})  # spawned workers get this path too, so they can build the policy
import fakes
from geosem_cli import eval as cli
real = cli.evaluate
cli.evaluate = lambda config, policies, out, **kw: real(
    config, {{label: functools.partial(fakes.GatedHold, {gate!r}, {free!r}) for label in policies}}, out, **kw)
from geosem_cli.main import app
app()
"""


@pytest.mark.slow
def test_ctrl_c_keeps_finished_episodes_and_a_rerun_completes(tmp_path):
    """A real SIGINT to `geosem eval` with two workers: the file stays complete and resumable.
    The first two episodes finish and the next ones wait (fakes.GatedHold) until the signal, so
    the command is interrupted at the same point on any machine."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from fakes import started_seeds, wait_until

    out, info = tmp_path / "ev", tmp_path / "ev" / "eval_info.json"
    seeds = [episode_seed(0, i, "eval") for i in range(12)]  # the command's, in its order

    def command(gate, free=()):
        gate.mkdir()
        code = GATED_EVAL.format(tests=str(Path(__file__).parent), gate=str(gate), free=tuple(free))
        return [sys.executable, "-c", code, "eval", "--policy", "expert", "--task", TASK, "--episodes", "12",
                "--max-steps", "4", "--resolution", "32", "--workers", "2", "--out", str(out), "--no-progress"]

    def episodes():
        return json.loads(info.read_text())["episodes"] if info.exists() else []

    env = {**os.environ, "MUJOCO_GL": "egl"}
    first = tmp_path / "first"
    proc = subprocess.Popen(command(first, seeds[:2]), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # its own group: the signal reaches it and its workers only
    # both free episodes through, and each worker waiting inside one of the next (300 s: a bound, not a pace)
    waiting = wait_until(lambda: proc.poll() is not None
                         or (len(episodes()) == 2 and len(started_seeds(first) - set(seeds[:2])) == 2), 300)
    assert proc.poll() is None, f"the evaluation ended before the signal: {proc.communicate()[1]}"
    assert waiting, f"the evaluation never reached its waiting episodes: {episodes()}, {started_seeds(first)}"
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted" in err, err
    kept = episodes()
    assert sorted(e["seed"] for e in kept) == sorted(seeds[:2])  # the finished ones, in a complete file

    again = tmp_path / "again"
    rerun = command(again)
    (again / "open").touch()  # nothing waits now
    res = subprocess.run(rerun, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    final = episodes()
    assert sorted(e["seed"] for e in final) == sorted(seeds)
    # the rerun played the ten missing episodes alone and kept the finished ones as they were
    assert started_seeds(again) == set(seeds[2:])
    assert all(e in final for e in kept)


def test_millions_of_episodes_are_planned_as_they_run(tmp_path):
    """`--episodes 3000000` starts at once: jobs are planned lazily (planning them all first took
    over a minute, with nothing printed)."""
    from sim.evaluation.config import count_jobs, iter_jobs

    config = EvalConfig(tasks=(TASK,), scenes=("base",), episodes=3_000_000, resolution=16, max_steps=1)
    assert count_jobs(config, [EXPERT]) == 3_000_000
    first = next(iter_jobs(config, [EXPERT]))
    assert first.index == 0
    result = evaluate(config, {EXPERT: EXPERT}, tmp_path, progress=False, max_new_episodes=2)
    assert result.interrupted and len(result.records) == 2
