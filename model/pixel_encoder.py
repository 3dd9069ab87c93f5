"""A pixel pathway into the current-frame tokens, trained by the WAM's losses (ours, not the paper's).

    enc = PixelEncoder(cfg)                  # cfg.pixel_widths non-empty
    feats = enc(pixels)                      # (B, 3, H, n*W) in [0, 1] -> (B, gh*gw, Dv)
    cur_tokens = patch_embed(latent0) + feats

The paper's video expert sees the current frame only through the frozen VAE latent. At our scale
that latent keeps small objects poorly (docs/first-runs.md), and a policy has to read their
position from it. This pathway gives the current frame's tokens a second input: a small
convolutional encoder per camera, trained end to end (the image encoders of diffusion_policy and
robomimic work so), with one output vector per video token of that camera, added to the token's
patch embedding. Future frames stay latents (they are what the video loss predicts).

Each camera's encoder is a stack of stride-2 3x3 convolutions (GroupNorm, GELU), one per factor 2
between the camera image and its token grid, over the RGB image plus two coordinate channels
(CoordConv: position is what it must report). Its output projection starts at zero, so a new
model's tokens are exactly the latent's.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import ModelConfig


def _groups(channels: int) -> int:
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class CameraEncoder(nn.Module):
    """(B, 3, H, W) in [0, 1] -> (B, Dv, H / 2^n, W / 2^n), n = len(widths)."""

    def __init__(self, widths: tuple[int, ...], out_dim: int):
        super().__init__()
        layers, c_in = [], 3 + 2  # RGB + (y, x) coordinates
        for c in widths:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(_groups(c), c), nn.GELU()]
            c_in = c
        self.features = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, out_dim, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        ys = torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, W, device=x.device, dtype=x.dtype)
        coords = torch.stack(torch.meshgrid(ys, xs, indexing="ij"))  # (2, H, W)
        x = torch.cat([x * 2.0 - 1.0, coords.expand(B, -1, -1, -1)], dim=1)  # (B, 5, H, W)
        return self.proj(self.features(x))


class PixelEncoder(nn.Module):
    """One CameraEncoder per camera of the mosaic; their grids side by side, tokens row-major."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cameras = len(cfg.cameras)
        self.encoders = nn.ModuleList(CameraEncoder(cfg.pixel_widths, cfg.video_dim) for _ in cfg.cameras)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """pixels (B, 3, H, n*W) -> (B, gh*gw, Dv), in patchify's token order (row-major)."""
        views = pixels.chunk(self.cameras, dim=-1)  # n x (B, 3, H, W)
        grid = torch.cat([enc(v) for enc, v in zip(self.encoders, views)], dim=-1)  # (B, Dv, gh, gw)
        return grid.flatten(2).transpose(1, 2)  # (B, gh*gw, Dv)
