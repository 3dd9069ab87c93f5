"""Inference latency per action chunk, observation in, chunk out: rgb vs geosem, and imagine mode.

    python bench/inference_latency.py [--preset tiny] [--threads 1] [--iters 100] [--steps 10] [--no-compile]

Each timed call is `WAMPolicy.act` on a checkpoint of the preset (trained for one step on
synthetic data, so its weights are real tensors of the right shapes: latency does not depend on
their values): camera mosaic, autoencoder encode and latent normalization, the instruction's
cached cross-attention context, video prefill, Euler steps on the action tokens, unnormalize.
"imagine" denoises the future video with the actions (the reference's slower joint mode) from
the same encoded observation. "geosem compiled" is the same policy built with compile=True (the
encoder and the sampling loop as inductor graphs): its compile time is printed (minutes the first
time on a machine, seconds once inductor's disk cache holds the graphs) and its chunk is checked
against eager's from the same noise. Calls alternate between the policies, so that load on a shared
machine hits all alike; the figures are pessimistic when the load average exceeds the cores.

Bars: median <= 15 ms per chunk on the cached path at the preset's resolution on one thread;
geosem / rgb = 1.00 +- 0.03 (the dense heads cost nothing at inference).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from geosem_common.schema import ACTION_DIM, CAMERAS  # noqa: E402
from model.training import train as T  # noqa: E402
from model.network.config import PRESETS  # noqa: E402
from model.policy.policy import WAMPolicy  # noqa: E402
from model.training.runconfig import add_layout, resolve_run_config  # noqa: E402

BAR_MS = 15.0


def fake_observation(resolution: int, rng: np.random.Generator) -> dict:
    obs = {f"{c}_rgb": rng.integers(0, 256, (resolution, resolution, 3), dtype=np.uint8) for c in CAMERAS}
    obs.update(
        joint_pos=rng.standard_normal(7).astype(np.float32),
        gripper_opening=np.array([0.04], np.float32),
        ee_pos=rng.standard_normal(3).astype(np.float32),
        ee_rot6d=rng.standard_normal(6).astype(np.float32),
        instruction="pick up the red cube and put it in the bowl",
    )
    return obs


def checkpoint(work: Path, data: Path, preset: str, variant: str) -> Path:
    """A one-step run of the preset: a real checkpoint with the preset's shapes."""
    config = add_layout(resolve_run_config([data], variant, preset, None, {
        "train.steps": 1, "train.ae_steps": 1, "train.batch_size": 2, "train.ae_batch_size": 2,
        "train.val_fraction": 0.0, "train.ckpt_every": 1}))
    T.run(work / variant, config, progress=False)
    return work / variant / "export"


def imagine_runner(policy: WAMPolicy, steps: int | None):
    def run(obs):
        with torch.no_grad():
            x = policy.encode_observation(obs)
            return policy.model.imagine(x["latent0"], x["state"], x["text"], x["text_mask"], steps=steps)["actions"]
    return run


def time_interleaved(fns: dict, obs, iters: int, warmup: int) -> dict[str, dict[str, list[float]]]:
    """Alternate the runners call by call; wall and CPU time (ms) per call."""
    for fn in fns.values():
        for _ in range(warmup):
            fn(obs)
    out = {k: {"wall": [], "cpu": []} for k in fns}
    for _ in range(iters):
        for name, fn in fns.items():
            w, c = time.perf_counter(), time.process_time()
            fn(obs)
            out[name]["cpu"].append((time.process_time() - c) * 1e3)
            out[name]["wall"].append((time.perf_counter() - w) * 1e3)
    return out


