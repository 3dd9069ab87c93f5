"""The scripted experts solve every task and scene on a few seeds; success is not free."""

import numpy as np
import pytest

from fakes import state_only_env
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
