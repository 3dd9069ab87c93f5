"""Closed-loop evaluation throughput: episodes/min with 1 and 2 workers, and where the time goes.

    python bench/eval_throughput.py                                  # the scripted expert
    python bench/eval_throughput.py --checkpoint runs/geosem         # a trained policy, and the expert
    python bench/eval_throughput.py --episodes 8 --max-steps 60 --workers 1,2

Time shares come from the per-episode records: `policy_s` (inside act(), i.e. inference for a
checkpoint) and `sim_s` (reset + step: IK, 50 physics substeps, rendering both cameras' RGB,
depth and segmentation); the rest is the harness (bookkeeping, video, IPC). Episodes/min is
wall-clock over the whole call, worker start-up included (spawned workers import MuJoCo and
torch and load the checkpoint once).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")


def measure(label, factory, workers: int, args) -> dict:
    from sim.evaluation.config import EvalConfig
    from sim.evaluation.evaluate import evaluate

    config = EvalConfig(tasks=(args.task,), scenes=("base",), episodes=args.episodes, seed=args.seed,
                        workers=workers, resolution=args.resolution, max_steps=args.max_steps,
                        threads=args.threads)
    if workers == 1 and args.threads:
        import torch

        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    result = evaluate(config, {label: factory}, None, progress=False)
    wall = time.perf_counter() - t0
    recs = result.records
    episode_wall = sum(r.wall_s for r in recs)
    steps = sum(r.steps for r in recs)
    return {
        "policy": label,
        "workers": workers,
        "episodes_per_min": 60.0 * len(recs) / wall,
        "steps_per_s": steps / wall,
        "success": sum(r.success for r in recs) / len(recs),
        "policy_share": sum(r.policy_s for r in recs) / episode_wall,
        "sim_share": sum(r.sim_s for r in recs) / episode_wall,
        "mean_steps": steps / len(recs),
        "inference_ms": sorted(r.latency_ms_median for r in recs)[len(recs) // 2],
        "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="also measure this checkpoint")
    ap.add_argument("--task", default="easy-pick")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--resolution", type=int, default=None, help="default: the checkpoint's, else the schema's default")
    ap.add_argument("--max-steps", type=int, default=None, help="cap episodes (a checkpoint that fails runs to the limit)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads per process (default: cores / workers)")
    args = ap.parse_args()

    from geosem_common.policy import EXPERT
    from geosem_common.schema import DEFAULT_RESOLUTION

    policies = [(EXPERT, EXPERT)]
    if args.checkpoint:
        from model.policy.policy import WAMPolicy

        probe = WAMPolicy(args.checkpoint)
        args.resolution = args.resolution or probe.resolution
        del probe
        policies.append((args.checkpoint, functools.partial(WAMPolicy, args.checkpoint, device="cpu")))
    args.resolution = args.resolution or DEFAULT_RESOLUTION

    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
          f"(shared machine: other jobs may be running; figures are lower bounds)")
    print(f"{args.task}/base, {args.episodes} episodes per row, {args.resolution}px, both cameras, rgb+depth+seg")
    header = f"{'policy':<28} {'workers':>7} {'ep/min':>7} {'steps/s':>8} {'SR':>5} {'policy%':>8} {'sim%':>6} {'steps':>6} {'infer ms':>9}"
    print(header)
    print("-" * len(header))
    for label, factory in policies:
        for w in (int(x) for x in args.workers.split(",")):
            m = measure(label, factory, w, args)
            print(f"{label[-28:]:<28} {w:>7} {m['episodes_per_min']:>7.1f} {m['steps_per_s']:>8.1f} "
                  f"{100 * m['success']:>4.0f}% {100 * m['policy_share']:>7.1f}% {100 * m['sim_share']:>5.1f}% "
                  f"{m['mean_steps']:>6.1f} {m['inference_ms']:>9.2f}")


if __name__ == "__main__":
    main()
