"""Label-free augmentation of the current frame's pixels in training, the same for every variant.

    pixels = augment_pixels(batch["pixels"], AugmentSpec(color=0.4, conv=0.25), seed=0, step=17)

Two kinds, each per sample and per camera of the mosaic, applied to the pixels the model reads
(the pixel pathway's input), never to the targets (future latents, depth, segmentation, actions):

- **photometric** (`color` = s): brightness and contrast scaled by factors in [1 - s, 1 + s],
  saturation by a factor in [max(0, 1 - 2s), 1 + 2s], and the hue turned about the grey axis by up
  to s / 2 of a full turn (colour jitter as UMI and LeRobot use it, wider). Applied to a share
  `color_share` of each batch; the rest stay clean, so that learning on clean images is not
  slowed (the SVEA argument: the augmented copy as a second stream, here a share of the batch).
- **random convolution** (`conv` = share of each batch): a 3x3 convolution from 3 to 3 channels
  with weights drawn from N(0, 1) and a sigmoid (SODA / SVEA's random conv, Lee et al. 2020), one
  kernel per sample and camera: colours and local textures the demos never had.

The draws come from their own generator, seeded by (training seed, step): the same step of two
runs with the same seed sees the same augmentation whatever the variant, the model's own draws
(noise levels, dropout) are untouched, and a resumed run repeats them. Geometric augmentation is
the pathway's own random shift (`pixel_shift`, model/network/pixel_encoder.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

_GREY = torch.tensor([0.299, 0.587, 0.114])  # Rec. 601 luma


@dataclass(frozen=True)
class AugmentSpec:
    color: float = 0.0  # photometric strength s in [0, 1); 0 = off
    color_share: float = 1.0  # share of each batch that is colour-jittered
    conv: float = 0.0  # share of each batch through a random convolution; 0 = off

    def __post_init__(self):
        if not (math.isfinite(self.color) and 0.0 <= self.color < 1.0):
            raise ValueError(f"augment_color ({self.color}) must be in [0, 1)")
        for name in ("color_share", "conv"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"augment_{name} ({v}) must be in [0, 1]")

    @property
    def active(self) -> bool:
        return (self.color > 0 and self.color_share > 0) or self.conv > 0


def generator(seed: int, step: int) -> torch.Generator:
    """The augmentation's own generator for one step of one run."""
    state = np.random.SeedSequence([int(seed), int(step), 0xA06]).generate_state(2, np.uint64)
    return torch.Generator().manual_seed(int(state[0] >> np.uint64(1)))


def _hue_matrices(angle: torch.Tensor) -> torch.Tensor:
    """(N,) angles in radians -> (N, 3, 3) RGB rotations about the grey axis (1, 1, 1) / sqrt(3)."""
    c, s = torch.cos(angle), torch.sin(angle)
    k = 1.0 / math.sqrt(3.0)
    one = torch.ones_like(c)
    # Rodrigues' rotation about the unit axis u = (k, k, k): R = c I + s [u]x + (1 - c) u u^T
    outer = (1 - c)[:, None, None] * (k * k) * torch.ones(len(angle), 3, 3)
    eye = c[:, None, None] * torch.eye(3)
    cross = torch.stack([torch.stack([0 * one, -k * s, k * s], -1),
                         torch.stack([k * s, 0 * one, -k * s], -1),
                         torch.stack([-k * s, k * s, 0 * one], -1)], 1)
    return eye + cross + outer


def photometric(x: torch.Tensor, s: float, g: torch.Generator) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> colour-jittered at strength s (module docstring), in [0, 1]."""
    n = x.shape[0]
    u = torch.rand(n, 4, generator=g) * 2 - 1  # brightness, contrast, saturation, hue in [-1, 1]
    bright = (1 + s * u[:, 0]).to(x)
    contrast = (1 + s * u[:, 1]).to(x)
    sat = (1 + 2 * s * u[:, 2]).clamp_min(0.0).to(x)
    hue = _hue_matrices(u[:, 3] * math.pi * s).to(x)  # up to s / 2 of a turn
    grey = _GREY.to(x)
    x = x * bright[:, None, None, None]
    mean = torch.einsum("nchw,c->n", x, grey)[:, None, None, None] / (x.shape[-1] * x.shape[-2])
    x = (x - mean) * contrast[:, None, None, None] + mean
    lum = torch.einsum("nchw,c->nhw", x, grey)[:, None]
    x = lum + (x - lum) * sat[:, None, None, None]
    x = torch.einsum("nij,njhw->nihw", hue, x)
    return x.clamp(0.0, 1.0)


def random_conv(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> sigmoid(conv3x3(x)) with one N(0, 1) kernel per image."""
    n, c, h, w = x.shape
    weight = torch.randn(n * c, c, 3, 3, generator=g).to(x)
    y = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate").reshape(1, n * c, h + 2, w + 2), weight, groups=n)
    return torch.sigmoid(y.reshape(n, c, h, w))


def _chosen(n: int, share: float, g: torch.Generator) -> torch.Tensor:
    """(n,) bool: which samples a share applies to (each independently with that probability)."""
    return torch.rand(n, generator=g) < share


def augment_pixels(pixels: torch.Tensor, spec: AugmentSpec, seed: int, step: int, cameras: int = 2) -> torch.Tensor:
    """(B, 3, H, cameras * W) mosaic in [0, 1] -> the augmented mosaic (a new tensor; the input
    is untouched). Deterministic in (spec, seed, step, the pixels)."""
    if not spec.active:
        return pixels
    g = generator(seed, step)
    B, C, H, W = pixels.shape
    views = pixels.reshape(B, C, H, cameras, W // cameras).permute(0, 3, 1, 2, 4).reshape(B * cameras, C, H, W // cameras)
    out = views.clone()
    if spec.color > 0 and spec.color_share > 0:
        pick = _chosen(len(out), spec.color_share, g)
        jittered = photometric(out, spec.color, g)  # drawn for every image: the draws stay aligned
        out = torch.where(pick.to(out.device)[:, None, None, None], jittered, out)
    if spec.conv > 0:
        pick = _chosen(len(out), spec.conv, g)
        convolved = random_conv(out, g)
        out = torch.where(pick.to(out.device)[:, None, None, None], convolved, out)
    return out.reshape(B, cameras, C, H, W // cameras).permute(0, 2, 3, 1, 4).reshape(B, C, H, W)
