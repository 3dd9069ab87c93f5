"""Optimizer and learning-rate schedule of both training stages (Fast-WAM's recipe: AdamW,
betas (0.9, 0.95), weight decay 0.01, linear warmup then cosine)."""

from __future__ import annotations

import math

import torch


def lr_at(step: int, total: int, warmup_frac: float) -> float:
    """Multiplier of the base lr at an optimizer step: linear warmup, then cosine to 0."""
    warmup = max(1, int(round(warmup_frac * total)))
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def split_pathway(model) -> tuple[list, list]:
    """(the model's parameters outside its pixel pathway `pixel_encoder`, those inside it); all
    are outside when the model has none."""
    pathway = getattr(model, "pixel_encoder", None)
    own = {id(p) for p in pathway.parameters()} if pathway is not None else set()
    params = list(model.parameters())
    return [p for p in params if id(p) not in own], [p for p in params if id(p) in own]


def make_optimizer(model, cfg) -> torch.optim.Optimizer:
    """AdamW with weight decay on matrices only (nanoGPT / timm): norms, biases, embeddings of
    size-1 dims are not decayed. cfg: a TrainConfig (lr, betas, weight_decay); with
    cfg.pathway_lr > 0 the model's pixel pathway (`split_pathway`) trains at that lr instead,
    under the same schedule (LambdaLR scales every group's own lr)."""
    rest, pathway = split_pathway(model) if cfg.pathway_lr > 0 else (list(model.parameters()), [])
    groups = []
    for params, lr in ((rest, cfg.lr), (pathway, cfg.pathway_lr)):
        params = [p for p in params if p.requires_grad]
        if params:
            groups += [{"params": [p for p in params if p.ndim >= 2], "weight_decay": cfg.weight_decay, "lr": lr},
                       {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0, "lr": lr}]
    # fused: one kernel over all tensors instead of ~10 per tensor (the per-tensor loop cost a
    # quarter of a tiny step on the CPU, measured in docs/model.md); the same update rule.
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, fused=True)
