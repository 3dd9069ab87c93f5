"""The scripted experts solve every task and scene on a few seeds; success is not free."""

import numpy as np
import pytest

from fakes import state_only_env
from sim.experts import APPROACH_HEIGHT
from sim.seeds import episode_seed


def run(env, policy, seed):
    obs = env.reset(seed)
    if policy is None:
        policy = env.expert()
    policy.reset()
    done, info, trace = False, {"success": False}, []
    while not done:
        obs, done, info = env.step(policy.act(obs)[0])
        trace.append(obs)
    return info["success"], trace


def small_env(task, scene):
    # The experts read the simulator state, not pixels: no rendering keeps this fast.
    return state_only_env(task, scene)


@pytest.mark.parametrize(
    "task,scene,index",
    [("easy-pick", "base", 0), ("multi-pick", "base", 0)]
    + [pytest.param(*case, marks=pytest.mark.slow) for case in (
        ("easy-pick", "b1", 1), ("easy-pick", "b2", 2), ("easy-pick", "d", 3), ("multi-pick", "d", 1),
        ("multi-goal", "base", 1), ("pick-pour", "base", 0), ("pick-pour", "d", 2))],
)
def test_expert_succeeds(task, scene, index):
    env = small_env(task, scene)
    try:
        ok, _ = run(env, None, episode_seed(0, index, "train"))
        assert ok, f"{task}/{scene} expert failed on episode {index}"
    finally:
        env.close()


def test_expert_really_grasps_and_lifts():
    env = small_env("easy-pick", "base")
    try:
        obs = env.reset(7)
        ex = env.expert()
        lifted_while_held = False
        done = False
        while not done:
            obs, done, info = env.step(ex.act(obs)[0])
            if env.object_pos(0)[2] > env.episode.layout.mat_top + 0.08 and env.touching_fingers(0):
                lifted_while_held = True
                assert obs["gripper_opening"][0] > 0.02  # closed on the object, not on itself
        assert lifted_while_held and info["success"]
    finally:
        env.close()


class HoldStill:
    """A policy that keeps the TCP where it started with the gripper open."""

    def __init__(self):
        self.action = None

    def reset(self):
        self.action = None

    def act(self, obs):
        if self.action is None:
            self.action = np.concatenate([obs["ee_pos"], obs["ee_rot6d"], [0.0]]).astype(np.float32)
        return self.action[None]


def test_doing_nothing_fails_and_runs_to_the_step_limit():
    env = small_env("easy-pick", "base")
    try:
        ok, trace = run(env, HoldStill(), 3)
        assert not ok
        assert len(trace) == env.max_steps
        # and the hand really stayed put
        assert np.abs(trace[-1]["ee_pos"] - trace[0]["ee_pos"]).max() < 0.01
    finally:
        env.close()


def test_pour_success_counts_the_balls():
    env = small_env("pick-pour", "base")
    try:
        env.reset(0)
        assert env.balls_in_bowl() == 0 and not env.success()
        # put the balls into the bowl by hand: success follows the count and the threshold
        bowl = env.object_pos(1)
        ep = env.episode
        for k, b in enumerate(ep.balls):
            adr = env.model.jnt_qposadr[env.model.body_jntadr[env.model.body(f"obj{b}").id]]
            if k < ep.min_balls:
                env.data.qpos[adr:adr + 3] = bowl + [0.03 * np.cos(k), 0.03 * np.sin(k), 0.02]
        import mujoco

        mujoco.mj_forward(env.model, env.data)
        assert env.balls_in_bowl() == ep.min_balls and env.success()
    finally:
        env.close()


def expert_actions(task, seed, detour=0.0):
    """(T, ACTION_DIM) the expert's actions over one episode, and whether it succeeded."""
    env = state_only_env(task, expert_detour=detour)
    try:
        obs, actions, done = env.reset(seed), [], False
        ex = env.expert()
        while not done:
            actions.append(ex.act(obs)[0])
            obs, done, info = env.step(actions[-1])
        return np.stack(actions), info["success"]
    finally:
        env.close()


def descent_offsets(actions):
    """The horizontal distance (m) of each commanded TCP position below the first approach's
    height from the first grasp's point, over the frames before that grasp closes."""
    close = int(np.argmax(actions[:, 9] > 0.5))
    grasp = actions[close, :3]
    before = actions[:close, :3]
    low = before[:, 2] < grasp[2] + APPROACH_HEIGHT - 1e-6
    return np.linalg.norm(before[low, :2] - grasp[:2], axis=1), grasp


@pytest.mark.parametrize("task", ["easy-pick", pytest.param("pick-pour", marks=pytest.mark.slow)])
def test_the_detour_approaches_from_the_side_and_grasps_where_the_straight_expert_does(task):
    seed = episode_seed(0, 0, "train")
    straight, ok = expert_actions(task, seed)
    assert ok
    off, grasp = descent_offsets(straight)
    assert off.max() < 1e-3  # without a detour the descent is straight down (the object may settle 0.1 mm)

    detoured, ok = expert_actions(task, seed, detour=0.06)
    assert ok, f"the {task} expert failed with a 6 cm detour"
    again, _ = expert_actions(task, seed, detour=0.06)
    np.testing.assert_array_equal(again, detoured)  # drawn from the episode's seed
    off_d, grasp_d = descent_offsets(detoured)
    assert 0.0 < off_d.max() <= 0.06 + 1e-9 and off_d[0] == off_d.max()  # off to the side, then closing in
    np.testing.assert_allclose(grasp_d, grasp, atol=2e-3)  # the same grasp: the labels do not move
    assert len(detoured) > len(straight)  # the diagonal descent takes steps of its own


def test_the_detour_is_refused_outside_its_range():
    from sim.experts import DETOUR_MAX

    for bad in (-0.01, DETOUR_MAX + 0.01):
        with pytest.raises(ValueError, match="detour"):
            state_only_env("easy-pick", expert_detour=bad)
