"""Gradient conflict between the objectives: its measurement, and PCGrad (Yu et al. 2020).

All four objectives reach the video expert's blocks (`blocks.i.video.*`, "the trunk"): rgb
through the future tokens, geo and sem through the tapped future tokens, act through the keys
and values of the current frame that the action tokens attend to. The action expert and the
heads are reached by one objective each.

    gc = make_grad_conflict(wam, config.model.loss, config.train, dist)   # None when both are off
    record = gc.backward(out, step)     # the step's gradients into p.grad; a record on measured steps

Measurement (TrainConfig.grad_conflict_every = N > 0): on every N-th step, one extra backward
per objective k (torch.autograd.grad of lambda_k L_k on the trunk, from the step's own forward:
no random number is drawn, no parameter, optimizer or EMA state changes), averaged over DDP
ranks; the record holds each objective's gradient norm and each pair's cosine, over the whole
trunk and per block. Then the step's usual backward of the total loss.

Surgery (TrainConfig.grad_surgery = "pcgrad"): every step, the gradient g_k of lambda_k L_k on
every parameter, averaged over the ranks per objective; on the parameters that two or more
objectives reach, each g_i is projected against every other g_j, in a random order, onto the
normal plane of g_j where they conflict (g_i . g_j < 0), and the projected g_i are summed; the
parameters one objective reaches keep their plain gradient. The order comes from a generator
seeded by (seed, step), the same on every rank and after a resume, never from the training RNG.

Shapes: n objectives, P parameters (flattened) of the set the gradients are taken on.
"""

from __future__ import annotations

import time

import torch

from model.training.distributed import Dist, average_tensor


def pair_names(names) -> list[str]:
    """Every pair of objectives once, in the order of `names`: act-rgb, act-geo, ..., geo-sem."""
    return [f"{a}-{b}" for i, a in enumerate(names) for b in names[i + 1:]]


def objective_gradients(out: dict, weights: dict, params: list, keep_graph: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Each objective's gradient on `params`: (G (n, P) flattened, zero where a parameter is not
    reached; reached (n, len(params)) bool). weights: {objective: lambda}, in row order.

    keep_graph keeps the autograd graph after the last objective (a backward follows)."""
    rows, reached = [], []
    for i, (k, w) in enumerate(weights.items()):
        loss = w * out[k]
        grads = [None] * len(params)
        if loss.requires_grad:
            grads = torch.autograd.grad(loss, params, retain_graph=keep_graph or i < len(weights) - 1,
                                        allow_unused=True)
        reached.append([g is not None for g in grads])
        rows.append(torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1) for g, p in zip(grads, params)]))
    return torch.stack(rows), torch.tensor(reached, dtype=torch.bool)  # (n, P), (n, len(params))


def _table(gram: torch.Tensor, names) -> dict:
    """{"norm": {k: |g_k|}, "cos": {"a-b": cosine}} from a Gram matrix (n, n) of the gradients;
    a cosine with a zero gradient is None (the objective does not reach that block)."""
    g = gram.tolist()
    norm = [max(g[i][i], 0.0) ** 0.5 for i in range(len(names))]
    cos = {}
    for i, a in enumerate(names):
        for j in range(i + 1, len(names)):
            cos[f"{a}-{names[j]}"] = g[i][j] / (norm[i] * norm[j]) if norm[i] > 0 and norm[j] > 0 else None
    return {"norm": dict(zip(names, norm)), "cos": cos}


def conflict_stats(G: torch.Tensor, names, block_sizes) -> dict:
    """Norms and pairwise cosines of the rows of G (n, P), whose columns are the trunk block by
    block (block_sizes sum to P): {"trunk": table, "blocks": [table per block]}."""
    grams = torch.stack([(g @ g.T).double() for g in G.split(list(block_sizes), dim=1)])  # (blocks, n, n)
    return {"trunk": _table(grams.sum(0), names), "blocks": [_table(m, names) for m in grams]}


def pcgrad(G: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """PCGrad of the rows of G (n, P): returns (sum of the projected rows (P,), number of
    projections made). For each i, for each j != i in an order drawn from `generator`:
    if g_i . g_j < 0, g_i -= (g_i . g_j / |g_j|^2) g_j (g_i the running projection, g_j the
    original gradient, as Algorithm 1 of the paper). No host sync: the test is a torch.where."""
    n = G.shape[0]
    sq = (G * G).sum(1)  # (n,) |g_j|^2
    total, count = torch.zeros_like(G[0]), G.new_zeros((), dtype=torch.long)
    for i in range(n):
        g = G[i].clone()
        others = [j for j in range(n) if j != i]
        for o in torch.randperm(n - 1, generator=generator).tolist():
            j = others[o]
            dot = torch.dot(g, G[j])
            conflict = dot < 0  # a zero g_j has dot 0: never projected on
            g = g - torch.where(conflict, dot / sq[j].clamp_min(torch.finfo(G.dtype).tiny), 0.0) * G[j]
            count = count + conflict.long()
        total = total + g
    return total, count


def surgery_generator(seed: int, step: int) -> torch.Generator:
    """The generator of PCGrad's order at `step`: a function of (seed, step) alone."""
    return torch.Generator().manual_seed((seed * 1_000_003 + step) % 2**63)


