"""Calibrated cameras and triangulated waypoints (model/network/cameras.py, pixel_waypoint_rays):
projection and triangulation invert each other, the rig follows the arm through the state, the
random shift is undone, the geometry carries to a raised table, and a run calibrates, deploys and
resumes with it."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from fakes import TINY_MODEL, TINY_TRAIN
from model.network.cameras import CameraRig, calibration_from_dataset, pixel_intrinsics, project, triangulate
from model.network.pixel_encoder import shift_with_offset
from model.network.wam import GeoSemWAM
from model.network.waypoints import WaypointHead
from model.policy.policy import WAMPolicy
from model.training import train as T
from model.training.runconfig import add_layout, resolve_run_config
from sim.robot import rot6d_to_matrix
from test_augment import PATHWAY
from test_data_pipeline import write_synthetic
from test_pixel_pathway import WIDTHS, config, inputs
from test_waypoints import _observation

torch.set_num_threads(1)

RAYS = dict(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True, pixel_waypoint_input=True,
            pixel_waypoint_rays=True)


def look_at(eye, target) -> np.ndarray:
    """(4, 4) camera-to-base, OpenCV axes (x right, y down, z forward), at eye facing target."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.stack([x, np.cross(z, x), z], axis=1), eye
    return T


# A wrist camera 4 cm behind the TCP, looking along its z axis (the Panda's mount, sim/scene.py).
WRIST_MOUNT = np.eye(4)
WRIST_MOUNT[2, 3] = -0.04


def calibrate_dataset(path) -> None:
    """Give a synthetic dataset a real rig: a fixed third camera, the wrist camera on the TCP."""
    third = look_at(np.array([1.05, 0.0, 0.62]), [0.5, 0.0, 0.06])
    with h5py.File(path, "r+") as f:
        for demo in f["data"].values():
            obs = demo["obs"]
            n = len(obs["ee_pos"])
            tcp = np.tile(np.eye(4), (n, 1, 1))
            tcp[:, :3, :3] = np.stack([rot6d_to_matrix(r) for r in obs["ee_rot6d"][()]])
            tcp[:, :3, 3] = obs["ee_pos"][()]
            obs["third_extrinsics"][...] = np.tile(third, (n, 1, 1)).astype(np.float32)
            obs["wrist_extrinsics"][...] = (tcp @ WRIST_MOUNT).astype(np.float32)


def rig_and_states(center=(0.5, 0.0, 0.2), half=(0.3, 0.4, 0.2)):
    """A calibrated two-camera rig (third, wrist) and normalized states whose TCP points down."""
    third = look_at(np.array([1.05, 0.0, 0.62]), [0.5, 0.0, 0.06])
    A = pixel_intrinsics(np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]), (32, 32), (32, 32))
    S = 17
    rig = CameraRig(2, S, tuple(range(8, 17))).double()
    rig.calibrate(np.stack([third, WRIST_MOUNT]), np.array([False, True]), np.stack([A, A]),
                  np.zeros(S), np.ones(S), np.asarray(center), np.asarray(half))
    state = torch.zeros(3, S, dtype=torch.float64)
    state[:, 8:11] = torch.tensor([[0.45, 0.05, 0.45], [0.55, -0.1, 0.35], [0.5, 0.1, 0.3]], dtype=torch.float64)
    state[:, 11:17] = torch.tensor([1.0, 0, 0, 0, -1, 0], dtype=torch.float64)  # z down
    return rig, state


def test_pixel_intrinsics_map_image_coordinates_to_the_rays_of_the_pixel_centres():
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 31.5], [0, 0, 1]])
    A = pixel_intrinsics(K, (64, 64), (64, 64))
    # the first and last pixel centres are -1 and +1; the principal point is the centre
    for u, x in ((0, -1.0), (63, 1.0), (31.5, 0.0)):
        np.testing.assert_allclose(A @ [x, x, 1], [(u - 31.5) / 80, (u - 31.5) / 80, 1], atol=1e-12)
    # resized to 32 px the image coordinate of a ray stays the same (to the pixel-centre convention)
    half = pixel_intrinsics(K, (64, 64), (32, 32))
    np.testing.assert_allclose((half @ [1, 1, 1])[:2], (A @ [1, 1, 1])[:2], rtol=0.02)


