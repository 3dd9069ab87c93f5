"""What the gradient-conflict tools cost (model/training/gradconflict.py): one measurement and one PCGrad
step against a plain training step, per variant.

    python bench/grad_conflict_cost.py                       # tiny, rgb and geosem, batch 8, synthetic data
    python bench/grad_conflict_cost.py --variants geosem --batch-size 32 --steps 10

Prints, per variant, the median CPU time of a plain step (forward + backward), of the extra work
of a measurement (one autograd.grad per objective on the video expert, the Gram matrices), of a
PCGrad step (forward + one autograd.grad per objective on every parameter + the projection),
and the share of training time a measurement every 50 steps costs. CPU time, because the
machine may be shared; compare figures from one invocation.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def bench_variant(data_path, preset: str, variant: str, steps: int, batch_size: int) -> dict:
    from model.training.data import EpochSampler
    from model.training.distributed import Dist
    from model.training.gradconflict import GradConflict
    from model.training.runconfig import add_layout, resolve_run_config
    from model.network.wam import GeoSemWAM
    from model.training.wam_data import prepare_data, to_torch

    cfg = add_layout(resolve_run_config([data_path], variant, preset, None,
                                        {"train.ae_steps": 0, "train.batch_size": batch_size}))
    data, _, _ = prepare_data(cfg, [data_path], None, Dist(), progress=False)
    torch.manual_seed(0)
    wam = GeoSemWAM(cfg.model)
    with torch.no_grad():  # off the zero initialization, so that every objective reaches the trunk
        for p in wam.parameters():
            p.add_(0.02 * torch.randn_like(p))
    weights = {k: getattr(cfg.model.loss, k) for k in cfg.model.loss.objectives}
    measure = GradConflict(wam, weights, 1, "none", 0, Dist())
    surgery = GradConflict(wam, weights, 0, "pcgrad", 0, Dist())
    sampler = EpochSampler(data.store.frames_of(data.train_eps), batch_size, 0)
    times = {"step": [], "measurement": [], "pcgrad step": []}
    for i in range(steps + 1):
        batch = to_torch(data.batch(sampler.next()), "cpu")
        c0 = time.process_time()
        out = wam(batch)
        c1 = time.process_time()
        out["loss"].backward()
        c2 = time.process_time()
        wam.zero_grad(set_to_none=True)
        out = wam(batch)
        c3 = time.process_time()
        measure.backward(out, 1)  # the measurement, then the usual backward
        c4 = time.process_time()
        wam.zero_grad(set_to_none=True)
        c5 = time.process_time()
        surgery.backward(wam(batch), 1)
        c6 = time.process_time()
        wam.zero_grad(set_to_none=True)
        if i > 0:  # the first pass pays for allocations
            times["step"].append(c2 - c0)
            times["measurement"].append((c4 - c3) - (c2 - c1))  # less the usual backward
            times["pcgrad step"].append(c6 - c5)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--variants", default="rgb,geosem")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--every", type=int, default=50, help="the interval whose training-time share is printed")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from test_data_pipeline import write_synthetic

    from model.network.config import PRESETS

    res = PRESETS[args.preset].model["image_size"][0]
    data = write_synthetic(Path(tempfile.mkdtemp()) / "synth.hdf5", episodes=6, length=30, res=res)
    print(f"preset {args.preset}, batch {args.batch_size}, {args.threads} thread(s), median CPU time over {args.steps} steps")
    for variant in args.variants.split(","):
        r = bench_variant(data, args.preset, variant, args.steps, args.batch_size)
        share = r["measurement"] / (args.every * r["step"] + r["measurement"])
        print(f"[{variant}] step {1e3 * r['step']:.0f} ms; a measurement adds {1e3 * r['measurement']:.0f} ms "
              f"({r['measurement'] / r['step']:.2f} steps; every {args.every} steps: {100 * share:.1f} % of the "
              f"forward + backward time); a PCGrad step {1e3 * r['pcgrad step']:.0f} ms "
              f"({r['pcgrad step'] / r['step']:.2f}x)")


if __name__ == "__main__":
    main()
