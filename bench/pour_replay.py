"""How a pick-pour policy's pours go, against where the expert pours from.

    python bench/pour_replay.py RUN --eval-info EVAL/eval_info.json --seeds 20 [--scene base]

Replays the first evaluation seeds of `eval_info.json` through the evaluation's own loop and
prints, per episode: whether it succeeded, the balls in the bowl at the end (success needs 4 of
6), the cup's largest tilt from upright (the expert tilts 115 degrees), whether the tilt swung the
mouth to the side the expert's does (toward the bowl; `sim/experts.py`, `script_pour`), and, at
the step of the largest tilt, the TCP's horizontal distance from the expert's standing point
(beside the bowl's centre) and its height above the bowl's rim (the expert pours from 16 cm);
then the medians over the successes and the failures. It reads the simulator's state to
measure, as the evaluation's failure reasons do; the policy sees only its observations.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.network.waypoints import GRIPPER_CLOSED  # noqa: E402
from model.policy.policy import WAMPolicy  # noqa: E402
from sim import scene as S  # noqa: E402
from sim.env import make_env  # noqa: E402
from sim.experts import POUR_GRASP_DEPTH, POUR_STAND_OFFSET  # noqa: E402
from sim.loop import LoopHooks, run_loop  # noqa: E402


class _Pour(LoopHooks):
    """Per control step: the TCP, the cup's tilt from upright (degrees) and its axis' y component;
    per ball, the step it left the cup, with the tilt and the mouth's distance from the bowl then."""

    def __init__(self, env, bowl_pos, policy):
        self.env, self.bowl_pos, self.policy, self.rows = env, bowl_pos, policy, []
        self.close = None  # at the first close: (the TCP's, the head's grasp point's) height below the rim
        self.close_step = None
        self.left = {}  # ball -> (step, tilt, mouth's horizontal distance from the bowl's centre)
        self.tips = [env.model.geom(f"robot/{f}/3").id for f in ("panda_leftfinger", "panda_rightfinger")]

    def applying(self, step, obs, action):
        if self.close is not None or action[9] < GRIPPER_CLOSED:
            return
        env = self.env
        rim = env.object_pos(env.episode.cup)[2] + S.CUP_HEIGHT
        head = float("nan")
        if self.policy.model_cfg.pixel_waypoint_input:  # the deployed head's grasp point
            head = rim - float(self.policy.grasp_point(obs)[2])
        self.close = (rim - float(env.tcp_pose()[0][2]), head)
        self.close_step = step

    def stepped(self, step, action, obs):
        env, ep = self.env, self.env.episode
        mat = env.object_mat(ep.cup)
        axis = mat[:, 2]  # the cup's own z axis in the world
        tilt = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
        base = env.object_pos(ep.cup)
        # the finger tips' distance from the cup's axis, in the cup's frame (inside the wall: < r - wall)
        tips = [float(np.hypot(*(mat.T @ (env.data.geom_xpos[g] - base))[:2])) for g in self.tips]
        # the angle between the cup's axis and the line through the finger tips (the expert's: 90)
        span = env.data.geom_xpos[self.tips[0]] - env.data.geom_xpos[self.tips[1]]
        across = float(np.degrees(np.arccos(abs(span @ axis) / (np.linalg.norm(span) + 1e-9))))
        tcp = env.tcp_pose()[0].copy()
        below_rim = S.CUP_HEIGHT - float((mat.T @ (tcp - base))[2])  # along the cup's axis; the expert's: POUR_GRASP_DEPTH
        self.rows.append((tcp, tilt, float(axis[1]), min(tips), below_rim, across))
        mouth = base + S.CUP_HEIGHT * axis
        for b in ep.balls:
            if b in self.left:
                continue
            local = mat.T @ (env.object_pos(b) - base)  # the ball in the cup's frame
            if np.hypot(local[0], local[1]) > S.CUP_RADIUS or not -0.01 < local[2] < S.CUP_HEIGHT + 0.01:
                self.left[b] = (step, tilt, float(np.linalg.norm(mouth[:2] - self.bowl_pos[:2])))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--eval-info", required=True, help="eval_info.json of a pick-pour evaluation: replay its first seeds")
    ap.add_argument("--scene", default="base")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--trace", action="store_true",
                    help="also print, every 5 steps from the first close, the TCP's depth below the rim along the cup's axis")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    policy = WAMPolicy(args.run, seed=0)
    episodes = [r for r in json.loads(Path(args.eval_info).read_text())["episodes"]
                if r["variant"] == args.scene and r["task"] == "pick-pour"][: args.seeds]
    if not episodes:
        raise SystemExit(f"error: {args.eval_info} has no pick-pour episode in scene {args.scene!r}")
    env = make_env("pick-pour", args.scene, policy.resolution)
    table = []
    for r in episodes:
        env.reset(r["seed"])
        bowl = next(i for i, o in enumerate(env.episode.layout.objects) if o.kind == "bowl")
        bowl_pos = env.object_pos(bowl)
        side = 1.0 if bowl_pos[1] < 0 else -1.0  # as the expert chooses it
        stand = bowl_pos[:2] + np.array([0.0, side * POUR_STAND_OFFSET])
        hook = _Pour(env, bowl_pos, policy)
        ok = run_loop(env, r["seed"], policy, hooks=hook).success
        balls = env.balls_in_bowl()
        r_in = S.BOWL_RADIUS - S.BOWL_WALL
        spilled = sum(d > r_in for _, _, d in hook.left.values())
        tcp, tilt, axis_y, tip, below, across = zip(*hook.rows)
        k = int(np.argmax(tilt))
        right_side = bool(np.sign(axis_y[k]) == -side) if tilt[k] > 30 else False  # the mouth swings to -side
        off = float(np.linalg.norm(tcp[k][:2] - stand))
        height = float(tcp[k][2] - (bowl_pos[2] + S.BOWL_WALL_HEIGHT))
        close_tcp, close_head = hook.close or (float("nan"), float("nan"))
        table.append((ok, balls, tilt[k], right_side, off, height, len(hook.left), spilled, close_tcp, close_head))
        print(f"seed {r['seed']}: {'succeeded' if ok else 'failed   '}  {balls} balls in the bowl; largest tilt "
              f"{tilt[k]:5.1f} deg at step {k + 1} ({'toward' if right_side else 'away from'} the bowl), the TCP "
              f"{100 * off:4.1f} cm from the expert's standing point, {100 * height:+5.1f} cm above the rim; the nearer finger tip {100 * tip[k]:.1f} cm from the cup's axis "
              f"({'inside' if tip[k] < S.CUP_RADIUS - S.CUP_WALL else 'outside'} its wall), the cup's axis "
              f"{across[k]:.0f} deg from the fingers' line (the expert's: 90), the TCP "
              f"{100 * below[k]:.1f} cm below the rim along it (the expert's grasp: {100 * POUR_GRASP_DEPTH:.1f}); "
              f"{len(env.episode.balls) - len(hook.left)} balls still in the cup; at the first close the TCP "
              f"{100 * close_tcp:.1f} cm below the rim, the head's grasp point {100 * close_head:.1f}")
        if args.trace and hook.close_step is not None:
            series = " ".join(f"{i + 1}:{100 * below[i]:.1f}" for i in range(hook.close_step, len(below), 5))
            print(f"    step:cm below the rim from the close: {series}")
        for b, (step, t, d) in sorted(hook.left.items(), key=lambda kv: kv[1][0]):
            end = np.linalg.norm(env.object_pos(b)[:2] - bowl_pos[:2])
            print(f"    ball {b}: left the cup at step {step + 1}, tilt {t:5.1f} deg, the mouth {100 * d:4.1f} cm "
                  f"from the bowl's centre ({'over the bowl' if d <= r_in else 'spilled'}); ends "
                  f"{100 * end:4.1f} cm from it")
    arr = np.array(table, dtype=float)
    for flag, name in ((1.0, "successes"), (0.0, "failures")):
        sel = arr[arr[:, 0] == flag]
        if len(sel):
            balls, tilt, right, off, height = np.median(sel[:, 1], 0), np.median(sel[:, 2]), sel[:, 3].mean(), \
                np.median(sel[:, 4]), np.median(sel[:, 5])
            print(f"{name} ({len(sel)}), medians: {balls:.0f} balls, largest tilt {tilt:.0f} deg "
                  f"({100 * right:.0f}% toward the bowl), TCP {100 * off:.1f} cm from the standing point, "
                  f"{100 * height:+.1f} cm above the rim; balls out of the cup {sel[:, 6].sum():.0f}, "
                  f"of them spilled outside the bowl's radius {sel[:, 7].sum():.0f}; at the first close the TCP "
                  f"{100 * np.nanmedian(sel[:, 8]):.1f} cm below the rim, the head's grasp point "
                  f"{100 * np.nanmedian(sel[:, 9]):.1f} (the expert grasps {100 * POUR_GRASP_DEPTH:.1f})")


if __name__ == "__main__":
    main()
