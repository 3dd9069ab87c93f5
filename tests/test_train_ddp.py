"""DDP: two gloo processes produce the single-process gradient of the same global batch."""

from __future__ import annotations

import pytest

import os
import socket

import numpy as np
import torch
import torch.multiprocessing as mp

from model import data as D
from model import train as T
from model.distributed import Dist, init_distributed, wrap_ddp
from model.rng import seed_everything
from model.schedule import make_optimizer
from model.wam import GeoSemWAM
from model.wam_data import prepare_data, to_torch
from test_data_pipeline import write_synthetic
from test_train_loop import tiny_config

SEED = 0

pytestmark = pytest.mark.slow  # minutes of multi-process or trained-checkpoint work


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _setup(cfg, path, dist):
    """What T.run does before its loop: data, seeded network, optimizer, sampler, per-rank noise seed."""
    data = prepare_data(cfg, [path], None, dist, progress=False)[0]
    seed_everything(SEED)
    wam = GeoSemWAM(cfg.model)
    opt = make_optimizer(wam, cfg.train)
    sampler = D.EpochSampler(data.store.frames_of(data.train_eps), 8, SEED, dist.rank, dist.world)
    return data, wam, opt, sampler


def _worker(rank, world, port, cfg, path, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist = init_distributed("cpu")
    data, wam, opt, sampler = _setup(cfg, path, dist)
    model = wrap_ddp(wam, dist, "cpu")
    torch.manual_seed(SEED * 1000 + 1 + rank)  # as T.run seeds each rank's noise
    T.forward_backward(model, opt, to_torch(data.batch(sampler.next()), "cpu"), dist)
    if rank == 0:
        torch.save({n: p.grad for n, p in wam.named_parameters() if p.grad is not None}, out)
    torch.distributed.destroy_process_group()


def test_two_gloo_processes_match_the_single_process_gradient(tmp_path):
    torch.set_num_threads(1)
    path = write_synthetic(tmp_path / "d.hdf5", episodes=5)
    cfg = tiny_config(path, ae_steps=0)
    out = tmp_path / "ddp_grads.pt"
    mp.start_processes(_worker, args=(2, _free_port(), cfg, path, out), nprocs=2, join=True, start_method="spawn")
    ddp = torch.load(out)

    # One process, the same global batch, each half with the noise stream of the rank that owns it
    data, wam, opt, sampler = _setup(cfg, path, Dist())
    starts = sampler.next_global()
    halves = {}
    for r in range(2):
        torch.manual_seed(SEED * 1000 + 1 + r)
        wam.zero_grad()
        wam(to_torch(data.batch(starts[r::2]), "cpu"))["loss"].backward()
        halves[r] = {n: p.grad.clone() for n, p in wam.named_parameters() if p.grad is not None}
    single = {n: (halves[0][n] + halves[1][n]) / 2 for n in halves[0]}

    assert ddp.keys() == single.keys() and len(single) > 20
    for n in single:
        torch.testing.assert_close(ddp[n], single[n], rtol=1e-4, atol=1e-6, msg=n)
    # and it is really the average: rank 0's own half differs from it
    assert any(not torch.allclose(halves[0][n], single[n], atol=1e-6) for n in single)
    assert np.array_equal(np.sort(starts), np.sort(np.concatenate([starts[0::2], starts[1::2]])))
