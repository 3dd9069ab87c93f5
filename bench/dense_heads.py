"""What the dense heads of a trained run have learnt: held-out depth AbsRel per camera on valid
pixels, against the per-pixel mean-depth prior, and segmentation mIoU, at several noise levels.

    python bench/dense_heads.py RUN_DIR [--levels 0 0.5 0.8 1] [--windows 256] [--threads 2]

The heads read the video expert's future tokens at the sampled noise level s of training
(shifted-uniform, median 0.83 at shift 5); `geosem train`'s validation reads them at s = 0
(clean future latents, the end point of denoising). Here every level of `--levels` is scored on
the same held-out windows of the run's own split and data, the future latents noised with a
fixed generator. The prior is `model.probe.depth_prior` of the training windows' future depth
maps: a head that does not beat it has learnt nothing about where things are.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from geosem_common import schema  # noqa: E402
from model.network import flow  # noqa: E402
from model.network.dpt import denormalize_depth  # noqa: E402
from model.network.wam import GeoSemWAM  # noqa: E402
from model.probe.depth import camera_metrics, depth_prior  # noqa: E402
from model.training import checkpoint as ckpt  # noqa: E402
from model.training.autoencoder_stage import load_autoencoder  # noqa: E402
from model.training.distributed import Dist  # noqa: E402
from model.training.runconfig import RunConfig  # noqa: E402
from model.training.wam_data import prepare_data, to_torch  # noqa: E402


def per_camera(pred: np.ndarray, gt: np.ndarray, cameras) -> dict[str, float]:
    return {c: m["abs_rel"] for c, m in camera_metrics(pred, gt, cameras).items()}


def miou(pred: np.ndarray, gt: np.ndarray) -> float:
    ious = []
    for c in range(len(schema.CLASS_NAMES)):
        union = np.logical_or(pred == c, gt == c).sum()
        if union:
            ious.append(np.logical_and(pred == c, gt == c).sum() / union)
    return float(np.mean(ious))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, 0.5, 0.8, 1.0])
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    run_cfg = RunConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    c = ckpt.load(args.run)
    ae = load_autoencoder(args.run, run_cfg.model, "cpu")
    data, _, _ = prepare_data(run_cfg, run_cfg.data, args.run, Dist(), stats=c.stats, ae=ae, progress=False)
    model = GeoSemWAM(run_cfg.model)
    model.load_state_dict(c.model, strict=False)
    model.eval()
    if model.dense is None:
        raise SystemExit(f"{args.run} has no dense heads (variant {run_cfg.variant})")
    cams = run_cfg.model.cameras
    rng = np.random.default_rng(0)
    train_frames = data.store.frames_of(data.train_eps)
    prior_batch = data.batch(rng.choice(train_frames, min(2048, len(train_frames)), replace=False))
    prior = depth_prior(prior_batch["depth"][prior_batch["frame_mask"]])  # (Ho, Wo)
    starts = data.val_starts(args.windows)
    out = {"run": str(args.run), "windows": int(len(starts)), "levels": {}}
    gts, segs = [], []
    preds = {s: ([], []) for s in args.levels}
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for i in range(0, len(starts), 64):
            b = to_torch(data.batch(starts[i: i + 64]), "cpu")
            fm = b["frame_mask"].numpy()
            fut = b["latents"][:, 1:]
            eps = torch.randn(fut.shape, generator=g)
            gts.append(b["depth"].numpy()[fm])
            segs.append(b["seg"].numpy()[fm])
            for s in args.levels:
                level = torch.full((fut.shape[0],), float(s))
                noisy = flow.interpolate(fut, eps, level)
                pred = model.predict_dense(b["latents"][:, 0], noisy, b["state"], b["text"], b["text_mask"],
                                           s_video=level, pixels=b.get("pixels"))
                preds[s][0].append(denormalize_depth(pred["depth"]).numpy()[fm])
                preds[s][1].append(pred["seg"].argmax(2).numpy()[fm])
    gt, seg = np.concatenate(gts), np.concatenate(segs)
    out["prior_abs_rel"] = per_camera(np.broadcast_to(prior, gt.shape), gt, cams)
    print(f"{args.run}: {len(starts)} held-out windows, {len(gt)} future frames")
    print(f"  mean-depth prior: AbsRel " + ", ".join(f"{k} {v:.3f}" for k, v in out["prior_abs_rel"].items()))
    for s in args.levels:
        d, sg = np.concatenate(preds[s][0]), np.concatenate(preds[s][1])
        rec = {"abs_rel": per_camera(d, gt, cams), "seg_miou": miou(sg, seg), "seg_pixel_acc": float((sg == seg).mean())}
        out["levels"][str(s)] = rec
        print(f"  s = {s:.2f}: AbsRel " + ", ".join(f"{k} {v:.3f}" for k, v in rec["abs_rel"].items())
              + f"; seg mIoU {rec['seg_miou']:.3f}, pixel acc {rec['seg_pixel_acc']:.3f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
