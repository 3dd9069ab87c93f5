"""Meta-World v3 as a suite (sim/metaworld_suite.py): seeded collection, experts, aligned images,
what the policy sees, and the evaluation record."""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from geosem_cli.main import app
from geosem_common import schema
from geosem_common.policy import EXPERT
from sim import metaworld_suite as MW
from sim.collect import CollectConfig, collect
from sim.env import make_env
from sim.loop import run_loop
from sim.recording import record_episode
from sim.seeds import episode_seed


def test_the_task_table_covers_the_fifty_tasks_in_dp3s_four_groups():
    import metaworld.env_dict as E

    assert sorted(MW.TASKS) == sorted(E.ALL_V3_ENVIRONMENTS)
    sizes = {g: sum(1 for _, grp in MW.TASKS.values() if grp == g) for g in MW.GROUPS}
    assert sizes == {"easy": 28, "medium": 11, "hard": 6, "very hard": 5}
    assert list(MW.MT10) == list(E.MT10_V3)
    assert MW.expand("metaworld/mt10") == [MW.PREFIX + t for t in MW.MT10]
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        MW.expand("metaworld/pick-place-v2")


def test_an_episode_collected_twice_with_the_same_seed_is_bit_identical_whatever_numpys_global_state():
    records = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)  # Meta-World's own generator draws the layout, not numpy's
        with make_env("metaworld/reach-v3", resolution=24) as env:
            records.append(record_episode(env, episode_seed(5, 0)))
    a, b = records
    assert a.success and a.attrs == b.attrs and a.obs.keys() == b.obs.keys()
    np.testing.assert_array_equal(a.actions, b.actions)
    for key in a.obs:
        np.testing.assert_array_equal(a.obs[key], b.obs[key], err_msg=key)
    with make_env("metaworld/reach-v3", resolution=24) as env:
        other = record_episode(env, episode_seed(5, 1))
    assert not np.array_equal(other.obs["third_rgb"][0], a.obs["third_rgb"][0])  # another seed, another layout


@pytest.mark.parametrize("task", ["reach-v3", "button-press-v3", "drawer-close-v3"])
def test_the_expert_succeeds_within_the_step_cap(task):
    with make_env(MW.PREFIX + task, resolution=16, modalities=("rgb",)) as env:
        result = run_loop(env, episode_seed(0, 0), EXPERT)
    assert result.success and result.steps < MW.MAX_STEPS


def test_depth_and_segmentation_line_up_with_the_object_body():
    with make_env("metaworld/pick-place-v3", resolution=64) as env:
        obs = env.reset(episode_seed(0, 3))
        body = env.model.body("obj").id
        pos = env.data.xpos[body]
        for cam in ("third", "wrist"):
            T = obs[f"{cam}_extrinsics"].astype(np.float64)  # camera-to-world, OpenCV axes
            p = np.linalg.inv(T) @ np.append(pos, 1.0)
            if p[2] <= 0:
                continue
            K = env.intrinsics[cam]
            u, v = (K @ (p[:3] / p[2]))[:2]
            mask = obs[f"{cam}_instance"] == body
            assert mask.any(), cam
            assert (obs[f"{cam}_seg"][mask] == schema.METAWORLD_CLASS_NAMES.index("object")).all()
            rows, cols = np.nonzero(mask)
            assert abs(cols.mean() - u) < 3 and abs(rows.mean() - v) < 3, (cam, u, v, cols.mean(), rows.mean())
            # the puck is 4 cm across: its pixels lie within that of the body's depth along the axis
            assert abs(np.median(obs[f"{cam}_depth"][mask]) - p[2]) < 0.04, cam
        classes = set(np.unique(obs["third_seg"]).tolist())
        assert {schema.METAWORLD_CLASS_NAMES.index(c) for c in ("table", "robot", "object")} <= classes


def test_the_policys_observation_holds_no_privileged_key():
    with make_env("metaworld/pick-place-v3", resolution=16) as env:
        obs = env.reset(episode_seed(0, 0))
        images = {f"{c}_{m}" for c in schema.CAMERAS for m in ("rgb", "depth", "seg", "instance", "extrinsics")}
        assert set(obs) == images | {"ee_pos", "gripper_opening", "instruction"}
        raw = env._raw  # the expert's vector: hand, gripper, object poses, goal
        assert np.allclose(obs["ee_pos"], raw[:3]) and not np.allclose(obs["ee_pos"], raw[4:7])
        assert obs["instruction"] == "pick up the puck and place it at the goal"