def _sync(t: torch.Tensor) -> None:
    if t.is_cuda:
        torch.cuda.synchronize(t.device)  # so that the seconds measured are the work's


class GradConflict:
    """The gradient work of one run: the measurement on every `every`-th step, and the surgery.

    wam: the network (not its DDP wrapper), whose `blocks[i].video` are the trunk; weights:
    {objective: lambda} of the objectives that are on, act first (LossWeights.objectives)."""

    def __init__(self, wam, weights: dict, every: int, surgery: str, seed: int, dist: Dist):
        self.weights, self.names = weights, tuple(weights)
        self.every, self.surgery, self.seed, self.dist = every, surgery, seed, dist
        self.params = [p for p in wam.parameters() if p.requires_grad]
        self.numel = torch.tensor([p.numel() for p in self.params])
        blocks = [[p for p in blk.video.parameters() if p.requires_grad] for blk in wam.blocks]
        self.trunk = [p for b in blocks for p in b]
        self.block_sizes = [sum(p.numel() for p in b) for b in blocks]
        # the trunk's columns in a gradient over self.params (the surgery's G)
        offset, start = {}, 0
        for p in self.params:
            offset[id(p)] = start
            start += p.numel()
        self.trunk_cols = torch.cat([torch.arange(offset[id(p)], offset[id(p)] + p.numel()) for p in self.trunk])
        self.seconds, self.measured = 0.0, 0

    def measures(self, step: int) -> bool:
        return self.every > 0 and step % self.every == 0

    def backward(self, out: dict, step: int) -> dict | None:
        """The gradients of step `step` (1-based) into p.grad; the record on measured steps."""
        if self.surgery == "pcgrad":
            return self._pcgrad(out, step)
        record = None
        if self.measures(step):
            _sync(out["loss"])
            t0 = time.perf_counter()
            G, _ = objective_gradients(out, self.weights, self.trunk, keep_graph=True)
            record = self._record(average_tensor(G, self.dist), step, t0)
        out["loss"].backward()
        return record

    def _pcgrad(self, out: dict, step: int) -> dict | None:
        G, reached = objective_gradients(out, self.weights, self.params, keep_graph=False)
        G = average_tensor(G, self.dist)  # (n, P): per objective, so the projection sees the global gradients
        shared = (reached.sum(0) >= 2).repeat_interleave(self.numel).to(G.device)  # (P,) columns two objectives reach
        total = G.sum(0)  # (P,) the plain gradient, kept where one objective (or none) reaches
        projected, count = pcgrad(G[:, shared], surgery_generator(self.seed, step))
        total[shared] = projected
        for p, g, any_reached in zip(self.params, total.split(self.numel.tolist()), reached.any(0).tolist()):
            p.grad = g.view_as(p) if any_reached else None  # unreached: None, as a plain backward leaves it
        record = None
        if self.measures(step):
            _sync(G)
            t0 = time.perf_counter()
            record = self._record(G[:, self.trunk_cols.to(G.device)], step, t0)
            record["projections"] = int(count)
        return record

    def _record(self, G_trunk: torch.Tensor, step: int, t0: float) -> dict:
        stats = conflict_stats(G_trunk, self.names, self.block_sizes)
        seconds = time.perf_counter() - t0
        self.seconds += seconds
        self.measured += 1
        return {"stage": "grad_conflict", "step": step, "objectives": list(self.names), "surgery": self.surgery,
                **stats, "seconds": seconds}


def make_grad_conflict(wam, weights, cfg, dist: Dist) -> GradConflict | None:
    """The run's GradConflict, or None when neither the measurement nor the surgery is on, or
    when the variant has a single objective (plain: nothing to compare; its surgery is refused
    by the config). weights: the model's LossWeights; cfg: the TrainConfig."""
    objectives = {k: getattr(weights, k) for k in weights.objectives}
    if (cfg.grad_conflict_every == 0 and cfg.grad_surgery == "none") or len(objectives) < 2:
        return None
    return GradConflict(wam, objectives, cfg.grad_conflict_every, cfg.grad_surgery, cfg.seed, dist)
