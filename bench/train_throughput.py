"""Training throughput: samples/s per variant and preset, geosem / rgb step-time ratio, MFU.

    python bench/train_throughput.py --data /path/easy-pick.hdf5 --variants rgb,geosem,plain
    python bench/train_throughput.py                     # synthetic data at the preset resolution

The variants' steps alternate (one step of each in turn), so that load on a shared machine hits
all of them alike. Prints, per (preset, variant): samples/s, ms per step split into batch
assembly / forward / backward / optimizer + EMA, model FLOPs per step (torch's FlopCounterMode
over forward + backward, the CPU's attention included: model/training/flops.py), MFU against a 2048 x 2048
fp32 matmul probe taken before and after the steps (the faster reading), and the top operators of
a torch.profiler trace. Also the autoencoder stage's step time. Figures are medians over steps
and vary by a few tens of percent between runs on a shared machine.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from model.training.wam_data import prepare_data, to_torch  # noqa: E402


# The figure the throughput work started from: tiny geosem at 64 px, batch 32, 2 threads, 770 ms
# per step (docs/study.md, Table D, of the study run before it).
BEFORE = {"samples_per_s": 41.6, "batch_size": 32, "source": "tiny geosem, 64 px, batch 32, 2 threads"}


def matmul_peak_gflops(n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(2):
        a @ b
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * n**3 / min(times) / 1e9


def step_flops(wam, batch) -> float:
    from model.training.flops import flop_counter  # torch's counter, with the CPU's attention

    with flop_counter() as fc:
        wam(batch)["loss"].backward()
    wam.zero_grad(set_to_none=True)
    return float(fc.get_total_flops())


class VariantBench:
    """One variant's network, optimizer, EMA and sampler, timed one step at a time, so that the
    variants' steps can alternate and drift on a shared machine hits all of them alike."""

    WARMUP = 2  # the first steps pay for allocations (and, with train.compile, the compilation)

    def __init__(self, data_path, preset: str, variant: str, batch_size: int, overrides: dict):
        from model.training.data import EpochSampler
        from model.training.distributed import Dist
        from model.training.ema import EMA
        from model.training.runconfig import add_layout, resolve_run_config
        from model.training.schedule import make_optimizer
        from model.training.train import compile_blocks
        from model.network.wam import GeoSemWAM

        cfg = resolve_run_config([data_path], variant, preset, None,
                                 {"train.ae_steps": 0, "train.batch_size": batch_size, **overrides})
        cfg = add_layout(cfg)
        self.data, _, _ = prepare_data(cfg, [data_path], None, Dist(), progress=False)
        self.tc, self.batch_size = cfg.train, batch_size
        torch.manual_seed(0)
        self.wam = GeoSemWAM(cfg.model)
        self.opt = make_optimizer(self.wam, self.tc)
        self.ema = EMA(self.wam, self.tc.ema_decay)
        self.sampler = EpochSampler(self.data.store.frames_of(self.data.train_eps), batch_size, 0)
        self.flops = step_flops(self.wam, self._batch())  # eager: the counter sees no compiled kernel
        if self.tc.compile:
            compile_blocks(self.wam)  # train.compile, as model/training/train.py
        self.first_s, self.steps = 0.0, 0
        self.parts = {"batch": [], "forward": [], "backward": [], "optimizer": []}
        self.cpu = []

    def _batch(self):
        return to_torch(self.data.batch(self.sampler.next()), "cpu")

    def step(self) -> None:
        c0 = time.process_time()  # CPU time: steadier than wall time on a shared machine
        t0 = time.perf_counter()
        batch = self._batch()
        t1 = time.perf_counter()
        loss = self.wam(batch)["loss"]
        t2 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.wam.parameters(), self.tc.grad_clip)
        t3 = time.perf_counter()
        self.opt.step()
        self.ema.update(self.wam)
        t4 = time.perf_counter()
        if self.steps == 0:
            self.first_s = t4 - t0  # with train.compile: the compilation (inductor; cached on disk)
        if self.steps >= self.WARMUP:
            self.cpu.append(time.process_time() - c0)
            for k, v in zip(self.parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                self.parts[k].append(v)
        self.steps += 1

    def result(self, profile: bool) -> dict:
        med = {k: float(np.median(v)) for k, v in self.parts.items()}
        step_s = sum(med.values())
        top = []
        if profile:
            from torch.profiler import ProfilerActivity, profile as prof

            with prof(activities=[ProfilerActivity.CPU]) as p:
                for _ in range(3):
                    self.wam(self._batch())["loss"].backward()
                    self.opt.step()
                    self.opt.zero_grad(set_to_none=True)
            events = sorted(p.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
            total = sum(e.self_cpu_time_total for e in events)
            top = [(e.key, e.self_cpu_time_total / total) for e in events[:8]]
        return {"cpu_s": float(np.median(self.cpu)), "step_s": step_s, "first_s": self.first_s,
                "compiled": self.tc.compile, "parts": med, "samples_per_s": self.batch_size / step_s,
                "flops": self.flops, "top": top, "params": sum(p.numel() for p in self.wam.parameters())}


def bench_autoencoder(data_path, preset: str, batch_size: int, overrides: dict, steps: int = 5) -> float:
    from model.training import data as D
    from model.network.autoencoder import ImageAutoencoder
    from model.training.autoencoder_stage import mosaic_to_tensor, random_crops
    from model.training.runconfig import add_layout, resolve_run_config

    cfg = add_layout(resolve_run_config([data_path], "rgb", preset, None, overrides))
    mc = cfg.model
    store = D.load_frames([data_path], image_size=mc.image_size, load_depth=False, load_seg=False)
    crop = cfg.train.ae_crop
    ae = ImageAutoencoder(mc.autoencoder)
    opt = torch.optim.AdamW(ae.parameters(), lr=1e-3)
    times = []
    gen = np.random.default_rng(0)
    for i in range(steps + 1):
        x = mosaic_to_tensor(store.rgb[gen.integers(0, store.num_frames, batch_size)], "cpu")
        x = random_crops(x, crop, ae.downsample, gen)  # as the AE stage trains (TrainConfig.ae_crop)
        t = time.perf_counter()
        loss, _ = ae.reconstruction_loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return float(np.median(times[1:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset file; default: synthetic at the preset's resolution")
    ap.add_argument("--presets", default="tiny")
    ap.add_argument("--variants", default="rgb,geosem,plain")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--image-size", type=int, default=64,
                    help="per-camera model input (px), dense targets at half of it; 64 is the config the "
                         "before-figure was taken at; 0 keeps the preset's")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override as `geosem train` takes it, e.g. pixel_widths=[32,64,64]; repeatable")
    args = ap.parse_args()
    size = args.image_size
    overrides = {"image_size": size, "aux_size": [size // 2, 2 * (size // 2)]} if size else {}
    from model.training.overrides import parse_overrides

    overrides.update(parse_overrides(args.set))
    torch.set_num_threads(args.threads)
    data = args.data
    if data is None:
        from test_data_pipeline import write_synthetic

        from model.network.config import PRESETS

        res = size or PRESETS[args.presets.split(",")[0]].model["image_size"][0]
        data = write_synthetic(Path(tempfile.mkdtemp()) / "synth.hdf5", episodes=8, length=40, res=res)
    peak = matmul_peak_gflops()
    input_px = size or "the preset's"
    print(f"model input {input_px} px per camera, batch {args.batch_size}")
    print(f"threads {args.threads}; matmul probe (2048x2048 fp32) {peak:.0f} GFLOP/s; data {data}")
    print("(shared machine: other jobs may be running; compare figures from the same invocation)")
    results = {}
    for preset in args.presets.split(","):
        ae_s = bench_autoencoder(data, preset, args.batch_size, overrides)
        print(f"\n[{preset}] autoencoder stage: {1e3 * ae_s:.0f} ms/step at batch {args.batch_size} (crops)")
        variants = args.variants.split(",")
        benches = {v: VariantBench(data, preset, v, args.batch_size, overrides) for v in variants}
        for _ in range(args.steps + VariantBench.WARMUP):  # the variants' steps in turn
            for b in benches.values():
                b.step()
        # the probe again after the steps: MFU is against the faster reading (a transient load
        # during one probe would otherwise inflate every MFU of the run)
        again = matmul_peak_gflops()
        peak = max(peak, again)
        print(f"[{preset}] matmul probe after the steps {again:.0f} GFLOP/s; MFU below against {peak:.0f}")
        for variant in variants:
            r = results[(preset, variant)] = benches[variant].result(not args.no_profile)
            mfu = r["flops"] / r["step_s"] / (peak * 1e9)
            parts = ", ".join(f"{k} {1e3 * v:.0f}" for k, v in r["parts"].items())
            print(f"[{preset} {variant}] {r['params'] / 1e6:.2f}M params  {r['samples_per_s']:.0f} samples/s  "
                  f"{1e3 * r['step_s']:.0f} ms/step wall ({parts} ms), {1e3 * r['cpu_s']:.0f} ms CPU  {r['flops'] / 1e9:.1f} GFLOP/step  MFU {100 * mfu:.1f}%")
            if r["compiled"]:
                print(f"      compiled (train.compile): the first step, compilation included, took {r['first_s']:.1f} s")
            for name, frac in r["top"]:
                print(f"      {100 * frac:5.1f}%  {name}")
        if (preset, "rgb") in results and (preset, "geosem") in results:
            ratio = results[(preset, "geosem")]["step_s"] / results[(preset, "rgb")]["step_s"]
            cpu_ratio = results[(preset, "geosem")]["cpu_s"] / results[(preset, "rgb")]["cpu_s"]
            print(f"[{preset}] bar: step-time ratio geosem / rgb = {ratio:.2f} wall, {cpu_ratio:.2f} CPU (<= 1.3)")
        if (preset, "geosem") in results and preset == "tiny" and args.batch_size == BEFORE["batch_size"] and size == 64:
            sps = results[(preset, "geosem")]["samples_per_s"]
            print(f"[{preset}] bar: geosem {sps:.1f} samples/s = {sps / BEFORE['samples_per_s']:.2f}x the "
                  f"{BEFORE['samples_per_s']} before ({BEFORE['source']}; >= 3x)")


if __name__ == "__main__":
    main()
