"""The waypoint targets (model/network/waypoints.py) on the scripted experts' own episodes of the
longer tasks: multi-goal's grasp and place points come in the instruction's order, each bound to
its object and container; pick-pour's grasp is the cup, its end the pour beside the bowl, and the orientation there the
tilt toward the bowl."""

from __future__ import annotations

import numpy as np
import pytest

from fakes import state_only_env
from model.network.waypoints import waypoint_targets
from sim import scene as S
from sim.seeds import episode_seed


def expert_episode(task: str, index: int):
    """(the episode, its actions (T, 10), the objects' starting positions (n, 3)) of a
    successful scripted episode."""
    env = state_only_env(task, "base")
    try:
        obs = env.reset(episode_seed(0, index, "train"))
        start = np.stack([env.object_pos(i) for i in range(len(env.episode.layout.objects))])
        expert, actions, done, info = env.expert(), [], False, {}
        expert.reset()
        while not done:
            action = expert.act(obs)[0]
            actions.append(action)
            obs, done, info = env.step(action)
        assert info["success"], f"the {task} expert failed on episode {index}"
        return env.episode, np.asarray(actions, np.float32), start
    finally:
        env.close()


def phases(points: np.ndarray, ahead: np.ndarray) -> list[np.ndarray]:
    """The distinct (grasp, place) pairs the frames are given while their grasp is ahead, in order."""
    out: list[np.ndarray] = []
    for p in points[ahead[:, 0]]:
        if not out or not np.array_equal(p, out[-1]):
            out.append(p)
    return out


@pytest.mark.slow
def test_multi_goal_waypoints_are_the_named_pairs_in_order():
    episode, actions, start = expert_episode("multi-goal", 1)
    points, ahead = waypoint_targets(actions, np.array([0]), np.array([len(actions)]))
    pairs = phases(points, ahead)
    assert len(episode.goals) >= 2 and len(pairs) == len(episode.goals)
    for (grasp, place), goal in zip((p.reshape(2, 3) for p in pairs), episode.goals):
        # the grasp at the object the goal names, nearer it than any other object
        assert np.linalg.norm(grasp[:2] - start[goal.obj, :2]) < 0.01
        assert np.argmin(np.linalg.norm(start[:, :2] - grasp[:2], axis=1)) == goal.obj
        # the release over its own container, inside the rim
        assert np.linalg.norm(place[:2] - start[goal.container, :2]) < S.BOWL_RADIUS - S.BOWL_WALL
        assert np.argmin(np.linalg.norm(start[:, :2] - place[:2], axis=1)) == goal.container
    # every frame before the last release is given a place point; none after it
    last_open = np.flatnonzero(np.diff((actions[:, 9] >= 0.5).astype(int)) == -1)[-1] + 1
    assert ahead[:last_open, 1].all() and not ahead[last_open + 1:, 1].any()


@pytest.mark.slow
def test_pick_pour_waypoints_are_the_cup_and_the_pour_beside_the_bowl():
    episode, actions, start = expert_episode("pick-pour", 0)
    points, ahead = waypoint_targets(actions, np.array([0]), np.array([len(actions)]))
    (pair,) = phases(points, ahead)  # one grasp, never released: its end is the episode's last action
    grasp, pour = pair.reshape(2, 3)
    bowl = next(i for i, o in enumerate(episode.layout.objects) if o.kind == "bowl")
    assert np.linalg.norm(grasp[:2] - start[episode.cup, :2]) < 0.01
    assert grasp[2] > start[episode.cup, 2]  # under the rim, above the cup's centre
    from sim import experts as E
    rim = start[episode.cup, 2] + S.CUP_HEIGHT
    assert abs(rim - E.POUR_GRASP_DEPTH - grasp[2]) < 0.003  # the expert's depth under the rim
    np.testing.assert_array_equal(pour, actions[-1, :3])
    assert np.linalg.norm(pour[:2] - start[bowl, :2]) < S.BOWL_RADIUS
    assert pour[2] > start[bowl, 2] + S.BOWL_WALL_HEIGHT + 0.1  # held above the rim to pour
    assert ahead[:, 1].all()
    # and its orientation: the tilt the expert pours with, to the side of the bowl's it stands on
    from sim.robot import rot6d
    rotated, _ = waypoint_targets(actions, np.array([0]), np.array([len(actions)]), rotation=True)
    np.testing.assert_array_equal(rotated[:, :6], points)
    side = 1.0 if start[bowl, 1] < 0 else -1.0
    tilt = E.rotx(side * E.POUR_TILT) @ E.rotz(np.pi / 2) @ E.TOP_DOWN
    np.testing.assert_allclose(rotated[:, 6:], np.tile(rot6d(tilt), (len(actions), 1)), atol=1e-5)
    wrong = E.rotx(-side * E.POUR_TILT) @ E.rotz(np.pi / 2) @ E.TOP_DOWN  # the other side's tilt
    assert np.abs(rotated[0, 6:] - rot6d(wrong)).max() > 0.5
