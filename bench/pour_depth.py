"""How deep under the cup's rim a grasp may close and still pour: the pick-pour expert, its grasp
moved down.

    python bench/pour_depth.py --episodes 10 [--depths 0.012 0.017 0.022 0.027] [--tilts 115 125]

Runs the scripted pour (`sim/experts.py`, `script_pour`) with only its grasp height changed, the
TCP closing `depth` metres below the rim (the expert's own: POUR_GRASP_DEPTH), over the collection's
seeds, and prints per depth (and per tilt of the pour, in degrees: the expert's own POUR_TILT by
default) the successes and the median balls in the bowl (success needs 4 of 6).
It answers whether a policy's grasp that closes a centimetre deeper than the demos' is what keeps
the balls in the cup (bench/pour_replay.py measures where a policy's grasps close).
"""

from __future__ import annotations

import argparse
import os
import sys
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from sim.env import make_env  # noqa: E402
from sim.experts import POUR_GRASP_DEPTH, POUR_TILT, ScriptedExpert, script_pour  # noqa: E402
from sim.loop import run_loop  # noqa: E402
from sim.seeds import episode_seed  # noqa: E402


class _Expert:
    """The pour script with its grasp `depth` below the rim and its `tilt` (radians), built anew
    on each reset (after the episode's layout exists)."""

    def __init__(self, env, depth: float, tilt: float):
        self.env, self.script, self.expert = env, partial(script_pour, grasp_depth=depth, tilt=tilt), None

    def reset(self) -> None:
        self.expert = ScriptedExpert(self.env, self.script)

    def act(self, observation: dict) -> np.ndarray:
        return self.expert.act(observation)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--depths", type=float, nargs="+", default=[POUR_GRASP_DEPTH, 0.012, 0.017, 0.022, 0.027])
    ap.add_argument("--tilts", type=float, nargs="+", default=[float(np.rad2deg(POUR_TILT))], help="degrees")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    env = make_env("pick-pour", "base", 16, cameras=("third",), modalities=("rgb",))
    for tilt in args.tilts:
        for depth in args.depths:
            expert = _Expert(env, depth, float(np.deg2rad(tilt)))
            ok, balls = 0, []
            for i in range(args.episodes):
                ok += run_loop(env, episode_seed(args.seed, i, "train"), expert).success
                balls.append(env.balls_in_bowl())
            print(f"tilt {tilt:.0f} deg, grasp {100 * depth:.1f} cm below the rim: {ok}/{args.episodes} pours "
                  f"succeed, median {np.median(balls):.0f} balls in the bowl (per episode: {balls})", flush=True)
    env.close()


if __name__ == "__main__":
    main()
