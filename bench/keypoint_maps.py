"""Where a trained pathway looks: its keypoint maps over the first frames of each dataset, as a PNG.

    python bench/keypoint_maps.py RUN --data data/ep200.hdf5 --data data/ep-b2.hdf5 --out maps.png [--episodes 4]

For every dataset, one band: per camera (mosaic order) and episode, the first frame and, below it,
the same frame under the mean of the pathway's K spatial-softmax maps (the attention its keypoint
coordinates are expectations over; jet colours, scaled to each map's maximum), with the gate of
`pixel_seg_gate` applied when the run has it. A pathway that finds the object shows a hot spot on
it; one lost on a new mat spreads its mass or falls back to where objects usually are. Reads the
run's EMA weights; nothing is trained.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.network.pixel_encoder import PixelEncoder, foreground_log_prob, run_features, with_coords  # noqa: E402
from model.training import checkpoint as ckpt  # noqa: E402
from model.training import data as D  # noqa: E402


def attention(encoder, view: torch.Tensor, gate) -> torch.Tensor:
    """(B, 3, H, W) one camera's frames (B, 4, H, W with pixel_depth) -> (B, h, w): the mean of its
    keypoints' softmax maps."""
    f = encoder.features(view) if encoder.pretrained else run_features(encoder.features, with_coords(view), None)
    logits = encoder.keypoints(f)
    bias = foreground_log_prob(gate, f)
    if bias is not None:
        logits = logits + bias
    return logits.flatten(2).softmax(-1).reshape(logits.shape).mean(1)


def overlay(image: np.ndarray, heat: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB and an (h, w) map -> the image blended with the map in jet colours."""
    h = (255 * heat / max(float(heat.max()), 1e-12)).astype(np.uint8)
    h = cv2.resize(h, image.shape[1::-1], interpolation=cv2.INTER_NEAREST)
    jet = cv2.applyColorMap(h, cv2.COLORMAP_JET)[..., ::-1]
    return (0.5 * image + 0.5 * jet).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--data", action="append", type=Path, required=True, help="a dataset; repeatable")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    ap.add_argument("--episodes", type=int, default=4, help="first frames of this many episodes per dataset")
    ap.add_argument("--scale", type=int, default=3, help="pixels per image pixel in the figure")
    args = ap.parse_args()
    torch.set_num_threads(1)
    trained = ckpt.load(args.run)
    cfg = ckpt.model_config(trained.config, trained.folder)
    if not cfg.pixel_widths:
        raise SystemExit(f"error: {args.run} has no pixel pathway (pixel_widths)")
    if cfg.pixel_film:
        raise SystemExit(f"error: {args.run}'s pathway is conditioned on the instruction (pixel_film); not drawn here")
    enc = PixelEncoder(cfg)
    prefix = "pixel_encoder."
    enc.load_state_dict({k[len(prefix):]: v for k, v in trained.model.items() if k.startswith(prefix)}, strict=False)
    enc.eval()
    gates = enc.seg_heads if enc.seg_gate else [None] * enc.cameras
    bands = []
    for path in args.data:
        store = D.load_frames([path], require=(), image_size=cfg.image_size, aux_size=cfg.aux_size,
                              load_depth=False, load_seg=False, load_pixel_depth=cfg.pixel_depth)
        frames = store.episode_start[: args.episodes]
        pixels = torch.from_numpy(store.pathway_pixels(frames))  # with pixel_depth, the depth channel last
        tiles = []
        with torch.no_grad():
            for encoder, gate, view in zip(enc.encoders, gates, pixels.chunk(enc.cameras, dim=-1)):
                heat = attention(encoder, view, gate).numpy()
                for b in range(len(frames)):
                    image = (255 * view[b, :3].permute(1, 2, 0).numpy()).round().astype(np.uint8)
                    tiles.append(np.concatenate([image, overlay(image, heat[b])], 0))
        band = np.concatenate(tiles, 1)
        label = np.full((14, band.shape[1], 3), 255, np.uint8)
        cv2.putText(label, path.stem, (2, 11), cv2.FONT_HERSHEY_PLAIN, 0.8, (0, 0, 0), 1)
        bands.append(np.concatenate([label, band], 0))
    figure = np.concatenate(bands, 0)
    figure = cv2.resize(figure, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), figure[..., ::-1]):
        raise SystemExit(f"error: could not write {args.out}")
    print(f"{args.out}: {len(args.data)} datasets x {enc.cameras} cameras x {len(frames)} episodes")


if __name__ == "__main__":
    main()
