"""Does the policy key its descent and close to the TCP's absolute height? A diagnostic.

    python bench/state_height.py RUN --eval-info EVAL/eval_info.json --scene d --shift -0.04 --seeds 20

Replays the first evaluation seeds of a scene through the evaluation's own loop, with the TCP
height in the state that the experts' state embedding reads moved by `--shift` metres (the
pathway's camera rays still read the true state), and prints the successes beside those of the
same seeds unshifted. On scene d the table is 4 cm higher than in every demo: if the policy
succeeds there with the experts told the TCP is 4 cm lower than it is, the experts place the
grasp by the absolute height they learnt, not by the object the pathway found. The shift is
simulator knowledge; this is a measurement, never a policy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from model.policy.policy import WAMPolicy  # noqa: E402
from sim.env import make_env  # noqa: E402
from sim.loop import run_loop  # noqa: E402


def shift_state_height(policy: WAMPolicy, metres: float) -> None:
    """Make the policy's state embedding read the TCP `metres` higher (negative: lower)."""
    _, half = policy.stats.state_center_half()
    column = policy.model_cfg.tcp_columns[2]  # ee_pos z
    embed, forward = policy.model.state_embed, policy.model.state_embed.forward

    def shifted(state, *args, **kwargs):
        state = state.clone()
        state[:, column] += metres / float(half[column])
        return forward(state, *args, **kwargs)

    embed.forward = shifted


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--eval-info", required=True, help="eval_info.json: replay its first seeds of --scene")
    ap.add_argument("--scene", default="d")
    ap.add_argument("--shift", type=float, default=-0.04, help="metres added to the TCP height the experts read")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--limit", type=int, default=120, help="control steps per episode (the evaluation's)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    episodes = [r for r in json.loads(Path(args.eval_info).read_text())["episodes"] if r["variant"] == args.scene]
    if not episodes:
        raise SystemExit(f"error: {args.eval_info} has no episode in scene {args.scene!r}")
    episodes = episodes[: args.seeds]
    policy = WAMPolicy(args.run, seed=0)
    env = make_env(episodes[0]["task"], args.scene, policy.resolution)
    for metres in (0.0, args.shift):
        if metres:  # a fresh policy, so that the shifted pass starts from the same seed as the unshifted
            policy = WAMPolicy(args.run, seed=0)
            shift_state_height(policy, metres)
        ok = sum(run_loop(env, r["seed"], policy, max_steps=args.limit).success for r in episodes)
        print(f"scene {args.scene}, the experts' TCP height {metres * 100:+.1f} cm: {ok}/{len(episodes)} succeed", flush=True)


if __name__ == "__main__":
    main()
