"""DDP: two gloo processes produce the single-process gradient of the same global batch."""

from __future__ import annotations

import pytest

import os
import socket

import numpy as np
import torch
import torch.multiprocessing as mp

from model.training import data as D
from model.training import train as T
from model.training.distributed import Dist, init_distributed, wrap_ddp
from model.training.rng import seed_everything
from model.training.schedule import make_optimizer
from model.network.wam import GeoSemWAM
from model.training.wam_data import prepare_data, to_torch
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
    """One rank of the pair that serves every test here (starting the processes is the slow
    part): the step's gradient, the gradient-conflict workload, the time-limit answers."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist = init_distributed("cpu")
    results = {"grads": _step_gradient(rank, cfg, path, dist), "conflict": _conflict_workload(rank, cfg, path, dist),
               "time_limit": _time_limit_answers(rank, dist)}
    torch.save(results, out / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


@pytest.fixture(scope="module")
def gloo(tmp_path_factory):
    """(config, dataset, {rank: what _worker returned}) of two gloo processes, started once."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ddp")
    path = write_synthetic(out / "d.hdf5", episodes=5)
    cfg = tiny_config(path, ae_steps=0)
    mp.start_processes(_worker, args=(2, _free_port(), cfg, path, out), nprocs=2, join=True, start_method="spawn")
    return cfg, path, {rank: torch.load(out / f"rank{rank}.pt") for rank in range(2)}


def _step_gradient(rank, cfg, path, dist):
    """The gradient of one DDP step from the seeded initialization."""
    data, wam, opt, sampler = _setup(cfg, path, dist)
    model = wrap_ddp(wam, dist, "cpu")
    torch.manual_seed(SEED * 1000 + 1 + rank)  # as T.run seeds each rank's noise
    T.forward_backward(model, opt, to_torch(data.batch(sampler.next()), "cpu"), dist)
    return {n: p.grad for n, p in wam.named_parameters() if p.grad is not None}


def test_two_gloo_processes_match_the_single_process_gradient(gloo):
    cfg, path, ranks = gloo
    ddp = ranks[0]["grads"]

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


# --- the gradient-conflict measurement and PCGrad under DDP (model/training/gradconflict.py)


def _perturb(wam):
    """Every weight moved off its initialization, the same on every rank: at the zero-initialized
    heads no gradient would reach the trunk from act or rgb, and there would be no conflict."""
    g = torch.Generator().manual_seed(123)
    with torch.no_grad():
        for p in wam.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


def _conflict_workload(rank, cfg, path, dist):
    """The gradients and records of one step plain, measured and with PCGrad, from perturbed weights."""
    from model.training.gradconflict import GradConflict

    data, wam, opt, sampler = _setup(cfg, path, dist)
    _perturb(wam)
    model = wrap_ddp(wam, dist, "cpu")
    batch = to_torch(data.batch(sampler.next()), "cpu")
    weights = {k: getattr(cfg.model.loss, k) for k in cfg.model.loss.objectives}
    grads, result = {}, {}
    for name in ("plain", "measured", "pcgrad"):
        torch.manual_seed(SEED * 1000 + 1 + rank)  # the same noise for all three
        conflict = None if name == "plain" else GradConflict(wam, weights, 1, "pcgrad" if name == "pcgrad" else "none",
                                                             SEED, dist)
        # as T.run: the DDP wrapper without surgery, the bare network with it
        o = T.forward_backward(wam if name == "pcgrad" else model, opt, batch, dist, conflict=conflict, step=1)
        result[name] = o.get("grad_conflict")
        grads[name] = {n: p.grad.clone() for n, p in wam.named_parameters() if p.grad is not None}
    return {"grads": grads, "records": result}


