"""The objectives' gradient conflict (model/training/gradconflict.py): the measurement against analytic
values, PCGrad against its formula, both inside the trainer (the measurement never changes a
weight; training without either is untouched), and `geosem inspect` on the records."""

from __future__ import annotations

import json
import statistics

import pytest
import torch
from typer.testing import CliRunner

from fakes import Ticks
from geosem_cli.main import app
from model.training import checkpoint as ckpt
from model.training import gradconflict as GC
from model.training import train as T
from model.training.distributed import Dist
from test_data_pipeline import write_synthetic
from test_train_loop import tiny_config

torch.set_num_threads(1)


class TwoBlocks(torch.nn.Module):
    """The trainer's layout in miniature: a trunk of two blocks (`blocks.i.video`) that both
    objectives reach, and a head that only act reaches."""

    def __init__(self):
        super().__init__()
        self.blocks = torch.nn.ModuleList()
        for values in ([1.0, -2.0, 0.5], [3.0, 1.0]):
            blk = torch.nn.Module()
            blk.video = torch.nn.Module()
            blk.video.w = torch.nn.Parameter(torch.tensor(values, dtype=torch.float64))
            self.blocks.append(blk)
        self.head = torch.nn.Parameter(torch.tensor([2.0], dtype=torch.float64))


A = [torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64), torch.tensor([0.5, -3.0], dtype=torch.float64)]
C = [torch.tensor([4.0, 1.0, 1.0], dtype=torch.float64), torch.tensor([-1.0, 2.0], dtype=torch.float64)]
WEIGHTS = {"act": 1.0, "rgb": 2.0}


def losses(m: TwoBlocks) -> dict:
    """act = a . w + head^2 / 2 (gradient a on the trunk), rgb = |w - c|^2 / 2 (gradient w - c)."""
    w = [b.video.w for b in m.blocks]
    act = sum((a * x).sum() for a, x in zip(A, w)) + 0.5 * m.head.pow(2).sum()
    rgb = sum(0.5 * (x - c).pow(2).sum() for c, x in zip(C, w))
    return {"act": act, "rgb": rgb, "loss": WEIGHTS["act"] * act + WEIGHTS["rgb"] * rgb}


def analytic(m: TwoBlocks):
    """The per-block gradients of lambda_k L_k on the trunk, by hand."""
    g_act = [WEIGHTS["act"] * a for a in A]
    g_rgb = [WEIGHTS["rgb"] * (b.video.w.detach() - c) for b, c in zip(m.blocks, C)]
    return g_act, g_rgb


def cos(x, y) -> float:
    return float(x @ y / (x.norm() * y.norm()))


def test_the_logged_cosines_and_norms_are_the_analytic_ones(monkeypatch):
    m = TwoBlocks()
    gc = GC.GradConflict(m, WEIGHTS, every=3, surgery="none", seed=0, dist=Dist())
    g_act, g_rgb = analytic(m)
    assert gc.measures(3) and gc.measures(6) and not gc.measures(4)
    monkeypatch.setattr(GC, "time", Ticks(tick=0.25))
    record = gc.backward(losses(m), step=3)
    assert record["objectives"] == ["act", "rgb"] and record["step"] == 3
    # the measurement's seconds: the clock read before the gradients and after the statistics
    assert record["seconds"] == 0.25 and gc.seconds == 0.25
    for b in range(2):
        assert record["blocks"][b]["cos"]["act-rgb"] == pytest.approx(cos(g_act[b], g_rgb[b]), abs=1e-12)
        assert record["blocks"][b]["norm"]["rgb"] == pytest.approx(float(g_rgb[b].norm()), abs=1e-12)
    whole_act, whole_rgb = torch.cat(g_act), torch.cat(g_rgb)
    assert record["trunk"]["cos"]["act-rgb"] == pytest.approx(cos(whole_act, whole_rgb), abs=1e-12)
    assert record["trunk"]["norm"]["act"] == pytest.approx(float(whole_act.norm()), abs=1e-12)
    # the step's gradient is the plain one of the total loss, whatever was measured
    for b in range(2):
        torch.testing.assert_close(m.blocks[b].video.w.grad, g_act[b] + g_rgb[b])
    assert gc.measured == 1
    # an unmeasured step measures nothing
    m.zero_grad()
    assert gc.backward(losses(m), step=4) is None and gc.measured == 1


def test_a_zero_gradient_has_no_cosine():
    G = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0], [1.0, 1.0, 0.0, 0.0]], dtype=torch.float64)
    stats = GC.conflict_stats(G, ("act", "rgb", "geo"), (2, 2))
    assert stats["blocks"][0]["cos"]["act-rgb"] is None  # rgb does not reach block 0
    assert stats["blocks"][0]["cos"]["act-geo"] == pytest.approx(2 ** -0.5)
    assert stats["trunk"]["cos"]["act-rgb"] == 0.0 and stats["blocks"][1]["norm"]["rgb"] == 2.0
    assert GC.pair_names(("act", "rgb", "geo", "sem")) == ["act-rgb", "act-geo", "act-sem", "rgb-geo", "rgb-sem",
                                                         "geo-sem"]