def test_a_collected_file_is_a_metaworld_dataset_in_our_schema(tmp_path):
    out = tmp_path / "mw.hdf5"
    summary = collect(CollectConfig("metaworld/reach-v3", 2, out, resolution=16, seed=1))
    info = schema.validate(out)
    assert summary.kept == 2 and info.suite == "metaworld" and info.action_dim == 4
    assert info.class_names == schema.METAWORLD_CLASS_NAMES and info.control_hz == 80.0
    with h5py.File(out, "r") as f:
        assert json.loads(f["data"].attrs["state_keys"]) == ["ee_pos", "gripper_opening"]
        g = f["data/demo_0"]
        assert g["actions"].shape[1] == 4 and np.abs(g["actions"][()]).max() <= 1.0
        assert "joint_pos" not in g["obs"]


def test_geosem_eval_of_the_expert_writes_metaworlds_success_per_episode(tmp_path):
    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["eval", "--policy", "expert", "--task", "metaworld/reach-v3,metaworld/button-press-v3",
                                 "--episodes", "1", "--resolution", "16", "--out", str(out)])
    assert r.exit_code == 0, r.output
    episodes = json.loads((out / "eval_info.json").read_text())["episodes"]
    assert sorted(e["task"] for e in episodes) == ["metaworld/button-press-v3", "metaworld/reach-v3"]
    for e in episodes:
        assert e["success"] is True and e["failure"] is None and 0 < e["steps"] < MW.MAX_STEPS
        assert e["seed"] >= 2**30  # evaluation seeds: never a collection seed


@pytest.fixture(scope="module")
def metaworld_run(tmp_path_factory):
    """A tiny run (tests/fakes.py) trained 6 steps on 3 collected reach-v3 episodes at 32 px."""
    import torch

    from fakes import tiny_config
    from model.training import train as T

    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("metaworld")
    data = folder / "reach.hdf5"
    collect(CollectConfig("metaworld/reach-v3", 3, data, resolution=32, seed=2))
    T.run(folder / "run", tiny_config(data, steps=6, ckpt_every=6), progress=False)
    return folder / "run", data


def test_a_run_on_metaworld_data_takes_the_suites_action_and_state(metaworld_run):
    from model.policy.policy import WAMPolicy
    from model.training import checkpoint as ckpt

    run_dir, _ = metaworld_run
    cfg = ckpt.model_config(ckpt.load(run_dir).config, run_dir)
    assert (cfg.suite, cfg.action_dim, cfg.state_dim, cfg.state_keys) == ("metaworld", 4, 4, ("ee_pos", "gripper_opening"))
    policy = WAMPolicy(run_dir, seed=0)
    with make_env("metaworld/reach-v3", resolution=32, modalities=("rgb",)) as env:
        chunk = policy.act(env.reset(episode_seed(0, 0, "eval")))
        assert chunk.shape == (policy.chunk_size, 4) and np.isfinite(chunk).all()
        result = run_loop(env, episode_seed(0, 1, "eval"), policy, max_steps=6)  # closed loop, Meta-World's action
    assert result.steps == 6 and result.failure is not None and not result.success


def test_the_waypoint_recipes_refuse_metaworld_data_in_one_sentence(metaworld_run, tmp_path):
    _, data = metaworld_run
    r = CliRunner().invoke(app, ["train", str(data), "--out", str(tmp_path / "run")])  # the default recipe: pathway
    assert r.exit_code == 2 and "--recipe paper" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "run").exists()


def test_the_table_of_many_metaworld_tasks_shows_dp3s_groups_and_their_mean():
    from sim.evaluation.episode import EpisodeRecord
    from sim.evaluation.stats import summarize
    from sim.evaluation.table import format_table

    tasks = [MW.PREFIX + t for t in MW.MT10]
    from sim.loop import Failure

    limit = f"{Failure.STEP_LIMIT} ({MW.MAX_STEPS}) reached"
    records = [EpisodeRecord("p", t, "base", i, i, success=(i < k), steps=10, failure=None if i < k else limit)
               for k, t in enumerate(tasks) for i in range(10)]  # task k succeeds k times of 10
    s = summarize(records)["p"]
    easy = [k for k, t in enumerate(tasks) if MW.group_of(t) == "easy"]
    assert s["groups"]["easy"]["tasks"] == len(easy)
    assert s["groups"]["easy"]["success_rate"] == pytest.approx(np.mean(easy) / 10)
    assert s["average"]["success_rate"] == pytest.approx(np.mean(range(10)) / 10)
    table = format_table(summarize(records), tasks, ["base"], ["p"])
    header = table.splitlines()[0]
    assert header.split()[:3] == ["policy", "easy", f"({len(easy)})"] and "average" in header
    assert "metaworld/reach-v3" not in header
