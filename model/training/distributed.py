"""One process or a torchrun group (DDP: gloo on CPU, nccl on GPU), and the collectives the
trainer needs; every helper is a no-op in a single process."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist
from torch.nn.parallel import DistributedDataParallel as DDP

from model.training.rng import rng_state


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def init_distributed(device: str) -> Dist:
    """torch.distributed from torchrun's env:// variables when WORLD_SIZE > 1, else one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local_rank)  # so that a bare "cuda" means this rank's GPU everywhere
    if not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo", init_method="env://")
    return Dist(tdist.get_rank(), tdist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def barrier(dist: Dist) -> None:
    if dist.enabled:
        tdist.barrier()


def wrap_ddp(module, dist: Dist, device: str):
    if not dist.enabled:
        return module
    ids = [dist.local_rank] if device.startswith("cuda") else None
    return DDP(module, device_ids=ids, find_unused_parameters=True)


def average_gradients(module, dist: Dist) -> None:
    """All-reduce mean of gradients: the AE stage's loss is not the module's forward, so DDP's
    hooks would not fire; this is what DDP does, without the bucketing."""
    if not dist.enabled:
        return
    for p in module.parameters():
        if p.grad is not None:
            tdist.all_reduce(p.grad)
            p.grad.div_(dist.world)


def average_tensor(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    """x averaged over the ranks, in place (x itself in one process)."""
    if dist.enabled:
        tdist.all_reduce(x)
        x.div_(dist.world)
    return x


def all_finite(loss: torch.Tensor, dist: Dist) -> bool:
    ok = torch.isfinite(loss.detach()).float().reshape(1)
    if dist.enabled:
        tdist.all_reduce(ok, op=tdist.ReduceOp.MIN)
    return bool(ok.item() > 0)


def mean_over_ranks(terms: dict, dist: Dist) -> dict:
    if not dist.enabled:
        return terms
    keys = sorted(terms)
    v = torch.tensor([terms[k] for k in keys], dtype=torch.float64)
    tdist.all_reduce(v)
    return {k: float(x) / dist.world for k, x in zip(keys, v)}


def gather_rng(dist: Dist):
    """Every rank's RNG state (rank 0 stores them all so that each rank resumes its own stream)."""
    state = rng_state()
    if not dist.enabled:
        return state
    out = [None] * dist.world
    tdist.all_gather_object(out, state)
    return out