def test_pcgrad_projects_the_trunk_by_the_formula_and_leaves_the_head_alone():
    m = TwoBlocks()
    g_act, g_rgb = (torch.cat(g) for g in analytic(m))
    assert g_act @ g_rgb < 0  # this problem conflicts
    gc = GC.GradConflict(m, WEIGHTS, every=1, surgery="pcgrad", seed=0, dist=Dist())
    record = gc.backward(losses(m), step=1)
    expected = (g_act - (g_act @ g_rgb) / (g_rgb @ g_rgb) * g_rgb) + (g_rgb - (g_rgb @ g_act) / (g_act @ g_act) * g_act)
    got = torch.cat([b.video.w.grad for b in m.blocks])
    torch.testing.assert_close(got, expected)
    # both projected gradients are orthogonal to the other objective's: no conflict is left
    assert record["projections"] == 2 and record["surgery"] == "pcgrad"
    # the head is reached by act alone: its plain gradient (head), not projected
    torch.testing.assert_close(m.head.grad, m.head.detach())
    # the record describes the gradients before the projection
    assert record["trunk"]["cos"]["act-rgb"] == pytest.approx(cos(g_act, g_rgb), abs=1e-12)


def _pcgrad_by_hand(G, orders):
    """Algorithm 1 of Yu et al. (2020) in plain Python, with the given order of the others per row."""
    rows = [list(map(float, r)) for r in G]
    dot = lambda x, y: sum(a * b for a, b in zip(x, y))  # noqa: E731
    total = [0.0] * len(rows[0])
    for i, order in enumerate(orders):
        g = list(rows[i])
        for j in order:
            d = dot(g, rows[j])
            if d < 0:
                g = [a - d / dot(rows[j], rows[j]) * b for a, b in zip(g, rows[j])]
        total = [t + a for t, a in zip(total, g)]
    return torch.tensor(total, dtype=torch.float64)


def test_pcgrad_follows_the_seeded_order_and_is_the_sum_without_conflict():
    G = torch.tensor([[1.0, 0.0, 1.0], [-1.0, 1.0, 0.0], [-0.5, -1.0, 0.2]], dtype=torch.float64)
    results = set()
    for step in range(1, 9):
        gen = GC.surgery_generator(7, step)
        orders = []
        for i in range(3):  # the draws pcgrad makes, from a generator in the same state
            others = [j for j in range(3) if j != i]
            orders.append([others[o] for o in torch.randperm(2, generator=gen).tolist()])
        got, _ = GC.pcgrad(G, GC.surgery_generator(7, step))
        torch.testing.assert_close(got, _pcgrad_by_hand(G, orders))
        results.add(tuple(round(float(x), 12) for x in got))
    assert len(results) > 1  # with three conflicting objectives the order matters, and it is drawn
    same, _ = GC.pcgrad(G, GC.surgery_generator(7, 3))
    assert torch.equal(same, GC.pcgrad(G, GC.surgery_generator(7, 3))[0])
    agree = torch.tensor([[1.0, 2.0], [0.5, 0.1]], dtype=torch.float64)
    got, count = GC.pcgrad(agree, GC.surgery_generator(0, 1))
    assert torch.equal(got, agree[0] + agree[1]) and int(count) == 0


# --- inside the trainer


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("data") / "synth.hdf5", episodes=5, length=14)


def _run(path, data, **train):
    return T.run(path, tiny_config(data, steps=4, ae_steps=2, ckpt_every=4, **train), progress=False)


def _records(run_dir, stage):
    return [r for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines()) if r.get("stage") == stage]


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory):
    """4 steps without and with the measurement on every step, on a clock that moves 0.25 s per
    reading (the trainer's and the measurement's): the measurement's seconds are known exactly."""
    root = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as patch:
        clock = Ticks(tick=0.25)
        patch.setattr(T, "time", clock)
        patch.setattr(GC, "time", clock)
        return {name: (root / name, _run(root / name, data, **kw)) for name, kw in
                (("off", {}), ("measured", {"grad_conflict_every": 1}))}


def _state(run_dir):
    folder = ckpt.last_step_folder(run_dir)
    return ckpt.load(folder).model, ckpt.load_training_state(folder)


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if torch.is_tensor(a):
        return torch.equal(a, b)
    if hasattr(a, "shape"):  # numpy arrays of the RNG state
        return bool((a == b).all())
    return a == b


