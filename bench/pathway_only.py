"""The pixel pathway and its waypoint head trained alone, on their own loss.

    python bench/pathway_only.py DATA.hdf5 [--steps 1500] [--set pixel_film=true] [--threads 2]

With `pixel_detach` only the waypoint loss trains the pathway's convolutions, keypoints and head
(model/waypoints.py), so they learn the same without the rest of the WAM, in minutes instead of
the WAM's half hour: the quick test of whether a pathway can localise the grasp point on layouts
it never saw. The pathway is the one of the policies in docs/first-runs.md (64 px,
`pixel_widths=[32,64,64]`, shift 2, the head deployed), overridden by `--set` (ModelConfig
fields); trained as `geosem train` trains it (AdamW 5e-4, betas (0.9, 0.95), weight decay 0.01,
clipping 1.0, batch 64) on the frames whose grasp is still ahead, of the training episodes of the
same split (10% held out, seed 0). Prints, every 500 steps, the median distance of the predicted
grasp point from the demo's on the held-out frames and the share within 3 cm.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from model import data as D  # noqa: E402
from model.config import make_config  # noqa: E402
from model.overrides import parse_overrides  # noqa: E402
from model.pixel_encoder import PixelEncoder, instruction_vector  # noqa: E402
from model.wam_data import encode_text  # noqa: E402
from model.waypoints import WaypointHead, normalize_waypoints, waypoint_targets  # noqa: E402

PATHWAY = {"image_size": [64, 64], "aux_size": [32, 64], "pixel_widths": [32, 64, 64], "pixel_shift": 2,
           "pixel_waypoints": 1.0, "pixel_detach": True, "pixel_waypoint_input": True}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a ModelConfig field")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = make_config("tiny", "geosem", **{**PATHWAY, **parse_overrides(args.set)})
    store = D.load_frames([args.data], require=(), image_size=cfg.image_size, aux_size=cfg.aux_size,
                          load_depth=False, load_seg=False, load_objects=False)
    train_eps, val_eps = D.split_episodes(store.num_episodes, 0.1, 0)
    norm = D.compute_stats(store, train_eps)
    points, ahead = waypoint_targets(store.actions, store.episode_start, store.episode_length)
    way = normalize_waypoints(points, *norm.action_center_half())
    half = norm.action_center_half()[1][:3]
    text = encode_text(store.instructions)
    episode = np.repeat(np.arange(store.num_episodes), store.episode_length)
    train, val = (f[ahead[f, 0]] for f in (store.frames_of(train_eps), store.frames_of(val_eps)))

    def batch(frames):
        instr = store.episode_instruction[episode[frames]]
        vec = (instruction_vector(torch.from_numpy(text.tokens[instr]).float(), torch.from_numpy(text.mask[instr]))
               if cfg.pixel_film else None)  # what the FiLM-conditioned pathway reads
        pixels = torch.from_numpy(store.rgb[frames].transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0))
        return pixels, vec, torch.from_numpy(way[frames]).float(), torch.from_numpy(ahead[frames])

    enc = PixelEncoder(cfg)
    opt = torch.optim.AdamW(enc.parameters(), lr=5e-4, betas=(0.9, 0.95), weight_decay=0.01)
    rng = np.random.default_rng(args.seed)
    print(f"{len(train_eps)} training / {len(val_eps)} held-out episodes, {len(train)} / {len(val)} frames; "
          f"overrides {args.set or 'none'}")
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        enc.train()
        pixels, vec, target, mask = batch(rng.choice(train, args.batch_size))
        loss = WaypointHead.prediction_loss(enc.encode(pixels, instruction=vec)[2], target, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(enc.parameters(), 1.0)
        opt.step()
        if step % 500 == 0 or step == args.steps:
            enc.eval()
            errs = []
            with torch.no_grad():
                for i in range(0, len(val), 256):
                    pixels, vec, target, _ = batch(val[i: i + 256])
                    pred = enc.encode(pixels, instruction=vec)[2]
                    errs.append(np.linalg.norm((pred - target)[:, :3].numpy() * half, axis=-1))
            e = np.concatenate(errs)
            print(f"step {step}: training loss {loss.item():.4f}, held-out grasp error median {100 * np.median(e):.2f} cm, "
                  f"{100 * np.mean(e < 0.03):.0f}% within 3 cm ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