def test_triangulation_inverts_projection_and_follows_the_arm():
    rig, state = rig_and_states()
    cams = rig(state)  # (3, 2, 3, 4)
    # the wrist camera moves with the TCP: its centre is 4 cm above the TCP (z down), normalized
    o = cams[:, 1, :, 3] * rig.position_half + rig.position_center
    torch.testing.assert_close(o, state[:, 8:11] + torch.tensor([0, 0, 0.04], dtype=torch.float64))
    points = torch.tensor([[[0.1, 0.2, -0.8], [0.3, -0.4, -0.5]]], dtype=torch.float64).expand(3, -1, -1)
    uv, front = project(points, cams)
    assert front.all() and uv.shape == (3, 2, 2, 2)
    torch.testing.assert_close(triangulate(uv, cams), points, atol=1e-6, rtol=0)
    # a point a table rise higher is found there, by the same geometry (nothing was fitted)
    raised = points + torch.tensor([0, 0, 0.04 / 0.2], dtype=torch.float64)
    torch.testing.assert_close(triangulate(project(raised, cams)[0], cams), raised, atol=1e-6, rtol=0)
    # gradients reach the image coordinates
    uv.requires_grad_(True)
    triangulate(uv, cams).sum().backward()
    assert uv.grad.abs().sum() > 0


