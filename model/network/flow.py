"""Rectified flow: noise levels, interpolation, targets, loss weights and the Euler sampler.

Convention (paper Eq. 1-2, the reference design): s in [0, 1] is the noise level, s = 0 clean data,
s = 1 pure noise;  x_s = (1 - s) x + s eps,  target v = eps - x,  so dx_s/ds = v and an Euler
step from s to s' < s is x <- x + (s' - s) v.
"""

from __future__ import annotations

import torch


def shift_levels(u: torch.Tensor, shift: float) -> torch.Tensor:
    """Map uniform u in [0, 1] to shifted levels s = shift u / (1 + (shift - 1) u).

    shift > 1 moves mass towards high noise (shift 5 in the reference code, as in SD3 / Wan).
    """
    return shift * u / (1.0 + (shift - 1.0) * u)


def sample_levels(n: int, shift: float, device=None, generator: torch.Generator | None = None) -> torch.Tensor:
    """(n,) noise levels from the shifted-uniform distribution."""
    u = torch.rand(n, device=device, generator=generator)
    return shift_levels(u, shift)


def interpolate(x: torch.Tensor, eps: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """x_s = (1 - s) x + s eps; s is (B,) and broadcasts over the trailing dims of x."""
    s = s.reshape(-1, *([1] * (x.dim() - 1)))
    return (1.0 - s) * x + s * eps


def velocity_target(x: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    return eps - x


def _bell(s: torch.Tensor) -> torch.Tensor:
    t = 1000.0 * s
    return torch.exp(-2.0 * ((t - 500.0) / 1000.0) ** 2)


def bell_weight(s: torch.Tensor, shift: float, grid: int = 1000) -> torch.Tensor:
    """The reference's per-sample loss weight w = exp(-2 ((t - 500) / 1000)^2), t = 1000 s.

    Normalized as the reference's scheduler does (DiffSynth's FlowMatchScheduler training
    weights): minus its minimum over the 1000-level training schedule, scaled to mean 1 there.
    """
    levels = shift_levels(torch.linspace(1.0, 0.0, grid, dtype=torch.float64), shift)
    g = _bell(levels)
    lo, mean = g.min(), (g - g.min()).mean()
    return ((_bell(s.double()) - lo) / mean).to(s.dtype)


def sample_schedule(steps: int, shift: float, device=None, dtype=torch.float32) -> torch.Tensor:
    """(steps + 1,) decreasing levels from 1 to 0: uniform in u, then shifted (reference scheduler)."""
    return shift_levels(torch.linspace(1.0, 0.0, steps + 1, device=device, dtype=dtype), shift)


def euler_sample(velocity, x: torch.Tensor, steps: int, shift: float) -> torch.Tensor:
    """Integrate dx/ds = velocity(x, s) from s = 1 (x = noise) to s = 0.

    velocity(x, s) takes s as a (B,) tensor and returns a tensor shaped like x.
    """
    levels = sample_schedule(steps, shift, device=x.device, dtype=x.dtype)
    for i in range(steps):
        s = levels[i].expand(x.shape[0])
        x = x + (levels[i + 1] - levels[i]) * velocity(x, s)
    return x
