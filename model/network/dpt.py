"""DPT-style dense auxiliary heads (training only): depth and semantics of the future frames.

The paper's contribution (Sec. "Dense Structured World Supervision"): video tokens of the future
frames t+1..t+K are taken from several intermediate MoT blocks, reassembled into multi-scale
(time, height, width) volumes, fused coarse-to-fine with upsampling, and decoded by a geometry
head and a semantic head. This follows DPT (Ranftl et al. 2021, "Vision Transformers for Dense
Prediction"): Reassemble (project, resample to 4x, 2x, 1x, 1/2x of the token grid, 3x3 conv),
then RefineNet-style fusion blocks (residual conv units, add, upsample 2x), extended to 3D as the
paper says. The 3D convolutions are factorized into a spatial (1, 3, 3) and a temporal (3, 1, 1)
kernel (R(2+1)D, Tran et al. 2018) to keep the heads cheap on a CPU.

Output resolution: the fusion path ends at 4x the token grid (DPT upsamples once more, to half
the input image; we leave that step to the head's resize, which measured a quarter of the head's
cost at tiny sizes); the heads then resize to `ModelConfig.aux_size` (Ho, Wo) of the whole camera
mosaic, where the depth / segmentation targets live. For `tiny` (6 x 12 token grid) that is
24 x 48 inside the fusion and 48 x 96 out (48 x 48 per camera).

Shapes: B batch, K future frames, gh x gw token grid, Dv video width, F fusion features.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import batch_mean, masked_mean
from .preprocess import denormalize_depth, normalize_depth


def _resize(x: torch.Tensor, size) -> torch.Tensor:
    """(B, C, K, h, w) -> (B, C, K, *size), bilinear in space, time untouched."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    B, C, K, h, w = x.shape
    y = F.interpolate(x.transpose(1, 2).reshape(B * K, C, h, w), size=tuple(size), mode="bilinear", align_corners=False)
    return y.reshape(B, K, C, *size).transpose(1, 2)


class Conv2p1d(nn.Module):
    """Factorized 3D convolution: spatial (1, 3, 3) then temporal (3, 1, 1)."""

    def __init__(self, cin: int, cout: int, bias: bool = True):
        super().__init__()
        self.spatial = nn.Conv3d(cin, cout, (1, 3, 3), padding=(0, 1, 1), bias=bias)
        self.temporal = nn.Conv3d(cout, cout, (3, 1, 1), padding=(1, 0, 0), bias=bias)

    def forward(self, x):
        return self.temporal(self.spatial(x))


