"""Expert success table: task x variant over seeded episodes (seeds from episode_seed(seed, i, "train")).

    python bench/expert_success.py --episodes 100            # the full table (several minutes)
    python bench/expert_success.py --episodes 20 --tasks easy-pick --variants base d

The experts read the simulator state, so the episodes render only a 16x16 third-person RGB frame.
Prints one row per task, one column per variant, and the failing episode indices.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("MUJOCO_GL", "egl")


def run_cell(task: str, variant: str, episodes: int, seed: int) -> tuple[str, str, int, list[int], float]:
    from sim.env import SimulationDiverged, make_env
    from sim.seeds import episode_seed

    env = make_env(task, variant, 16, cameras=("third",), modalities=("rgb",))
    failures = []
    t0 = time.perf_counter()
    for i in range(episodes):
        obs = env.reset(episode_seed(seed, i, "train"))
        ex = env.expert()
        done, ok = False, False
        try:
            while not done:
                obs, done, info = env.step(ex.act(obs)[0])
            ok = info["success"]
        except SimulationDiverged:
            ok = False
        if not ok:
            failures.append(i)
    env.close()
    return task, variant, episodes - len(failures), failures, time.perf_counter() - t0


def main() -> None:
    from sim.tasks import TASKS, VARIANTS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args()
    cells = [(t, v) for t in args.tasks for v in args.variants]
    results = {}
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_cell, t, v, args.episodes, args.seed) for t, v in cells]
        for f in futures:
            task, variant, ok, failures, secs = f.result()
            results[task, variant] = (ok, failures)
            print(f"{task}/{variant}: {ok}/{args.episodes} in {secs:.0f} s; failed episodes {failures}", flush=True)
    print()
    print(f"expert success over {args.episodes} episodes (seed {args.seed}, split train)")
    print(f"{'task':<12}" + "".join(f"{v:>8}" for v in args.variants))
    for t in args.tasks:
        print(f"{t:<12}" + "".join(f"{100 * results[t, v][0] / args.episodes:7.0f}%" for v in args.variants))


if __name__ == "__main__":
    main()
