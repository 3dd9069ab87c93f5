"""Inference latency per action chunk from a raw observation, rgb vs geosem (and imagine mode).

    python bench/inference_latency.py [--preset tiny] [--threads 2] [--iters 100] [--steps 10]

Each timed call goes from a policy-protocol observation dict (uint8 camera images, robot state,
instruction) to an action chunk: camera mosaic + resize, autoencoder encode + latent
normalization, cached instruction states, video prefill, Euler steps on the action tokens. The
weights are random (latency does not depend on their values). On a shared machine the figures
are pessimistic: rerun on an idle one for the real numbers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from geosem_common.schema import CAMERAS, STATE_DIM, state_vector
from model.autoencoder import ImageAutoencoder
from model.config import make_config
from model.preprocess import observation_mosaic
from model.text import TextEncoder
from model.wam import GeoSemWAM


def fake_observation(resolution: int, rng: np.random.Generator) -> dict:
    obs = {f"{c}_rgb": rng.integers(0, 256, (resolution, resolution, 3), dtype=np.uint8) for c in CAMERAS}
    obs.update(
        joint_pos=rng.standard_normal(7).astype(np.float32),
        gripper_opening=np.array([0.04], np.float32),
        ee_pos=rng.standard_normal(3).astype(np.float32),
        ee_rot6d=rng.standard_normal(6).astype(np.float32),
        instruction="pick up the red cube",
    )
    return obs


def make_runner(cfg, text_encoder, mode: str, steps: int):
    torch.manual_seed(0)
    model = GeoSemWAM(cfg).eval()
    ae = ImageAutoencoder(cfg.autoencoder).eval()

    @torch.no_grad()
    def run(obs):
        img = observation_mosaic(obs, cfg.image_size, cfg.cameras)  # (1, 3, H, n*W)
        z0 = ae.encode_normalized(img)  # (1, C, h, w)
        state = torch.from_numpy(state_vector(obs))[None].clamp(-1, 1)  # stands in for min/max normalization
        text, mask = text_encoder([obs["instruction"]])
        if mode == "imagine":
            return model.imagine(z0, state, text, mask, steps=steps)["actions"]
        return model.predict_actions(z0, state, text, mask, steps=steps)

    return run, model


def time_interleaved(fns: dict, obs, iters: int, warmup: int) -> dict[str, dict[str, list[float]]]:
    """Alternate the runners call by call, so that load changes on a shared machine hit all
    equally. Records wall time and this process's CPU time (ms) per call."""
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


def summary(ms: list[float]) -> tuple[float, float]:
    return statistics.median(ms), float(np.percentile(ms, 95))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, help="Euler steps (default: the config's)")
    ap.add_argument("--resolution", type=int, default=96, help="camera resolution of the fake observation")
    ap.add_argument("--imagine-iters", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    obs = fake_observation(args.resolution, np.random.default_rng(0))
    text_encoder = TextEncoder()
    cfgs = {v: make_config(args.preset, v) for v in ("rgb", "geosem")}
    steps = args.steps or cfgs["rgb"].flow.sample_steps
    runners = {v: make_runner(cfgs[v], text_encoder, "cached", steps)[0] for v in cfgs}
    res = time_interleaved(runners, obs, args.iters, args.warmup)
    imag = time_interleaved(
        {"imagine": make_runner(cfgs["geosem"], text_encoder, "imagine", steps)[0]}, obs, args.imagine_iters, 1
    )
    res.update(imag)
    cfg = cfgs["geosem"]
    print(
        f"preset {args.preset}, {args.threads} threads, {steps} Euler steps, cameras {args.resolution}px -> "
        f"{cfg.image_size[0]}px, {cfg.tokens_per_frame} tokens/frame, chunk {cfg.chunk_size}"
    )
    print(f"{'mode':<18}{'median ms':>10}{'p95 ms':>9}{'cpu median ms':>15}")
    for name, label in (("rgb", "rgb cached"), ("geosem", "geosem cached"), ("imagine", "geosem imagine")):
        med, p95 = summary(res[name]["wall"])
        print(f"{label:<18}{med:>10.2f}{p95:>9.2f}{statistics.median(res[name]['cpu']):>15.2f}")
    g, r = statistics.median(res["geosem"]["wall"]), statistics.median(res["rgb"]["wall"])
    gc, rc = statistics.median(res["geosem"]["cpu"]), statistics.median(res["rgb"]["cpu"])
    print(f"geosem / rgb median: {g / r:.3f} wall, {gc / rc:.3f} cpu time (the robust one on a loaded machine)")
    print(f"imagine / cached median: {statistics.median(res['imagine']['wall']) / g:.2f}")
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} (figures are pessimistic when > cores)")


if __name__ == "__main__":
    main()