class ResidualConvUnit3d(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.conv1 = Conv2p1d(features, features)
        self.conv2 = Conv2p1d(features, features)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class Reassemble3d(nn.Module):
    """Tokens of one tap -> a (B, c, K, s*gh, s*gw) volume (DPT Reassemble_s, 'ignore' readout)."""

    def __init__(self, dim: int, channels: int, features: int, scale: float):
        super().__init__()
        self.project = nn.Conv3d(dim, channels, 1)
        if scale > 1:
            s = int(scale)
            self.resample = nn.ConvTranspose3d(channels, channels, (1, s, s), stride=(1, s, s))
        elif scale < 1:
            self.resample = nn.Conv3d(channels, channels, (1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1))
        else:
            self.resample = nn.Identity()
        self.out = nn.Conv3d(channels, features, (1, 3, 3), padding=(0, 1, 1), bias=False)

    def forward(self, tokens: torch.Tensor, frames: int, grid: tuple[int, int]) -> torch.Tensor:
        B, _, D = tokens.shape
        gh, gw = grid
        x = tokens.reshape(B, frames, gh, gw, D).permute(0, 4, 1, 2, 3)  # (B, Dv, K, gh, gw)
        return self.out(self.resample(self.project(x)))  # (B, F, K, s*gh, s*gw)


class FusionBlock3d(nn.Module):
    """DPT FeatureFusionBlock: out = rcu2(up(path) + rcu1(skip)), then a 1x1x1 projection.

    The path from the coarser level is upsampled to this level's size on entry (DPT upsamples
    2x on exit; same result, except that the finest level is not upsampled here).
    """

    def __init__(self, features: int, coarsest: bool = False):
        super().__init__()
        # The coarsest block has no incoming path, so its skip unit would never run (DPT's
        # refinenet4 carries an unused one; dropping it keeps every parameter trained).
        self.rcu1 = None if coarsest else ResidualConvUnit3d(features)
        self.rcu2 = ResidualConvUnit3d(features)
        self.out = nn.Conv3d(features, features, 1)

    def forward(self, path: torch.Tensor | None, skip: torch.Tensor) -> torch.Tensor:
        x = skip if self.rcu1 is None else _resize(path, skip.shape[-2:]) + self.rcu1(skip)
        return self.out(self.rcu2(x))  # (B, F, K, h, w) at the skip's size


class DenseHead(nn.Module):
    """DPT output head: conv F -> F/2, resize to the aux resolution, conv, ReLU, 1x1 to `out`."""

    def __init__(self, features: int, out: int, size: tuple[int, int]):
        super().__init__()
        self.size = tuple(size)
        hidden = max(features // 2, 8)
        self.conv1 = nn.Conv3d(features, hidden, (1, 3, 3), padding=(0, 1, 1))
        self.conv2 = nn.Conv3d(hidden, hidden, (1, 3, 3), padding=(0, 1, 1))
        self.conv3 = nn.Conv3d(hidden, out, 1)

    def forward(self, x):
        x = _resize(self.conv1(x), self.size)  # (B, F/2, K, Ho, Wo)
        return self.conv3(F.relu(self.conv2(F.relu(x))))  # (B, out, K, Ho, Wo)


def _weighted_mean(err: torch.Tensor, frame_mask, weight: torch.Tensor | None) -> torch.Tensor:
    """err (B, K) -> scalar: mean over valid frames per sample, then over samples (weighted)."""
    per, valid = masked_mean(err, frame_mask)
    if weight is None:
        return batch_mean(per, valid)
    w = weight * valid.to(per.dtype)
    return (per * w).sum() / w.sum().clamp_min(1e-8)


class DenseHeads(nn.Module):
    """Shared reassemble + fusion neck, and the geometry and/or semantic heads that are on."""

    def __init__(self, cfg, geometry: bool, semantic: bool):
        super().__init__()
        if not (geometry or semantic):
            raise ValueError("DenseHeads needs at least one of the geometry and semantic heads")
        self.taps = cfg.dense_taps
        self.grid = cfg.token_grid
        self.size = tuple(cfg.aux_size)
        feats = cfg.dense.features
        n = len(self.taps)
        # DPT resamples its four taps to 4x, 2x, 1x, 1/2x of the token grid (fine to coarse).
        scales = [2.0 ** (2 - i) for i in range(n)]
        self.reassemble = nn.ModuleList(
            Reassemble3d(cfg.video_dim, c, feats, s) for c, s in zip(cfg.dense.reassemble_channels, scales)
        )
        self.fusion = nn.ModuleList(FusionBlock3d(feats, coarsest=(i == n - 1)) for i in range(n))
        self.geometry = DenseHead(feats, 1, cfg.aux_size) if geometry else None
        # depth_prior_offset: the pre-sigmoid per-pixel offset (Ho, Wo), zero until set_depth_prior
        if geometry and cfg.dense.depth_prior_offset:
            self.register_buffer("depth_offset", torch.zeros(tuple(cfg.aux_size)))
        else:
            self.depth_offset = None
        self.semantic = DenseHead(feats, cfg.num_classes, cfg.aux_size) if semantic else None

    def forward(self, taps: list[torch.Tensor], frames: int) -> dict[str, torch.Tensor]:
        """taps: one (B, K*gh*gw, Dv) future-frame token tensor per tap block, in tap order.

        Returns {"depth": (B, K, Ho, Wo) normalized depth in [0, 1], "seg": (B, K, classes, Ho, Wo)
        logits} for the heads that exist.
        """
        vols = [r(t, frames, self.grid) for r, t in zip(self.reassemble, taps)]
        path = None
        for fuse, vol in zip(reversed(self.fusion), reversed(vols)):  # coarse to fine
            path = fuse(path, vol)  # (B, F, K, h_i, w_i)
        out = {}
        if self.geometry is not None:
            logits = self.geometry(path)[:, 0]  # (B, K, Ho, Wo)
            out["depth"] = torch.sigmoid(logits if self.depth_offset is None else logits + self.depth_offset)
        if self.semantic is not None:
            out["seg"] = self.semantic(path).transpose(1, 2)  # (B, K, classes, Ho, Wo)
        return out

    def set_depth_prior(self, prior_m: torch.Tensor) -> None:
        """depth_prior_offset: the offset at which the head, with a zero output, predicts the
        depth map prior_m (Ho, Wo), in metres."""
        if self.depth_offset is None:
            raise ValueError("this geometry head has no prior offset (dense.depth_prior_offset)")
        if tuple(prior_m.shape) != self.size:
            raise ValueError(f"the depth prior is {tuple(prior_m.shape)}, expected the aux size {self.size}")
        self.depth_offset.copy_(torch.logit(normalize_depth(prior_m.to(self.depth_offset)), eps=1e-3))

    def losses(self, taps: list[torch.Tensor], frames: int, batch: dict, frame_mask,
               weight: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Paper Eq. L_geo / L_sem: per-frame L1 on normalized depth / pixel-wise cross-entropy,
        averaged over the K future frames (frame_mask (B, K): frames past the episode end are out).
        weight (B,): per-sample weights (the noise gate, DenseHeadConfig.gate); the batch mean is
        then weighted, and zero when every weight is."""
        pred = self(taps, frames)
        out = {}
        if "depth" in pred:
            target = normalize_depth(self._target(batch, "depth", frames))
            err = (pred["depth"] - target).abs().flatten(2).mean(-1)  # (B, K)
            out["geo"] = _weighted_mean(err, frame_mask, weight)
        if "seg" in pred:
            target = self._target(batch, "seg", frames).long()
            logits = pred["seg"]  # (B, K, classes, Ho, Wo)
            ce = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1), reduction="none")  # (B*K, Ho, Wo)
            out["sem"] = _weighted_mean(ce.reshape(target.shape).flatten(2).mean(-1), frame_mask, weight)
        return out

    def _target(self, batch: dict, name: str, frames: int) -> torch.Tensor:
        if name not in batch:
            head = "geometry" if name == "depth" else "semantic"
            raise KeyError(f"the {head} loss is on but the batch has no {name!r} (B, K, Ho, Wo)")
        target = batch[name][:, :frames]
        if tuple(target.shape[-2:]) != self.size:
            raise ValueError(f"batch {name} maps are {tuple(target.shape[-2:])}, expected the aux size {self.size}")
        return target


@torch.no_grad()
def dense_predictions(model, latent0, future, state, text, text_mask, pixels=None, s_video=None) -> dict[str, torch.Tensor]:
    """A GeoSemWAM's heads on given future latents, in the dataset's units:
    {"depth": (B, K, Ho, Wo) m, "seg": (B, K, Ho, Wo) class ids}.

    The future latents enter at noise level s_video (B,) (default 0: clean, the end point of
    denoising, which training rarely samples); the caller noises them. Empty when the model has no
    dense heads.
    """
    pred = model.predict_dense(latent0, future, state, text, text_mask, s_video=s_video, pixels=pixels)
    out = {}
    if "depth" in pred:
        out["depth"] = denormalize_depth(pred["depth"])  # (B, K, Ho, Wo) m
    if "seg" in pred:
        out["seg"] = pred["seg"].argmax(2)  # (B, K, Ho, Wo) class ids
    return out
