"""Time to probe one tiny checkpoint at the default sample count (`geosem probe` defaults).

    python bench/probe_time.py                       # collects a dataset, trains a tiny checkpoint
    python bench/probe_time.py --data D.hdf5 --checkpoint RUN_DIR

Prints the wall time of a cold probe (token extraction + depth probe + clustering + figures) and of
a warm one (tokens from the feature cache), with the breakdown per stage. The checkpoint is
trained for only a few steps: this measures cost, not what a trained backbone encodes.
Timings depend on the machine's load; say how loaded it was when quoting them.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from geosem_common.schema import DEFAULT_RESOLUTION

os.environ.setdefault("MUJOCO_GL", "egl")


def make_dataset(folder: Path, episodes: int, resolution: int) -> Path:
    from sim.collect import CollectConfig, collect

    out = folder / f"bench-probe-{episodes}x{resolution}.hdf5"
    collect(CollectConfig("easy-pick", episodes, out, scene="base", workers=1, seed=0, resolution=resolution))
    return out


def make_checkpoint(folder: Path, data: Path, steps: int) -> Path:
    from model.training import train as T
    from model.training.runconfig import add_layout, resolve_run_config

    cfg = resolve_run_config([data], "geosem", "tiny", overrides={
        "train.steps": steps, "train.ae_steps": steps, "train.batch_size": 8, "train.ae_batch_size": 8,
        "train.val_every": 10**6, "train.ckpt_every": 10**6, "train.val_windows": 8})
    run = folder / "run"
    T.run(run, add_layout(cfg), progress=False)
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="dataset (default: collect 12 easy-pick episodes at the default resolution)")
    ap.add_argument("--checkpoint", type=Path, help="checkpoint (default: a tiny run trained for --train-steps)")
    ap.add_argument("--train-steps", type=int, default=5)
    ap.add_argument("--samples", type=int, default=None, help="default: geosem probe's default")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's choice)")
    args = ap.parse_args()

    import torch

    from model import probe as P

    if args.threads:
        torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="geosem-bench-probe-"))
    t = time.perf_counter()
    data = args.data or make_dataset(work, 12, DEFAULT_RESOLUTION)
    ckpt = args.checkpoint or make_checkpoint(work, data, args.train_steps)
    setup = time.perf_counter() - t
    cfg = P.ProbeConfig() if args.samples is None else P.ProbeConfig(samples=args.samples)
    cache = work / "cache"

    timings = []
    for label in ("cold (extract)", "warm (cached tokens)"):
        t = time.perf_counter()
        report = P.run_probe([ckpt], data, work / "out", cfg, cache_dir=cache, progress=False, log=lambda m: None)
        timings.append((label, time.perf_counter() - t, report["checkpoints"][0]))

    ck = timings[0][2]
    print(f"checkpoint {ckpt} (tiny preset, {ck['num_layers']} blocks, token grid "
          f"{ck['token_grid'][0]}x{ck['token_grid'][1]}, dim {ck['token_dim']}); dataset {data}")
    print(f"samples {report['samples']['num_train']} train + {report['samples']['num_heldout']} held-out, "
          f"probe {cfg.depth.kind} x {cfg.depth.steps} steps, depth {report['depth_resolution']}, "
          f"torch threads {torch.get_num_threads()}, cpu count {os.cpu_count()}, load avg "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"setup (dataset + checkpoint, not part of the probe): {setup:.1f} s")
    for label, wall, c in timings:
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in c["seconds"].items())
        print(f"{label:22s} total {wall:6.1f} s   ({parts})")
    print(P.format_table(report))


if __name__ == "__main__":
    main()
