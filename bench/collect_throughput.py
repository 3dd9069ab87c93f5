"""Collection throughput: episodes/s and frames/s per task with 1 and 2 workers.

    python bench/collect_throughput.py                       # every task, default resolution, 1 and 2 workers
    python bench/collect_throughput.py --tasks easy-pick --episodes 8 --resolution 64

Both cameras, all image modalities (RGB, depth, segmentation, instance), written to a temporary
HDF5 file exactly as `geosem collect` does (worker start-up included). A frame is one control
step (both cameras). Figures depend on how busy the machine's cores are: on a shared machine
they are pessimistic.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    from geosem_common.schema import DEFAULT_RESOLUTION
    from sim.collect import CollectConfig, collect
    from sim.tasks import TASKS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = p.parse_args()
    print(f"{'task':<12}{'workers':>8}{'episodes':>10}{'ep/s':>8}{'frames/s':>10}{'MB/ep':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks:
            for w in args.workers:
                out = Path(tmp) / f"{task}-{w}.hdf5"
                s = collect(CollectConfig(task, args.episodes, out, workers=w, resolution=args.resolution))
                mb = out.stat().st_size / 1e6 / max(s.kept, 1)
                print(f"{task:<12}{w:>8}{s.kept:>10}{s.episodes_per_s:>8.2f}{s.frames_per_s:>10.1f}{mb:>8.2f}",
                      flush=True)
                out.unlink()
    print(f"cores: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
