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

from model.policy.policy import WAMPolicy  # noqa: E402
from sim import scene as S  # noqa: E402
from sim.env import make_env  # noqa: E402
from sim.experts import MOUTH_OFFSET  # noqa: E402
from sim.loop import LoopHooks, run_loop  # noqa: E402


class _Pour(LoopHooks):
    """Per control step: the TCP, the cup's tilt from upright (degrees) and its axis' y component."""

    def __init__(self, env):
        self.env, self.rows = env, []

    def stepped(self, step, action, obs):
        env = self.env
        axis = env.object_mat(env.episode.cup)[:, 2]  # the cup's own z axis in the world
        tilt = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
        self.rows.append((env.tcp_pose()[0].copy(), tilt, float(axis[1])))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--eval-info", required=True, help="eval_info.json of a pick-pour evaluation: replay its first seeds")
    ap.add_argument("--scene", default="base")
    ap.add_argument("--seeds", type=int, default=20)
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
        stand = bowl_pos[:2] + np.array([0.0, side * (MOUTH_OFFSET + 0.01)])
        hook = _Pour(env)
        ok = run_loop(env, r["seed"], policy, hooks=hook).success
        balls = env.balls_in_bowl()
        tcp, tilt, axis_y = zip(*hook.rows)
        k = int(np.argmax(tilt))
        right_side = bool(np.sign(axis_y[k]) == -side) if tilt[k] > 30 else False  # the mouth swings to -side
        off = float(np.linalg.norm(tcp[k][:2] - stand))
        height = float(tcp[k][2] - (bowl_pos[2] + S.BOWL_WALL_HEIGHT))
        table.append((ok, balls, tilt[k], right_side, off, height))
        print(f"seed {r['seed']}: {'succeeded' if ok else 'failed   '}  {balls} balls in the bowl; largest tilt "
              f"{tilt[k]:5.1f} deg at step {k + 1} ({'toward' if right_side else 'away from'} the bowl), the TCP "
              f"{100 * off:4.1f} cm from the expert's standing point, {100 * height:+5.1f} cm above the rim")
    arr = np.array(table, dtype=float)
    for flag, name in ((1.0, "successes"), (0.0, "failures")):
        sel = arr[arr[:, 0] == flag]
        if len(sel):
            balls, tilt, right, off, height = np.median(sel[:, 1], 0), np.median(sel[:, 2]), sel[:, 3].mean(), \
                np.median(sel[:, 4]), np.median(sel[:, 5])
            print(f"{name} ({len(sel)}), medians: {balls:.0f} balls, largest tilt {tilt:.0f} deg "
                  f"({100 * right:.0f}% toward the bowl), TCP {100 * off:.1f} cm from the standing point, "
                  f"{100 * height:+.1f} cm above the rim")


if __name__ == "__main__":
    main()
