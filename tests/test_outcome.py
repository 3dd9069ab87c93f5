"""The failure classifier names what scripted failures did, from the simulator state alone."""

from __future__ import annotations

import numpy as np

from fakes import state_only_env
from sim.experts import ScriptedExpert, pick_and_place, script_pick_place
from sim.loop import run_loop
from sim.outcome import Reason
from sim.seeds import episode_seed


def small_env(task):
    # the classifier reads object poses and contacts, not pixels: no rendering keeps this fast
    return state_only_env(task)


class Scripted:
    """A policy from an expert script, built against the episode's env at reset."""

    def __init__(self, env, script):
        self.env, self.script = env, script

    def reset(self):
        self.expert = ScriptedExpert(self.env, self.script)

    def act(self, obs):
        return self.expert.act(obs)


def run(env, script, seed_index=0, max_steps=None):
    policy = Scripted(env, script)
    return run_loop(env, episode_seed(0, seed_index, "train"), policy, max_steps=max_steps)


def test_the_expert_succeeds_without_a_reason():
    env = small_env("easy-pick")
    result = run(env, script_pick_place)
    assert result.success and result.reason is None


def test_a_disabled_gripper_is_a_missed_grasp():
    env = small_env("easy-pick")
    simulate = env._simulate

    def fingers_stay_open(q_from, q_to):  # the command reaches the env, the fingers never close
        env.gripper_cmd = 0.0
        simulate(q_from, q_to)

    env._simulate = fingers_stay_open
    result = run(env, script_pick_place)
    assert not result.success and result.reason == Reason.MISSED_GRASP
    assert result.close_offset < 0.01  # the expert closed right at the object


def test_the_wrong_object_is_named():
    env = small_env("multi-pick")

    def other_object(ex):
        goal = ex.env.episode.goals[0]
        objects = ex.env.episode.layout.objects
        other = next(i for i, o in enumerate(objects) if o.kind != "bowl" and i != goal.obj)
        yield from pick_and_place(ex, other, goal.container)
        yield from ex.hold(30)

    result = run(env, other_object)
    assert not result.success and result.reason == Reason.WRONG_OBJECT
    assert result.close_offset > 0.03  # it closed at another object, away from the named one


def test_standing_still_times_out():
    env = small_env("easy-pick")
    result = run(env, lambda ex: ex.hold(1000), max_steps=20)
    assert not result.success and result.reason == Reason.TIMEOUT


def test_letting_go_on_the_way_is_a_drop():
    env = small_env("easy-pick")

    def drop_early(ex):
        for item in script_pick_place(ex):
            yield item
            if ex.grip > 0.5 and ex.pos[2] > ex.env.episode.layout.mat_top + 0.12:
                break  # lifted high enough: open the hand here, away from the bowl
        yield from ex.hold(20, grip=0.0)

    result = run(env, drop_early)
    assert not result.success and result.reason == Reason.DROPPED


def test_reasons_reach_the_records_and_the_table(tmp_path):
    from sim.evaluation.config import EvalConfig
    from sim.evaluation.evaluate import evaluate

    class Still:
        def reset(self):
            pass

        def act(self, obs):
            a = np.zeros((1, 10), np.float32)
            a[0, :3] = obs["ee_pos"]
            a[0, 3:9] = obs["ee_rot6d"]
            return a

    cfg = EvalConfig(tasks=("easy-pick",), episodes=2, max_steps=5, resolution=16)
    result = evaluate(cfg, {"still": Still}, tmp_path, progress=False)
    assert all(r.reason == "timeout" for r in result.records)
    assert "failed still: timeout 2" in result.table
    import json

    records = json.loads((tmp_path / "eval_info.json").read_text())["episodes"]
    assert [r["reason"] for r in records] == ["timeout", "timeout"]


def test_a_grasp_closed_away_from_the_object_shows_its_distance(tmp_path):
    import json

    from sim.evaluation.config import EvalConfig
    from sim.evaluation.evaluate import evaluate

    class ClosesWhereItIs:
        def reset(self):
            pass

        def act(self, obs):
            a = np.zeros((1, 10), np.float32)
            a[0, :3], a[0, 3:9], a[0, 9] = obs["ee_pos"], obs["ee_rot6d"], 1.0
            return a

    cfg = EvalConfig(tasks=("easy-pick",), episodes=2, max_steps=3, resolution=16)
    result = evaluate(cfg, {"closes": ClosesWhereItIs}, tmp_path, progress=False)
    assert all(r.reason == "missed grasp" for r in result.records)
    records = json.loads((tmp_path / "eval_info.json").read_text())["episodes"]
    env = small_env("easy-pick")
    for r in records:  # the TCP did not move: its distance to the object at the start
        env.reset(r["seed"])
        tcp, obj = env.tcp_pose()[0], env.object_pos(env.episode.goals[0].obj)
        assert r["close_offset_m"] > 0.05
        assert abs(r["close_offset_m"] - float(np.linalg.norm((tcp - obj)[:2]))) < 0.01
    median = float(np.median([r["close_offset_m"] for r in records]))
    assert f"missed grasps closed a median {100 * median:.1f} cm from the object" in result.table


def test_a_multi_goal_episode_counts_the_goals_it_met():
    env = small_env("multi-goal")

    def first_goal_only(ex):
        goal = ex.env.episode.goals[0]
        yield from pick_and_place(ex, goal.obj, goal.container)
        yield from ex.hold(30)

    result = run(env, first_goal_only)
    n = len(env.episode.goals)
    assert n > 1 and not result.success
    assert result.goals == (1, n)
    pour = small_env("pick-pour")
    pour.reset(episode_seed(0, 0, "train"))
    assert pour.goals_met() is None  # a pour counts balls, not goals


def test_the_table_reports_the_share_of_goals_met():
    from sim.evaluation.episode import EpisodeRecord
    from sim.evaluation.stats import summarize
    from sim.evaluation.table import format_table

    def record(seed, met, goals, task="multi-goal"):
        return EpisodeRecord(policy="p", task=task, scene="base", index=seed, seed=seed, success=met == goals,
                             steps=10, failure=None if met == goals else "step limit (10) reached",
                             goals_met=met, goals=goals)

    records = [record(0, 3, 3), record(1, 1, 3), record(2, 0, 2), record(3, 1, 1, task="easy-pick")]
    summary = summarize(records)
    share = summary["p"]["cells"]["multi-goal/base"]["goals_met_share"]
    assert abs(share - (1 + 1 / 3 + 0) / 3) < 1e-9
    assert summary["p"]["cells"]["easy-pick/base"]["goals_met_share"] is None  # one goal: success says it all
    table = format_table(summary, ["multi-goal", "easy-pick"], ["base"], ["p"])
    assert "goals met per episode, p: multi-goal/base 44%" in table