def print_profile(fn, obs, calls: int = 20, top: int = 12) -> None:
    """Self CPU time per operator over `calls` calls, and calls per chunk (the small-op count)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn(obs)
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    print(f"profile of the geosem cached path, {calls} calls: {total / calls / 1e3:.2f} ms self CPU per chunk")
    print(f"{'operator':<36}{'share':>7}{'calls/chunk':>13}{'ms/chunk':>10}")
    for e in events[:top]:
        print(f"{e.key[:35]:<36}{100 * e.self_cpu_time_total / total:>6.1f}%{e.count / calls:>13.0f}"
              f"{e.self_cpu_time_total / calls / 1e3:>10.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--steps", type=int, default=None, help="Euler steps (default: the config's)")
    ap.add_argument("--imagine-iters", type=int, default=10)
    ap.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                    help="also time the compiled policy (WAMPolicy(compile=True))")
    ap.add_argument("--profile", action="store_true",
                    help="also print the operators of the geosem cached path (torch.profiler, 20 calls)")
    args = ap.parse_args()
    from test_data_pipeline import write_synthetic

    resolution = PRESETS[args.preset].model["image_size"][0]
    work = Path(tempfile.mkdtemp(prefix="geosem-bench-latency-"))
    data = write_synthetic(work / "synth.hdf5", episodes=3, length=20, res=resolution)
    torch.set_num_threads(args.threads)
    policies = {v: WAMPolicy(checkpoint(work, data, args.preset, v), steps=args.steps) for v in ("rgb", "geosem")}
    obs = fake_observation(resolution, np.random.default_rng(0))
    if args.compile:
        policies["compiled"] = WAMPolicy(policies["geosem"].path, steps=args.steps, compile=True)
        noise = torch.randn(1, policies["geosem"].chunk_size, ACTION_DIM)
        diff = np.abs(policies["compiled"].predict_chunk(obs, noise) - policies["geosem"].predict_chunk(obs, noise)).max()
    res = time_interleaved({v: p.act for v, p in policies.items()}, obs, args.iters, args.warmup)
    res.update(time_interleaved({"imagine": imagine_runner(policies["geosem"], args.steps)}, obs,
                                args.imagine_iters, 1))
    cfg = policies["geosem"].model_cfg
    print(f"preset {args.preset}, {args.threads} thread(s), {cfg.flow.sample_steps if args.steps is None else args.steps} "
          f"Euler steps, cameras {resolution} px, {cfg.tokens_per_frame} tokens/frame, chunk {cfg.chunk_size}")
    print(f"{'mode':<18}{'median ms':>10}{'p95 ms':>9}{'cpu median ms':>15}")
    rows = [("rgb", "rgb cached"), ("geosem", "geosem cached"), ("compiled", "geosem compiled"), ("imagine", "geosem imagine")]
    for name, label in rows:
        if name not in res:
            continue
        med, p95 = statistics.median(res[name]["wall"]), float(np.percentile(res[name]["wall"], 95))
        print(f"{label:<18}{med:>10.2f}{p95:>9.2f}{statistics.median(res[name]['cpu']):>15.2f}")
    g, r = statistics.median(res["geosem"]["wall"]), statistics.median(res["rgb"]["wall"])
    gc, rc = statistics.median(res["geosem"]["cpu"]), statistics.median(res["rgb"]["cpu"])
    best, path = (statistics.median(res["compiled"]["wall"]), "compiled") if args.compile else (g, "cached")
    verdict = "met" if best <= BAR_MS else "NOT met"
    print(f"bar: geosem {path} median {best:.2f} ms <= {BAR_MS:.0f} ms: {verdict}")
    if args.compile:
        print(f"compiled / eager median: {best / g:.3f}; compile time {policies['compiled'].compile_s:.1f} s; "
              f"compiled chunk vs eager, same noise: max |difference| {diff:.1e} (schema action units)")
    print(f"geosem / rgb median: {g / r:.3f} wall, {gc / rc:.3f} cpu time (bar 1.00 +- 0.03)")
    print(f"imagine / cached median: {statistics.median(res['imagine']['wall']) / g:.2f}")
    if args.profile:
        print_profile(policies["geosem"].act, obs)
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} (figures are pessimistic when > cores)")


if __name__ == "__main__":
    main()