def test_a_shifted_image_point_is_moved_back_to_where_the_camera_saw_it():
    torch.manual_seed(0)
    x = torch.zeros(64, 1, 9, 9)
    x[:, :, 4, 4] = 1.0  # a dot at the image centre: image coordinates (0, 0)
    y, moved = shift_with_offset(x, 2)
    flat = y[:, 0].flatten(1).argmax(1)
    seen = torch.stack([flat % 9, flat // 9], 1).double() * 2 / 8 - 1  # where the dot is now (x, y)
    torch.testing.assert_close(seen - moved.double(), torch.zeros(64, 2, dtype=torch.float64))
    assert moved.abs().max() > 0


def test_the_ray_head_triangulates_the_grasp_and_regresses_the_place():
    torch.manual_seed(0)
    rig, state = rig_and_states()
    head = WaypointHead(2 * 2 * 4, rays=2).double()
    keypoints = torch.rand(3, 16, dtype=torch.float64) * 2 - 1
    cams = rig(state)
    out = head(keypoints, cams)
    uv = head.image_points(keypoints)
    torch.testing.assert_close(out[:, :3], triangulate(uv[:, :, None], cams)[:, 0])
    torch.testing.assert_close(out[:, 3:], head.net(keypoints)[:, 3:])
    moved = torch.full((3, 2, 2), 0.1, dtype=torch.float64)
    torch.testing.assert_close(head.image_points(keypoints, moved), uv - 0.1)
    with pytest.raises(ValueError, match="cameras"):
        head(keypoints)


def test_the_option_needs_the_deployed_head_and_two_cameras():
    with pytest.raises(ValueError, match="pixel_waypoint_input"):
        config(**{**RAYS, "pixel_waypoint_input": False})
    with pytest.raises(ValueError, match="two cameras"):
        config(**RAYS, cameras=("third",))


def test_an_uncalibrated_rig_refuses_to_run():
    model = GeoSemWAM(config(**RAYS))
    x = inputs(model.config)
    with pytest.raises(RuntimeError, match="not calibrated"):
        model.pixel_encoder.encode(x["pixels"], state=x["state"])


def _rays_model(**kw):
    """A float64 model with rays (and `kw`), its rig calibrated by rig_and_states."""
    torch.manual_seed(0)
    model = GeoSemWAM(config(**RAYS, **kw)).double().eval()
    rig, _ = rig_and_states()
    model.pixel_encoder.rig.load_state_dict(rig.state_dict())
    return model


def _assert_cached_equals_joint(model):
    """Perturb the weights, then check the cached path against the joint pass; returns the inputs,
    the level and the cache for further checks."""
    for p in model.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    x = {k: (v.double() if v.is_floating_point() else v) for k, v in inputs(model.config).items()}
    s = torch.full((2,), 0.4, dtype=torch.float64)
    cache, _ = model.prefill(x["latent0"], x["state"], x["text"], x["text_mask"], pixels=x["pixels"])
    _, xa, emb, _, _ = model._joint(x["latent0"][:, None], None, x["noise"], s, x["state"], x["text"],
                                    x["text_mask"], pixels=x["pixels"])
    torch.testing.assert_close(model.action_velocity(x["noise"], s, cache), model.action_head(xa, emb),
                               atol=1e-10, rtol=0)
    return x, s, cache


def test_the_cached_path_equals_the_joint_pass_with_rays():
    _assert_cached_equals_joint(_rays_model())


def test_a_run_calibrates_its_rig_from_the_data_and_the_policy_deploys_it(tmp_path):
    data = write_synthetic(tmp_path / "d.hdf5", episodes=4, length=12)
    calibrate_dataset(data)
    calib = calibration_from_dataset(data, ("third", "wrist"), (32, 32))
    assert calib["on_arm"].tolist() == [False, True]
    np.testing.assert_allclose(calib["mount"][1], WRIST_MOUNT, atol=1e-6)
    overrides = {f"model.{k}": v for k, v in {**TINY_MODEL, **PATHWAY, "pixel_waypoint_rays": True}.items()}
    overrides.update({f"train.{k}": v for k, v in {**TINY_TRAIN, "steps": 3, "ae_steps": 2}.items()})
    cfg = add_layout(resolve_run_config([data], "geosem", "tiny", None, overrides))
    run = tmp_path / "run"
    T.run(run, cfg, progress=False)
    policy = WAMPolicy(run, steps=2, seed=0)
    rig = policy.model.pixel_encoder.rig
    assert bool(rig.calibrated) and rig.on_arm.tolist() == [False, True]
    torch.testing.assert_close(rig.mount.double(), torch.from_numpy(calib["mount"]), atol=1e-6, rtol=0)
    assert np.isfinite(policy.act(_observation(data))).all()


def test_a_camera_that_moves_on_its_own_cannot_be_calibrated(tmp_path):
    data = write_synthetic(tmp_path / "d.hdf5", episodes=1, length=12)
    with h5py.File(data, "r+") as f:
        ext = f["data/demo_0/obs/third_extrinsics"]
        ext[3, 0, 3] = 0.5  # the third camera jumps once
    with pytest.raises(ValueError, match="neither fixed nor rigid"):
        calibration_from_dataset(data, ("third", "wrist"), (32, 32))


def test_the_experts_read_the_tcp_height_above_the_predicted_point_so_a_raised_table_moves_nothing():
    model = _rays_model(pixel_relative=True, state_height="waypoint")
    rig, z, grip = model.pixel_encoder.rig, model.config.tcp_columns[2], model.config.gripper_column
    x = inputs(model.config)
    state = x["state"].double()
    way = torch.rand(2, 6, dtype=torch.float64) * 2 - 1
    out = model._expert_state(state, way)
    ref = torch.where((state[:, grip] < 0.8)[:, None], way[:, 3:], way[:, :3])
    metres = ((state[:, z] * rig.state_half[z] + rig.state_center[z])
              - (ref[:, 2] * rig.position_half[2] + rig.position_center[2]))
    torch.testing.assert_close(out[:, z] * rig.state_half[z], metres)
    others = [c for c in range(state.shape[1]) if c != z]
    torch.testing.assert_close(out[:, others], state[:, others], rtol=0, atol=0)
    raised = state.clone()  # the TCP and both predicted points 4 cm higher: the experts read the same state
    raised[:, z] += 0.04 / rig.state_half[z]
    lifted = way.clone()
    lifted[:, [2, 5]] += 0.04 / rig.position_half[2]
    torch.testing.assert_close(model._expert_state(raised, lifted), out)
    absolute = GeoSemWAM(config(**RAYS)).double()
    assert absolute._expert_state(state, way) is state
    with pytest.raises(ValueError, match="state_height"):
        config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_waypoint_input=True, state_height="waypoint")


def test_the_cached_path_equals_the_joint_pass_with_the_height_above_the_point():
    model = _rays_model(pixel_relative=True, state_height="waypoint")
    x, s, cache = _assert_cached_equals_joint(model)
    plain = GeoSemWAM(config(**RAYS, pixel_relative=True)).double().eval()  # the same weights reading the absolute height
    plain.load_state_dict(model.state_dict())
    cache_abs, _ = plain.prefill(x["latent0"], x["state"], x["text"], x["text_mask"], pixels=x["pixels"])
    assert (plain.action_velocity(x["noise"], s, cache_abs) - model.action_velocity(x["noise"], s, cache)).abs().max() > 1e-6