def test_pcgrad_and_the_measurement_under_two_gloo_processes_equal_one_process(gloo):
    from model.training.gradconflict import GradConflict, conflict_stats, objective_gradients, pcgrad, surgery_generator

    cfg, path, ranks = gloo
    ddp = ranks[0]["conflict"]

    # One process: each half with its rank's noise, each objective's gradient averaged over the halves
    data, wam, opt, sampler = _setup(cfg, path, Dist())
    _perturb(wam)
    weights = {k: getattr(cfg.model.loss, k) for k in cfg.model.loss.objectives}
    gc = GradConflict(wam, weights, 1, "pcgrad", SEED, Dist())
    starts = sampler.next_global()
    Gs, plain = [], []
    for r in range(2):
        torch.manual_seed(SEED * 1000 + 1 + r)
        wam.zero_grad()
        o = wam(to_torch(data.batch(starts[r::2]), "cpu"))
        G, reached = objective_gradients(o, weights, gc.params, keep_graph=True)
        o["loss"].backward()
        Gs.append(G)
        plain.append({n: p.grad.clone() for n, p in wam.named_parameters() if p.grad is not None})
    G = (Gs[0] + Gs[1]) / 2

    # the measurement leaves the step's gradient as it was, and its cosines are the global batch's
    assert ddp["grads"]["measured"].keys() == ddp["grads"]["plain"].keys()
    assert all(torch.equal(ddp["grads"]["measured"][n], ddp["grads"]["plain"][n]) for n in ddp["grads"]["plain"])
    single = conflict_stats(G[:, gc.trunk_cols], gc.names, gc.block_sizes)
    rec = ddp["records"]["measured"]
    for pair, cos in single["trunk"]["cos"].items():
        if cos is None:
            assert rec["trunk"]["cos"][pair] is None
        else:
            assert abs(rec["trunk"]["cos"][pair] - cos) < 1e-4, pair
    for k, norm in single["trunk"]["norm"].items():
        assert abs(rec["trunk"]["norm"][k] - norm) <= 1e-4 * norm + 1e-9, k
    # the plain gradient is the objectives' sum
    for n, p in wam.named_parameters():
        if n in plain[0]:
            torch.testing.assert_close(ddp["grads"]["plain"][n], (plain[0][n] + plain[1][n]) / 2, rtol=1e-4, atol=1e-6)

    # PCGrad of the averaged gradients, with the order of the same seeded generator
    numel = torch.tensor([p.numel() for p in gc.params])
    shared = (reached.sum(0) >= 2).repeat_interleave(numel)
    expected = G.sum(0)
    expected[shared], count = pcgrad(G[:, shared], surgery_generator(SEED, 1))
    offsets = np.cumsum([0] + numel.tolist())
    names = [n for n, p in wam.named_parameters() if p.requires_grad]
    got = ddp["grads"]["pcgrad"]
    assert set(got) == {n for n, r in zip(names, reached.any(0).tolist()) if r}
    for i, n in enumerate(names):
        if n in got:
            torch.testing.assert_close(got[n].reshape(-1), expected[offsets[i]:offsets[i + 1]], rtol=1e-4, atol=1e-7,
                                       msg=n)
    # and the surgery did something on this batch: some projection happened, the update differs
    assert int(count) == ddp["records"]["pcgrad"]["projections"] > 0
    assert any(not torch.allclose(got[n], ddp["grads"]["plain"][n], atol=1e-7) for n in got)


# --- `geosem train --for-minutes` under DDP (model/training/train.py _out_of_time)


def _time_limit_answers(rank, dist):
    # rank 0's deadline has passed, rank 1's never will: rank 0 decides, at multiples of `every` only
    deadline = 0.0 if rank == 0 else float("inf")
    return [T._out_of_time(deadline, dist, "cpu", step, every=5) for step in (3, 5, 7, 10)]


def test_under_ddp_the_ranks_agree_on_the_time_limit_and_ask_every_log_every_steps(gloo):
    _, _, ranks = gloo
    for rank in range(2):
        assert ranks[rank]["time_limit"] == [False, True, False, True]
