"""The grasp-yaw target of the waypoint head (ModelConfig.pixel_waypoint_yaw): the hand's yaw at
the grasp, folded by a quarter turn, read from the demo's own actions; continuous where the
expert's commanded yaw jumps across a cube's diagonal; a cube's is its face angle; weighted with
the grasp point in the loss; fed to the experts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fakes import state_only_env, tiny_config
from model.network.wam import GeoSemWAM
from model.network.waypoints import (WaypointHead, folded_yaw, folded_yaw_error, normalize_waypoints, waypoint_parts,
                                     waypoint_targets, waypoint_width)
from model.policy.policy import WAMPolicy
from model.training import train as T
from sim import experts as E
from sim.robot import rot6d
from sim.seeds import episode_seed
from test_model_wam import make_batch, randomize
from test_pixel_pathway import WIDTHS, config, inputs
from test_task_waypoints import expert_episode
from test_train_loop import wam_records
from test_waypoints import _episode, _observation

torch.set_num_threads(1)


def _rotz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_the_layouts_widths_name_their_parts():
    assert [waypoint_width(r, y) for r in (False, True) for y in (False, True)] == [6, 8, 12, 14]
    assert [waypoint_parts(w) for w in (6, 8, 12, 14)] == [(False, False), (False, True), (True, False), (True, True)]
    with pytest.raises(ValueError, match="no waypoint layout is 9 wide"):
        waypoint_parts(9)


def test_the_grasp_yaw_is_the_commanded_yaw_at_the_close_folded_by_a_quarter_turn():
    a = _episode([0, 0, 1, 1, 0, 0])
    for t, deg in enumerate([10, 20, 44, 50, 60, 70]):  # each frame commands its own yaw; the close is frame 2
        a[t, 3:9] = rot6d(_rotz(deg))
    points, ahead = waypoint_targets(a, np.array([0]), np.array([6]))
    rotated, _ = waypoint_targets(a, np.array([0]), np.array([6]), rotation=True)
    both, same = waypoint_targets(a, np.array([0]), np.array([6]), rotation=True, yaw=True)
    only, _ = waypoint_targets(a, np.array([0]), np.array([6]), yaw=True)
    assert both.shape == (6, 14) and only.shape == (6, 8)
    np.testing.assert_array_equal(both[:, :12], rotated)  # the other targets are untouched
    np.testing.assert_array_equal(only[:, :6], points)
    np.testing.assert_array_equal(same, ahead)
    np.testing.assert_allclose(both[:4, 12:], np.tile([np.cos(np.radians(176)), np.sin(np.radians(176))], (4, 1)),
                               atol=1e-6)
    # across a cube's diagonal the commanded yaw jumps by 90 degrees; the target does not move
    np.testing.assert_allclose(folded_yaw(rot6d(_rotz(44.0))), folded_yaw(rot6d(_rotz(-46.0))), atol=1e-6)
    np.testing.assert_allclose(folded_yaw(rot6d(_rotz(30.0))), folded_yaw(rot6d(_rotz(120.0))), atol=1e-6)
    # its error is an angle modulo a quarter turn
    yaws = folded_yaw(np.stack([rot6d(_rotz(d)) for d in (44.0, -46.0, 10.0, 20.0, 0.0, 45.0)]))
    np.testing.assert_allclose(folded_yaw_error(yaws[0::2], yaws[1::2]), [0.0, 10.0, 45.0], atol=1e-4)
    # the normalization leaves it as it is and maps the rest as before
    centre, half = np.arange(10, dtype=np.float32), np.full(10, 2.0, np.float32)
    n = normalize_waypoints(both, centre, half)
    np.testing.assert_allclose(n[:, :12], normalize_waypoints(rotated, centre, half))
    np.testing.assert_allclose(n[:, 12:], both[:, 12:])
    np.testing.assert_allclose(normalize_waypoints(only, centre, half)[:, :6], normalize_waypoints(points, centre, half))


@pytest.mark.slow
def test_a_cubes_grasp_yaw_target_is_its_face_angle_on_a_scripted_episode():
    seen = 0
    for index in range(6):
        episode, actions, _ = expert_episode("easy-pick", index)
        obj = episode.goals[0].obj
        if episode.layout.objects[obj].kind != "cube":
            continue
        env = state_only_env("easy-pick", "base")
        try:
            env.reset(episode_seed(0, index, "train"))
            cube = E.yaw_of(env.object_mat(obj))
        finally:
            env.close()
        points, ahead = waypoint_targets(actions, np.array([0]), np.array([len(actions)]), yaw=True)
        assert ahead[0, 0]
        np.testing.assert_allclose(points[0, 6:], [np.cos(4 * cube), np.sin(4 * cube)], atol=1e-4)
        seen += 1
    assert seen >= 2


def test_the_yaw_counts_as_one_more_waypoint_ahead_with_the_grasp():
    target, pred = torch.zeros(2, 14), torch.zeros(2, 14)
    pred[:, 12:] = 1.0
    grasp_only = torch.tensor([[True, False], [False, False]])
    place_only = torch.tensor([[False, True], [False, False]])
    # grasp ahead: the grasp point (0) and the yaw (1) count; the place point and its orientation do not
    assert WaypointHead.prediction_loss(pred, target, grasp_only).item() == pytest.approx(0.5)
    assert WaypointHead.prediction_loss(pred, target, place_only).item() == 0.0
    assert WaypointHead.prediction_loss(pred[:, [0, 1, 2, 3, 4, 5, 12, 13]], target[:, :8], grasp_only).item() \
        == pytest.approx(0.5)


def test_a_yaw_head_predicts_and_feeds_its_columns():
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_waypoint_input=True, pixel_relative=True,
                 pixel_waypoint_rot=True, pixel_waypoint_yaw=True)
    model = randomize(GeoSemWAM(cfg), scale=0.05)
    assert model.pixel_encoder.waypoint_proj.in_features == 14
    pixels = inputs(cfg)["pixels"]
    assert model.predict_waypoints(pixels).shape == (len(pixels), 14)
    batch = {**make_batch(cfg, B=len(pixels)), "pixels": pixels, "waypoints": torch.rand(len(pixels), 14) * 2 - 1,
             "waypoints_ahead": torch.ones(len(pixels), 2, dtype=torch.bool)}
    assert torch.isfinite(model(batch)["way"])
    # the experts read the yaw: changing only its columns of the token's input changes the token
    way = torch.zeros(1, 14)
    turned = way.clone()
    turned[:, 12:] = torch.tensor([0.0, 1.0])
    proj = model.pixel_encoder.waypoint_proj
    assert not torch.allclose(proj(way), proj(turned))
    with pytest.raises(ValueError, match="pixel_waypoint_yaw needs pixel_waypoints"):
        config(pixel_widths=WIDTHS, pixel_waypoint_yaw=True)


def test_a_run_with_the_yaw_target_trains_and_deploys_its_head(tiny_dataset, tmp_path):
    cfg = tiny_config(tiny_dataset, steps=2, ckpt_every=2, ae_steps=2)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), "pixel_widths": WIDTHS, "pixel_waypoints": 1.0,
                                           "pixel_waypoint_input": True, "pixel_relative": True,
                                           "pixel_waypoint_yaw": True})
    T.run(tmp_path / "run", cfg, progress=False)
    val = [r for r in wam_records(tmp_path / "run", split="val") if "val_waypoint_yaw_err_deg" in r]
    assert val and all(0.0 <= r["val_waypoint_yaw_err_deg"] <= 45.0 for r in val)
    policy = WAMPolicy(tmp_path / "run" / "export")
    assert policy.model.config.pixel_waypoint_yaw
    assert policy.act(_observation(tiny_dataset)).shape == (policy.chunk_size, 10)
