"""Where a policy goes against where the expert goes, layout by layout: TCP positions side by side.

    python bench/rollout_trace.py RUN --eval-info EVAL/eval_info.json   # the first evaluation seeds
    python bench/rollout_trace.py RUN --data DEMOS.hdf5                 # training layouts instead
    python bench/rollout_trace.py RUN --data DEMOS.hdf5 --seeds 10 --steps 0   # only the successes

For each seed: the target object and every object's position, then every `--every` steps the
expert's TCP (scripted, privileged) and the policy's TCP and gripper command, and whether each
succeeded. A policy that tracks the expert on training layouts but heads the same way on new
ones has memorised the layouts rather than learnt to find the object; one that fails on its own
training layouts (held-out demos are skipped) is not precise enough even where it has seen the answer.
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

from geosem_common.policy import EXPERT  # noqa: E402
from model.policy.policy import WAMPolicy  # noqa: E402
from sim.env import make_env  # noqa: E402
from sim.loop import LoopHooks, run_loop  # noqa: E402


class _TcpTrace(LoopHooks):
    """(TCP position (3,), gripper command) before every action of the episode."""

    def __init__(self, env):
        self.env, self.steps = env, []

    def applying(self, step, obs, action):
        self.steps.append((self.env.tcp_pose()[0].copy(), float(action[9])))


def rollout(env, seed: int, policy, limit: int) -> tuple[list, bool]:
    """One episode through the evaluation's own loop: the TCP trace and whether it succeeded."""
    trace = _TcpTrace(env)
    result = run_loop(env, seed, policy, max_steps=limit, hooks=trace)
    return trace.steps, result.success


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--eval-info", help="eval_info.json: trace its first seeds")
    ap.add_argument("--data", help="a dataset: trace its first demos' seeds (training layouts)")
    ap.add_argument("--task", default="easy-pick")
    ap.add_argument("--scene", default="base")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--steps", type=int, default=60, help="steps shown (the rollout runs to the step limit)")
    ap.add_argument("--limit", type=int, default=120)
    args = ap.parse_args(argv)
    if not (args.eval_info or args.data):
        raise SystemExit("error: give --eval-info or --data")
    torch.set_num_threads(2)
    policy = WAMPolicy(args.run, seed=0)
    if args.eval_info:
        seeds = [int(r["seed"]) for r in json.loads(Path(args.eval_info).read_text())["episodes"][: args.seeds]]
    else:
        import h5py

        held_out = _held_out(Path(policy.folder), Path(args.data).name)
        with h5py.File(args.data) as f:
            names = sorted(f["data"], key=lambda n: int(n.rsplit("_", 1)[1]))
            seeds = [int(f["data"][n].attrs["seed"]) for n in names if n not in held_out][: args.seeds]
    env = make_env(args.task, args.scene, policy.resolution)
    succeeded = 0
    for seed in seeds:
        env.reset(seed)
        objects = [(o.kind, np.round(env.object_pos(i), 3).tolist()) for i, o in enumerate(env.episode.layout.objects)]
        print(f"seed {seed}: {env.episode.instruction!r}; objects {objects}")
        e_trace, e_ok = rollout(env, seed, EXPERT, args.limit)
        p_trace, p_ok = rollout(env, seed, policy, args.limit)
        print(f"  expert {'succeeded' if e_ok else 'failed'} in {len(e_trace)} steps; "
              f"policy {'succeeded' if p_ok else 'failed'} in {len(p_trace)} steps")
        succeeded += p_ok
        for t in range(0, min(args.steps, len(p_trace)), args.every):
            e = e_trace[min(t, len(e_trace) - 1)]
            p = p_trace[t]
            print(f"  t={t:3d}  expert tcp {np.round(e[0], 3)} grip {e[1]:.0f}  |  policy tcp {np.round(p[0], 3)} "
                  f"grip {p[1]:.2f}")
    where = "training layouts" if args.data else "evaluation seeds"
    print(f"policy succeeded on {succeeded}/{len(seeds)} {where}")


def _held_out(checkpoint: Path, data_name: str) -> set[str]:
    """The demos of `data_name` the run held out for validation (its stats.json split)."""
    stats = checkpoint / "stats.json"
    if not stats.exists():
        return set()
    split = json.loads(stats.read_text()).get("split", {}).get("val", [])
    return {s.split(":", 1)[1] for s in split if s.split(":", 1)[0] == data_name}


if __name__ == "__main__":
    main()
