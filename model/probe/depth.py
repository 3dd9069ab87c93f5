"""The depth probe: metrics, the token-free prior, and linear / conv read-outs of frozen tokens
trained on training-episode samples and scored on held-out ones."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from geosem_common import schema
from model.probe.config import DepthProbeConfig
from model.probe.samples import SampleSet, valid_depth

DEPTH_METRICS = ("abs_rel", "rmse", "delta1", "delta2", "delta3")


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """The standard monocular-depth metrics (Eigen et al. 2014) over valid pixels.

    AbsRel = mean |d - d*| / d*, RMSE = sqrt(mean (d - d*)^2) in metres, and delta_k = share of
    pixels with max(d / d*, d* / d) < 1.25^k. Pooled over all pixels of all samples.
    """
    if mask is None:
        mask = valid_depth(gt)
    d, g = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    if d.size == 0:
        return {k: float("nan") for k in DEPTH_METRICS} | {"pixels": 0}
    d = np.clip(d, *schema.DEPTH_RANGE)
    ratio = np.maximum(d / g, g / d)
    return {
        "abs_rel": float(np.mean(np.abs(d - g) / g)),
        "rmse": float(np.sqrt(np.mean((d - g) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
        "pixels": int(d.size),
    }


def camera_metrics(pred: np.ndarray, gt: np.ndarray, cameras) -> dict[str, dict]:
    """depth_metrics per camera: the mosaic's width splits evenly among `cameras`, in order.

    The wrist camera sees the fingers a few centimetres away, where a small error is a large
    relative one, so its AbsRel is usually far above the third-person camera's.
    """
    W, n = gt.shape[-1], len(cameras)
    return {c: depth_metrics(pred[..., i * W // n : (i + 1) * W // n], gt[..., i * W // n : (i + 1) * W // n])
            for i, c in enumerate(cameras)}


def depth_prior(train_depth: np.ndarray) -> np.ndarray:
    """The token-free baseline: per-pixel geometric mean of the training depth maps (Ho, Wo).

    It already knows the fixed scene layout and where the wrist camera sees its fingers; a probe
    only shows that tokens encode depth when it beats this prior on held-out frames.
    """
    valid = valid_depth(train_depth)
    logd = np.log(np.clip(train_depth, *schema.DEPTH_RANGE))
    count = valid.sum(0)
    overall = float(logd[valid].mean()) if valid.any() else 0.0
    mean = np.where(count > 0, (logd * valid).sum(0) / np.maximum(count, 1), overall)
    return np.exp(mean).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Depth probes


class LinearDepthProbe(nn.Module):
    """Per-token linear map to an (r x r) log-depth patch, then bilinear to the output size.

    A linear read-out is the usual frozen-feature probe (DINOv2's linear depth evaluation reads
    depth from patch tokens with one linear layer and upsamples); predicting a sub-token patch
    lets even a linear probe place an edge inside a token.
    """

    def __init__(self, dim: int, grid: tuple[int, int], out_size: tuple[int, int], r: int):
        super().__init__()
        self.grid, self.out_size, self.r = grid, out_size, r
        self.proj = nn.Linear(dim, r * r)
        self.prior = nn.Parameter(torch.zeros(out_size))  # (Ho, Wo) log-depth map, set by the fit

    def forward(self, tokens):  # tokens (B, N, D) -> (B, Ho, Wo) log depth
        B = tokens.shape[0]
        h, w = self.grid
        r = self.r
        x = self.proj(tokens)  # (B, h*w, r*r)
        x = x.view(B, h, w, r, r).permute(0, 1, 3, 2, 4).reshape(B, 1, h * r, w * r)  # (B, 1, h*r, w*r)
        return F.interpolate(x, size=self.out_size, mode="bilinear", align_corners=False)[:, 0] + self.prior


class ConvDepthProbe(nn.Module):
    """A small decoder: 1x1 projection, then (2x upsample, 3x3 conv, GELU) blocks up to about
    half the output size, a 3x3 output conv and bilinear resizing to the output size."""

    def __init__(self, dim: int, grid: tuple[int, int], out_size: tuple[int, int], channels: int):
        super().__init__()
        self.grid, self.out_size = grid, out_size
        self.inp = nn.Sequential(nn.Conv2d(dim, channels, 1), nn.GELU())
        ups = max(0, math.ceil(math.log2(max(out_size[0] / grid[0], 1.0))) - 1)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                          nn.Conv2d(channels, channels, 3, padding=1), nn.GELU())
            for _ in range(ups)
        )
        self.out = nn.Conv2d(channels, 1, 3, padding=1)
        self.prior = nn.Parameter(torch.zeros(out_size))  # (Ho, Wo) log-depth map, set by the fit

    def forward(self, tokens):  # tokens (B, N, D) -> (B, Ho, Wo) log depth
        B, N, D = tokens.shape
        h, w = self.grid
        x = tokens.transpose(1, 2).reshape(B, D, h, w)  # (B, D, h, w)
        x = self.inp(x)  # (B, C, h, w)
        for block in self.blocks:
            x = block(x)  # (B, C, 2h, 2w) each
        x = self.out(x)  # (B, 1, h', w')
        return F.interpolate(x, size=self.out_size, mode="bilinear", align_corners=False)[:, 0] + self.prior


@dataclass
class FittedDepthProbe:
    module: nn.Module
    mean: np.ndarray  # (D,) feature standardization from training samples
    std: np.ndarray
    losses: list[float]

    def predict(self, tokens: np.ndarray, batch: int = 64) -> np.ndarray:
        """(S, N, D) tokens -> (S, Ho, Wo) depth in metres."""
        self.module.eval()
        out = []
        with torch.no_grad():
            for i in range(0, len(tokens), batch):
                x = torch.from_numpy(((tokens[i : i + batch] - self.mean) / self.std).astype(np.float32))
                out.append(torch.exp(self.module(x)).numpy())
        return np.clip(np.concatenate(out), *schema.DEPTH_RANGE).astype(np.float32)


def fit_depth_probe(
    tokens: np.ndarray, depth: np.ndarray, grid: tuple[int, int], cfg: DepthProbeConfig, progress=None
) -> FittedDepthProbe:
    """Train a probe on frozen tokens (S, N, D) to predict depth (S, Ho, Wo).

    prediction = per-pixel log-depth map (initialised at `depth_prior` of these training maps)
    + a read-out of the tokens (initialised at zero). Loss: L1 on log depth over valid pixels,
    relative like AbsRel. The same seed gives the same initialisation and the same batch order
    for every checkpoint.
    """
    S, N, D = tokens.shape
    if grid[0] * grid[1] != N:
        raise ValueError(f"token grid {grid} has {grid[0] * grid[1]} cells, but there are {N} tokens")
    out_size = tuple(depth.shape[1:])
    flat = tokens.reshape(-1, D)  # (S*N, D)
    mean = flat.mean(0).astype(np.float32)
    std = (flat.std(0) + 1e-6).astype(np.float32)
    x_all = torch.from_numpy(((tokens - mean) / std).astype(np.float32))  # (S, N, D)
    mask_all = torch.from_numpy(valid_depth(depth))  # (S, Ho, Wo)
    y_all = torch.from_numpy(np.log(np.clip(depth, *schema.DEPTH_RANGE)).astype(np.float32))

    torch.manual_seed(cfg.seed)
    if cfg.kind == "linear":
        module = LinearDepthProbe(D, grid, out_size, cfg.subpixel)
        last = module.proj
    else:
        module = ConvDepthProbe(D, grid, out_size, cfg.conv_channels)
        last = module.out
    # Start exactly as the token-free per-pixel prior of the training maps (zero-init read-out,
    # DiT-style, plus a trainable per-pixel log-depth map initialised at the prior). The scene
    # layout and the wrist camera's fingers are then not credited to the tokens: a shared
    # per-token map cannot know where in the mosaic a token sits (RoPE puts position into
    # attention, not into the token), and whatever the probe gains over the prior row of the
    # table is information the tokens carry. Random initial weights would also add a log-depth
    # error of std ~0.6 that a short probe run never fully removes.
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        module.prior.copy_(torch.from_numpy(np.log(depth_prior(depth))))
    opt = torch.optim.AdamW(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, 0xD3])
    losses = []
    module.train()
    for step in range(cfg.steps):
        idx = torch.from_numpy(rng.choice(S, min(cfg.batch_size, S), replace=False))
        pred = module(x_all[idx])  # (B, Ho, Wo)
        m = mask_all[idx]
        loss = (pred - y_all[idx]).abs()[m].mean() if m.any() else pred.sum() * 0.0
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if progress is not None:
            progress.update(1)
    return FittedDepthProbe(module, mean, std, losses)


def probe_depth(
    tokens: np.ndarray, grid, depth: np.ndarray, samples: SampleSet, cfg: DepthProbeConfig, progress=None,
    cameras=None,
) -> tuple[dict, np.ndarray]:
    """Fit on training-episode samples, score on held-out ones -> (metrics, held-out predictions)."""
    tr, te = samples.train_idx, samples.heldout_idx
    probe = fit_depth_probe(tokens[tr], depth[tr], grid, cfg, progress)
    pred = probe.predict(tokens[te])  # (S_held, Ho, Wo)
    metrics = depth_metrics(pred, depth[te])
    metrics["train_loss_last"] = float(np.mean(probe.losses[-20:]))
    if cameras:
        metrics["per_camera"] = camera_metrics(pred, depth[te], cameras)
    return metrics, pred
