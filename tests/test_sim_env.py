"""Observations: keys, shapes, dtypes and units; every visible pixel has a class; determinism."""

import numpy as np
import pytest

from geosem_common.schema import (ACTION_DIM, CAMERAS, CLASS_IDS, CLASS_NAMES, DEPTH_RANGE, STATE_DIMS,
                                  obs_keys)
from sim.env import EnvConfig, SimulationDiverged, make_env
from sim.tasks import check_scene, check_task

RES = 32


@pytest.fixture(scope="module")
def env():
    e = make_env("easy-pick", "base", RES)
    yield e
    e.close()


def test_observation_matches_the_schema(env):
    obs = env.reset(3)
    for key, dtype in obs_keys(CAMERAS).items():
        assert key in obs, key
        assert obs[key].dtype == np.dtype(dtype), key
    for cam in CAMERAS:
        assert obs[f"{cam}_rgb"].shape == (RES, RES, 3)
        for m in ("depth", "seg", "instance"):
            assert obs[f"{cam}_{m}"].shape == (RES, RES)
        assert obs[f"{cam}_extrinsics"].shape == (4, 4)
    for key, dim in STATE_DIMS.items():
        assert obs[key].shape == (dim,)
    assert obs["instruction"] == env.instruction and "bowl" in obs["instruction"]


def test_state_units(env):
    obs = env.reset(4)
    assert 0.075 < obs["gripper_opening"][0] <= 0.0801  # open at reset: 2 x 0.04 m
    pos, rot = env.kin.fk(obs["joint_pos"])
    np.testing.assert_allclose(obs["ee_pos"], pos, atol=2e-3)  # physics settles within mm of FK
    r6 = obs["ee_rot6d"].astype(np.float64)
    assert abs(np.linalg.norm(r6[:3]) - 1) < 1e-5 and abs(np.dot(r6[:3], r6[3:])) < 1e-5
    assert obs["ee_pos"][2] > 0.3  # home pose is ~0.49 m above the base


def test_every_visible_pixel_has_a_class(env):
    for seed in (0, 1):
        obs = env.reset(seed)
        for cam in CAMERAS:
            seg, depth = obs[f"{cam}_seg"], obs[f"{cam}_depth"]
            assert seg.max() < len(CLASS_NAMES)
            assert depth.min() >= DEPTH_RANGE[0] and depth.max() <= DEPTH_RANGE[1]
            # background <=> nothing was drawn there (depth at the far clip)
            far = depth >= DEPTH_RANGE[1] - 1e-4
            np.testing.assert_array_equal(seg == 0, far)
        # the third-person camera sees the table, mat, robot, the object and the bowl
        seen = set(np.unique(obs["third_seg"]).tolist())
        kind = env.episode.layout.objects[0].kind
        assert {CLASS_IDS[c] for c in ("table", "mat", "robot", kind, "bowl")} <= seen


def test_instance_ids_are_object_bodies(env):
    obs = env.reset(0)
    seg, inst = obs["third_seg"], obs["third_instance"]
    scenery = np.isin(seg, [CLASS_IDS[c] for c in ("background", "table", "mat", "robot")])
    assert np.all(inst[scenery] == -1)
    assert np.all(inst[~scenery] >= 0)
    bodies = {env.model.body(f"obj{i}").id for i in range(len(env.episode.layout.objects))}
    assert set(np.unique(inst[~scenery]).tolist()) <= bodies


def test_intrinsics_and_extrinsics_project_the_object_onto_its_pixels():
    e = make_env("easy-pick", "base", 96)
    try:
        obs = e.reset(2)
        kind = e.episode.layout.objects[0].kind
        p = np.append(e.object_pos(0), 1.0)
        k = e.intrinsics["third"]
        cam_from_base = np.linalg.inv(obs["third_extrinsics"].astype(np.float64))
        x, y, z = (cam_from_base @ p)[:3]
        u, v = k[0, 0] * x / z + k[0, 2], k[1, 1] * y / z + k[1, 2]
        ui, vi = int(round(u)), int(round(v))
        assert 0 <= ui < 96 and 0 <= vi < 96
        assert obs["third_seg"][vi, ui] == CLASS_IDS[kind]
        # depth is along the optical axis: the object's near face is a few cm in front of its centre
        assert z - 0.05 < obs["third_depth"][vi, ui] < z
    finally:
        e.close()


