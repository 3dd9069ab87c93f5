"""Expert success table: task x scene over seeded episodes (seeds from episode_seed(seed, i, "train")).

    python bench/expert_success.py --episodes 100            # the full table (several minutes)
    python bench/expert_success.py --episodes 20 --tasks easy-pick --scenes base d
    python bench/expert_success.py --episodes 5 --tasks metaworld/mt50 --scenes base --workers 2

The experts read the simulator state, so the episodes render only a 16x16 third-person RGB frame.
Prints one row per task, one column per scene, and the failing episode indices.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("MUJOCO_GL", "egl")


def run_cell(task: str, scene: str, episodes: int, seed: int) -> tuple[str, str, int, list[int], float]:
    from geosem_common.policy import EXPERT
    from sim.env import make_env
    from sim.loop import run_loop
    from sim.seeds import episode_seed

    env = make_env(task, scene, 16, cameras=("third",), modalities=("rgb",))
    failures = []
    t0 = time.perf_counter()
    for i in range(episodes):
        if not run_loop(env, episode_seed(seed, i, "train"), EXPERT).success:
            failures.append(i)
    env.close()
    return task, scene, episodes - len(failures), failures, time.perf_counter() - t0


def main() -> None:
    from sim.tasks import SCENES, TASKS, task_list

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--scenes", nargs="+", default=list(SCENES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args()
    args.tasks = [t for name in args.tasks for t in task_list(name)]  # metaworld/mt50: its 50 tasks
    cells = [(t, s) for t in args.tasks for s in args.scenes]
    results = {}
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_cell, t, v, args.episodes, args.seed) for t, v in cells]
        for f in futures:
            task, scene, ok, failures, secs = f.result()
            results[task, scene] = (ok, failures)
            print(f"{task}/{scene}: {ok}/{args.episodes} in {secs:.0f} s; failed episodes {failures}", flush=True)
    print()
    print(f"expert success over {args.episodes} episodes (seed {args.seed}, split train)")
    width = max(12, *(len(t) + 1 for t in args.tasks))
    print(f"{'task':<{width}}" + "".join(f"{s:>8}" for s in args.scenes))
    for t in args.tasks:
        print(f"{t:<{width}}" + "".join(f"{100 * results[t, s][0] / args.episodes:7.0f}%" for s in args.scenes))


if __name__ == "__main__":
    main()