def test_measuring_every_step_changes_no_weight_no_optimizer_state_and_no_random_draw(runs):
    (off, _), (measured, summary) = runs["off"], runs["measured"]
    ema_a, state_a = _state(off)
    ema_b, state_b = _state(measured)
    assert _equal(ema_a, ema_b)  # the EMA weights the checkpoint holds
    for key in ("model", "optimizer", "ema", "sampler", "rng"):  # the RNG: not one extra draw
        assert _equal(state_a[key], state_b[key]), key
    recs = _records(measured, "grad_conflict")
    assert [r["step"] for r in recs] == [1, 2, 3, 4]
    last = recs[-1]
    assert last["objectives"] == ["act", "rgb", "geo", "sem"] and len(last["blocks"]) == 2
    assert set(last["trunk"]["cos"]) == set(GC.pair_names(last["objectives"]))
    assert all(c is None or -1 <= c <= 1 for r in recs for c in r["trunk"]["cos"].values())
    assert all(last["trunk"]["norm"][k] > 0 for k in last["objectives"])  # all four reach the trunk by step 4
    # each measurement lies between two readings of the clock; the loop's time holds them all
    assert [r["seconds"] for r in recs] == [0.25] * 4 and last["total_s"] == 1.0 and 0 < last["fraction"] < 1
    assert summary.grad_conflict["measurements"] == 4
    final = _records(measured, "summary")[-1]
    assert final["grad_conflict_seconds"] == 1.0
    assert not _records(off, "grad_conflict") and "grad_conflict_seconds" not in _records(off, "summary")[-1]


def test_without_either_option_training_never_reaches_the_gradient_conflict_code(runs, data, tmp_path, monkeypatch):
    off, _ = runs["off"]
    # the options at their defaults: the run "off" is the very run they would give (its config,
    # hence its weights: "again" below shows such a run bit-identical)
    explicit = tiny_config(data, steps=4, ae_steps=2, ckpt_every=4, grad_conflict_every=0, grad_surgery="none")
    assert json.loads((off / "config.json").read_text())["train"] == json.loads(json.dumps(explicit.to_dict()["train"]))

    def reached(*a, **k):
        raise AssertionError("the gradient-conflict code ran")

    for name in ("objective_gradients", "pcgrad", "surgery_generator"):
        monkeypatch.setattr(GC, name, reached)
    monkeypatch.setattr(GC.GradConflict, "__init__", reached)
    with pytest.raises(AssertionError, match="ran"):
        _run(tmp_path / "on", data, grad_conflict_every=1)  # the patches are hit when the option is on
    _run(tmp_path / "again", data)
    assert _equal(_state(off)[0], _state(tmp_path / "again")[0])  # and bit-identical to the run before


def test_a_pcgrad_run_resumes_bit_identically_and_differs_from_plain_training(runs, data, tmp_path):
    full = _run(tmp_path / "pc", data, grad_surgery="pcgrad", grad_conflict_every=2)
    T.run(tmp_path / "cut", tiny_config(data, steps=4, ae_steps=2, ckpt_every=2, grad_surgery="pcgrad",
                                        grad_conflict_every=2), progress=False, stop_after=2)
    T.run(tmp_path / "cut", tiny_config(data, steps=4, ae_steps=2, ckpt_every=2, grad_surgery="pcgrad",
                                        grad_conflict_every=2), resume=True, progress=False)
    assert _equal(_state(tmp_path / "pc")[0], _state(tmp_path / "cut")[0])  # the order is a function of the step
    assert not _equal(_state(tmp_path / "pc")[0], _state(runs["off"][0])[0])
    recs = _records(tmp_path / "pc", "grad_conflict")
    assert [r["step"] for r in recs] == [2, 4] and all(r["surgery"] == "pcgrad" for r in recs)
    assert full.grad_conflict["measurements"] == 2


def test_plain_has_nothing_to_compare(data, tmp_path, capsys):
    T.run(tmp_path / "plain", tiny_config(data, "plain", steps=2, ae_steps=2, ckpt_every=2, grad_conflict_every=1),
          progress=False)
    assert "has one objective (act)" in capsys.readouterr().out
    assert not _records(tmp_path / "plain", "grad_conflict")


# --- `geosem inspect`


def test_inspect_draws_the_curves_and_prints_the_medians(runs, tmp_path):
    measured, _ = runs["measured"]
    figure = tmp_path / "conflict.png"
    result = CliRunner().invoke(app, ["inspect", str(measured), "--out", str(figure)])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert "4 measurements, steps 1-4, surgery none" in lines[0]
    recs = _records(measured, "grad_conflict")
    row = next(line for line in lines if line.startswith("act-sem "))
    values = [r["trunk"]["cos"]["act-sem"] for r in recs if r["trunk"]["cos"]["act-sem"] is not None]
    assert f"{statistics.median(values):+.3f}" == row.split()[1]
    assert len(row.split()) == 1 + 1 + 2 + 2  # pair, trunk, two blocks, "NN %"
    # then by phase: the trunk medians of the measurements of steps 1-2, 3, 4
    at = lines.index(next(line for line in lines if line.startswith("trunk, by phase")))
    assert [c for c in lines[at].split() if "-" in c] == ["1-2", "3-3", "4-4"]
    phase_row = next(line for line in lines[at:] if line.startswith("act-sem "))
    cos = [r["trunk"]["cos"]["act-sem"] for r in recs]
    parts = [[c for c in cs if c is not None] for cs in (cos[:2], cos[2:3], cos[3:])]
    assert phase_row.split()[1:] == [f"{statistics.median(c):+.3f}" if c else "-" for c in parts]
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"wrote {figure}" in lines[-1]
