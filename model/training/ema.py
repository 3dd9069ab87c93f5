"""Exponential moving average of the weights, used for validation and export.

Diffusion and flow policies evaluate EMA weights (diffusion_policy, DiT; the baseline
measured on this setup used 0.999). A warmup of the decay (min(decay, (1 + n) / (10 + n)), the
schedule of timm / diffusers' EMAModel) keeps early averages from being dominated by the
random initialization when runs are short.
"""

from __future__ import annotations

import copy

import torch


class EMA:
    def __init__(self, model: torch.nn.Module, decay: float = 0.999):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay ({decay}) must be in [0, 1)")
        self.decay = decay
        self.updates = 0
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    def current_decay(self) -> float:
        n = self.updates
        return min(self.decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = self.current_decay()
        ema = list(self.model.parameters())
        torch._foreach_lerp_(ema, [p.detach() for p in model.parameters()], 1.0 - d)  # one call, not one per tensor
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "model": self.model.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.decay, self.updates = float(d["decay"]), int(d["updates"])
        self.model.load_state_dict(d["model"])
