"""Image autoencoder: the latent space the world model lives in.

The paper reuses Wan2.2's frozen pretrained video VAE; no weights can be downloaded here, so a
small convolutional autoencoder is trained on the dataset's mosaics as the first training stage
and then frozen. It is deterministic (no KL term): per-channel latent mean/std, measured on data
after its stage, normalize the latents to zero mean and unit variance, which is what the flow
objective (noise eps ~ N(0, I)) assumes, as Wan does with its fixed latent statistics.

    ae = ImageAutoencoder(cfg.autoencoder)
    z = ae.encode(x)                  # (B, 3, H, W) in [0, 1] -> (B, C, H/d, W/d) raw latents
    ae.set_latent_stats(z)            # after the AE stage
    zn = ae.normalize(z)              # what GeoSemWAM sees
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import AutoencoderConfig


class ResBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.conv1 = nn.Conv2d(width, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, x):
        return x + self.conv2(F.silu(self.conv1(F.silu(x))))


class Encoder(nn.Module):
    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        w = cfg.widths
        self.stem = nn.Conv2d(cfg.image_channels, w[0], 3, padding=1)
        ins = (w[0],) + w[:-1]
        self.down = nn.ModuleList(nn.Conv2d(i, o, 3, stride=2, padding=1) for i, o in zip(ins, w))
        self.res = nn.ModuleList(ResBlock(o) for o in w)
        self.out = nn.Conv2d(w[-1], cfg.latent_channels, 1)

    def forward(self, x):
        h = self.stem(x)  # (B, w0, H, W)
        for down, res in zip(self.down, self.res):
            h = res(down(F.silu(h)))  # (B, w_i, H/2^(i+1), W/2^(i+1))
        return self.out(F.silu(h))  # (B, C, H/d, W/d)


class Decoder(nn.Module):
    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        w = cfg.widths[::-1]  # coarse to fine
        outs = w[1:] + (w[-1],)
        self.inp = nn.Conv2d(cfg.latent_channels, w[0], 3, padding=1)
        self.res = nn.ModuleList(ResBlock(i) for i in w)
        self.up = nn.ModuleList(nn.Conv2d(i, o, 3, padding=1) for i, o in zip(w, outs))
        self.out = nn.Conv2d(outs[-1], cfg.image_channels, 3, padding=1)

    def forward(self, z):
        h = self.inp(z)  # (B, w_last, h, w)
        for res, up in zip(self.res, self.up):
            h = res(h)
            h = up(F.interpolate(F.silu(h), scale_factor=2.0, mode="nearest"))  # (B, w', 2h, 2w)
        return torch.sigmoid(self.out(F.silu(h)))  # (B, 3, H, W) in [0, 1]


class ImageAutoencoder(nn.Module):
    def __init__(self, config: AutoencoderConfig):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)
        # Latent statistics: identity until set from data (set_latent_stats).
        self.register_buffer("latent_mean", torch.zeros(config.latent_channels))
        self.register_buffer("latent_std", torch.ones(config.latent_channels))

    @property
    def downsample(self) -> int:
        return self.config.downsample

    def _check(self, x: torch.Tensor):
        d = self.config.downsample
        if x.dim() != 4 or x.shape[1] != self.config.image_channels or x.shape[-1] % d or x.shape[-2] % d:
            raise ValueError(
                f"autoencoder input must be (B, {self.config.image_channels}, H, W) with H, W divisible "
                f"by {d}; got {tuple(x.shape)}"
            )

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> raw latents (B, C, H/d, W/d)."""
        self._check(x)
        return self.encoder(x * 2.0 - 1.0)  # centred input

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Raw latents (B, C, h, w) -> (B, 3, h*d, w*d) in [0, 1]."""
        return self.decoder(z)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))

    def normalize(self, z: torch.Tensor) -> torch.Tensor:
        """Raw latents -> zero-mean unit-variance per channel; channel axis is -3."""
        return (z - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    def denormalize(self, zn: torch.Tensor) -> torch.Tensor:
        return zn * self.latent_std[:, None, None] + self.latent_mean[:, None, None]

    def encode_normalized(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(self.encode(x))

    def decode_normalized(self, zn: torch.Tensor) -> torch.Tensor:
        return self.decode(self.denormalize(zn))

    @torch.no_grad()
    def set_latent_stats(self, z: torch.Tensor) -> None:
        """Set the per-channel mean/std from raw latents (N, C, h, w) of the training frames."""
        if z.dim() != 4 or z.shape[1] != self.config.latent_channels:
            raise ValueError(f"latent stats need (N, {self.config.latent_channels}, h, w), got {tuple(z.shape)}")
        zc = z.transpose(0, 1).reshape(z.shape[1], -1).double()  # (C, N*h*w)
        self.latent_mean.copy_(zc.mean(1).float())
        self.latent_std.copy_(zc.std(1).clamp_min(1e-6).float())

    def reconstruction_loss(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Training loss of the AE stage on a batch of mosaics in [0, 1]: MSE + L1 (L1 keeps
        small objects sharp at this size), each a weighted mean over pixels when `weight`
        (B, 1, H, W) is given. Returns (loss, reconstruction)."""
        rec = self(x)
        if weight is None:
            return F.mse_loss(rec, x) + F.l1_loss(rec, x), rec
        d = rec - x  # (B, 3, H, W); the weight broadcasts over the colour channels
        return ((d.square() + d.abs()) * weight).mean() / weight.mean(), rec


def psnr(a: torch.Tensor, b: torch.Tensor, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio (dB) over the whole batch, images in [0, peak]."""
    mse = F.mse_loss(a.float(), b.float()).item()
    return float("inf") if mse == 0 else 10.0 * math.log10(peak * peak / mse)
