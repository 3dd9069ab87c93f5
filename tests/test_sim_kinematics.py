"""MuJoCo and Pinocchio agree on the Panda's kinematics; IK reaches what FK produced."""

import numpy as np
import pytest

from sim.robot import HOME_QPOS, PandaKinematics, rot6d, rot6d_to_matrix


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


@pytest.fixture(scope="module")
def robot_model():
    import mujoco

    from sim.scene import EpisodeLayout, scene_mjcf

    model = mujoco.MjModel.from_xml_string(scene_mjcf(EpisodeLayout("base", [])))
    return model, mujoco.MjData(model)


def test_tcp_pose_agrees_over_random_configurations(kin, robot_model):
    import mujoco

    model, data = robot_model
    site = model.site("tcp").id
    rng = np.random.default_rng(0)
    worst_pos = worst_rot = 0.0
    for _ in range(200):
        q = rng.uniform(kin.lower, kin.upper)
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        pos, rot = kin.fk(q)
        worst_pos = max(worst_pos, np.abs(data.site_xpos[site] - pos).max())
        worst_rot = max(worst_rot, np.abs(data.site_xmat[site].reshape(3, 3) - rot).max())
    assert worst_pos < 1e-6
    assert worst_rot < 1e-6


def test_joint_order_and_limits_match(kin, robot_model):
    model, _ = robot_model
    for i in range(7):
        j = model.joint(f"panda_joint{i + 1}")
        assert j.qposadr[0] == i
        np.testing.assert_allclose(model.jnt_range[j.id], [kin.lower[i], kin.upper[i]])


def test_ik_reaches_targets_produced_by_fk(kin):
    rng = np.random.default_rng(1)
    for _ in range(30):
        q_true = np.clip(HOME_QPOS + rng.normal(0, 0.35, 7), kin.lower, kin.upper)
        pos, rot = kin.fk(q_true)
        res = kin.ik(pos, rot, HOME_QPOS, iters=200)
        assert res.converged, (res.pos_error, res.rot_error)
        p2, r2 = kin.fk(res.q)
        assert np.abs(p2 - pos).max() < 1e-3
        assert np.abs(r2 - rot).max() < 1e-2


def test_ik_reports_an_unreachable_target(kin):
    res = kin.ik([2.0, 0.0, 0.5], np.diag([1.0, -1.0, -1.0]), HOME_QPOS, iters=100)
    assert not res.converged
    assert res.pos_error > 0.5


def test_rot6d_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        if np.linalg.det(q) < 0:
            q[:, 2] *= -1
        np.testing.assert_allclose(rot6d_to_matrix(rot6d(q)), q, atol=1e-12)
    # the layout is (r00, r10, r20, r01, r11, r21)
    m = np.arange(9.0).reshape(3, 3)
    np.testing.assert_array_equal(rot6d(m), [0, 3, 6, 1, 4, 7])
