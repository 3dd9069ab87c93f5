"""Small building blocks shared by the experts: norms, timestep features, RoPE, patchify.

Shapes: B batch, N tokens, D model width, nh heads, hd head width, G timestep groups.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class RMSNorm(nn.Module):
    """RMSNorm with a learned scale; Wan applies it to Q and K over the whole attention width."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return F.rms_norm(x, (x.shape[-1],), self.weight, self.eps)


class StateEmbedding(nn.Linear):
    """The robot state's linear embedding; in training, each sample's embedding is replaced by a
    learnt null embedding with probability `dropout` (ours), so that the policy must read where
    the target is from the images rather than continue the trajectory its own pose implies.
    `columns`: the state's entries it reads (None: all). Parameter names stay those of
    nn.Linear; `null` exists only when dropout > 0."""

    def __init__(self, state_dim: int, dim: int, dropout: float = 0.0, columns=None):
        super().__init__(state_dim if columns is None else len(columns), dim)
        self.dropout = dropout
        self.null = nn.Parameter(torch.zeros(dim)) if dropout > 0 else None
        self.register_buffer("columns", None if columns is None else torch.tensor(columns), persistent=False)

    def forward(self, state):
        if self.columns is not None:
            state = state.index_select(-1, self.columns)
        y = super().forward(state)  # (B, D)
        if self.training and self.dropout > 0:
            drop = torch.rand(y.shape[0], 1, device=y.device) < self.dropout  # (B, 1)
            y = torch.where(drop, self.null.to(y.dtype), y)
        return y


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


def film_stage(x: torch.Tensor, film: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """x (B, c, H, W) under the first 2c columns of a FiLM vector (B, >= 2c) as per-channel
    (scale, shift), and the rest of the vector for the next stage; (x, None) without one."""
    if film is None:
        return x, None
    c = x.shape[1]
    scale, shift = film[:, : 2 * c].unflatten(1, (2, c))[..., None, None].unbind(1)
    return modulate(x, shift, scale), film[:, 2 * c:]


def timestep_features(s: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of the noise level: s in [0, 1] is scaled to t = 1000 s as in Wan/DiT.

    (...,) -> (..., dim), cos then sin halves (Wan's sinusoidal_embedding_1d order).
    """
    half = dim // 2
    dtype = s.dtype if s.is_floating_point() else torch.float32
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=dtype, device=s.device) / half)
    args = (1000.0 * s.to(dtype))[..., None] * freqs  # (..., half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))  # Wan's FFN: Linear-GELU(tanh)-Linear


# Masked reductions of the losses -------------------------------------------------------------
def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Per-sample mean of x (B, M) over the True entries of mask (B, M) -> (B,), and validity (B,)."""
    if mask is None:
        return x.mean(1), torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    m = mask.to(x.dtype)
    n = m.sum(1)
    return (x * m).sum(1) / n.clamp_min(1.0), n > 0


def batch_mean(per_sample: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    w = valid.to(per_sample.dtype) if weight is None else weight * valid.to(per_sample.dtype)
    return (per_sample * w).sum() / valid.to(per_sample.dtype).sum().clamp_min(1.0)


# Rotary position embedding ------------------------------------------------------------------
def rope_split(head_dim: int) -> tuple[int, int, int]:
    """Channels of each head given to (time, height, width): Wan's split d - 4(d//6), 2(d//6), 2(d//6)."""
    hw = 2 * (head_dim // 6)
    return head_dim - 2 * hw, hw, hw


def _rope_angles(pos: torch.Tensor, dim: int, theta: float) -> torch.Tensor:
    """(N,) positions -> (N, dim/2) angles."""
    inv = 1.0 / theta ** (torch.arange(0, dim, 2, dtype=torch.float64, device=pos.device) / dim)
    return (pos.double()[:, None] * inv).float()


def rope_3d(positions: torch.Tensor, head_dim: int, theta: float) -> torch.Tensor:
    """(N, 3) integer (t, h, w) positions -> rotation angles (N, head_dim/2)."""
    dt, dh, dw = rope_split(head_dim)
    return torch.cat(
        [
            _rope_angles(positions[:, 0], dt, theta),
            _rope_angles(positions[:, 1], dh, theta),
            _rope_angles(positions[:, 2], dw, theta),
        ],
        dim=-1,
    )  # (N, hd/2)


def rope_1d(positions: torch.Tensor, head_dim: int, theta: float) -> torch.Tensor:
    """(N,) positions -> rotation angles (N, head_dim/2) over all channels of the head."""
    return _rope_angles(positions, head_dim, theta)


def rope_rotations(angles: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Angles (N, hd/2) -> the rotations (N, 1, hd/2, 2) as (cos, sin) pairs, in dtype.

    Real pairs rather than complex numbers so that a compiled graph (inductor generates no code
    for complex operators) and the eager path share one table; `apply_rope` views them as complex
    numbers where that is the faster kernel.
    """
    a = angles.to(dtype)[:, None, :]
    return torch.stack([torch.cos(a), torch.sin(a)], dim=-1)


def apply_rope(x: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (2i, 2i+1) by the angles of `rot` (Wan's rope_apply).

    x (B, N, nh, hd) contiguous in the last dim; rot (N, 1, hd/2, 2) from `rope_rotations`.
    Eager: one complex multiplication (one kernel). Under torch.compile: the same rotation in
    real arithmetic, which inductor fuses; the two agree to float rounding (tested).
    """
    if torch.compiler.is_compiling():
        return apply_rope_real(x, rot)
    xc = torch.view_as_complex(x.unflatten(-1, (-1, 2)))  # (B, N, nh, hd/2) complex
    return torch.view_as_real(xc * torch.view_as_complex(rot)).flatten(-2)


def apply_rope_real(x: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """apply_rope in real arithmetic: (x0, x1) -> (x0 cos - x1 sin, x0 sin + x1 cos)."""
    x0, x1 = x.unflatten(-1, (-1, 2)).unbind(-1)  # (B, N, nh, hd/2) each
    c, s = rot.unbind(-1)  # (N, 1, hd/2) each
    return torch.stack([x0 * c - x1 * s, x0 * s + x1 * c], dim=-1).flatten(-2)


# Patchify -----------------------------------------------------------------------------------
def patchify(z: torch.Tensor, p: int) -> torch.Tensor:
    """Latents (B, F, C, h, w) -> tokens (B, F*gh*gw, C*p*p), frame-major then row-major."""
    B, Fr, C, h, w = z.shape
    gh, gw = h // p, w // p
    x = z.reshape(B, Fr, C, gh, p, gw, p).permute(0, 1, 3, 5, 2, 4, 6)  # (B, F, gh, gw, C, p, p)
    return x.reshape(B, Fr * gh * gw, C * p * p)


def unpatchify(x: torch.Tensor, frames: int, channels: int, grid: tuple[int, int], p: int) -> torch.Tensor:
    """Tokens (B, F*gh*gw, C*p*p) -> latents (B, F, C, gh*p, gw*p)."""
    B = x.shape[0]
    gh, gw = grid
    z = x.reshape(B, frames, gh, gw, channels, p, p).permute(0, 1, 4, 2, 5, 3, 6)  # (B, F, C, gh, p, gw, p)
    return z.reshape(B, frames, channels, gh * p, gw * p)