def test_reset_is_deterministic_and_seeds_differ(env):
    a = env.reset(11)
    layout_a = [(o.kind, o.color, o.xy) for o in env.episode.layout.objects]
    b = env.reset(11)
    for key in obs_keys(CAMERAS):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    env.reset(12)
    assert [(o.kind, o.color, o.xy) for o in env.episode.layout.objects] != layout_a


def test_steps_are_deterministic(env):
    runs = []
    for _ in range(2):
        obs = env.reset(5)
        ex = env.expert()
        for _ in range(15):
            obs, _, _ = env.step(ex.act(obs)[0])
        runs.append(obs)
    for key in ("joint_pos", "ee_pos", "third_rgb", "wrist_depth"):
        np.testing.assert_array_equal(runs[0][key], runs[1][key])


def test_each_scene_changes_the_mat_or_the_table():
    obs, top, std = {}, {}, {}
    for v in ("base", "b1", "b2", "d", "v3"):
        e = make_env("easy-pick", v, 64, cameras=("third",), modalities=("rgb", "seg"))
        o = e.reset(0)
        top[v] = e.episode.layout.mat_top
        mat = o["third_seg"] == CLASS_IDS["mat"]
        obs[v] = o["third_rgb"][mat].astype(np.float64)
        std[v] = obs[v].std(axis=0).mean()
        e.close()
    assert top["d"] == pytest.approx(top["base"] + 0.04)
    assert obs["b1"].mean(0)[0] > obs["base"].mean(0)[0] + 60  # yellow: much more red channel
    assert std["b2"] > 3 * std["b1"]  # the checker texture, against a uniform mat
    assert std["v3"] > 3 * std["b1"] and top["v3"] == top["base"]  # the selection scene's ruled mat


def test_bad_actions_and_configs_are_rejected(env):
    env.reset(0)
    with pytest.raises(ValueError, match="10 finite numbers"):
        env.step(np.zeros(ACTION_DIM - 1))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(ACTION_DIM, np.nan))
    with pytest.raises(ValueError, match="unknown task"):
        EnvConfig("nope")
    with pytest.raises(ValueError, match="unknown scene 'b3'"):
        EnvConfig("easy-pick", "b3")
    with pytest.raises(ValueError, match=r"resolution \(4\)"):
        EnvConfig("easy-pick", resolution=4)


def test_non_finite_physics_raises(env):
    obs = env.reset(0)
    env.data.qvel[0] = np.nan
    with pytest.raises(SimulationDiverged):
        env.step(env.expert().act(obs)[0])


def test_tasks_and_scenes_have_one_check_with_one_sentence():
    assert check_task("pick-pour") == "pick-pour" and check_scene("d") == "d" and check_scene("v2") == "v2"
    with pytest.raises(ValueError, match=r"^unknown task 'fly'; expected one of easy-pick, multi-pick, multi-goal, pick-pour or metaworld/<task>$"):
        check_task("fly")
    with pytest.raises(ValueError, match=r"^unknown scene 'b3'; expected one of base, b1, b2, d, v1, v2, v3$"):
        check_scene("b3")


def test_tcp_state_is_the_forward_kinematics_of_the_joints_it_is_recorded_with(env):
    from sim.robot import PandaKinematics, rot6d

    kin = PandaKinematics()
    obs = env.reset(3)
    expert = env.expert()
    worst = 0.0
    for _ in range(8):
        # in float64, from the simulator's own state: the observation is taken after mj_forward
        q = env.data.qpos[env._arm_qadr]
        pos, rot = kin.fk(q)
        sim_pos, sim_rot = env.tcp_pose()
        worst = max(worst, np.abs(sim_pos - pos).max(), np.abs(rot6d(sim_rot) - rot6d(rot)).max())
        # and what is recorded (float32) is that pose rounded
        pos32, rot32 = kin.fk(obs["joint_pos"].astype(np.float64))
        np.testing.assert_allclose(obs["ee_pos"], pos32, atol=2e-6)
        np.testing.assert_allclose(obs["ee_rot6d"], rot6d(rot32), atol=2e-6)
        obs, done, _ = env.step(expert.act(obs)[0])
    assert worst < 1e-9
