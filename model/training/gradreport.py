"""A run's gradient-conflict records (model/training/gradconflict.py) read back: medians and the figure.

    records = read_records(run_dir)          # the "grad_conflict" records of metrics.jsonl, by step
    print(format_table(records, run_dir, training_cost(run_dir)))   # medians of each pair, the cost
    conflict_figure(records, path, title)    # cosine curves over training, one line per pair

No torch here, so that `geosem inspect` starts at once; matplotlib is imported inside the figure
function (Agg backend, as model/probe/plots.py).
"""

from __future__ import annotations

import json
import os
import statistics
from pathlib import Path

from geosem_common.lifetime import partial_path
from geosem_common.outputs import disk_writes

RECORD_STAGE = "grad_conflict"


def read_records(run_dir) -> list[dict]:
    """The gradient-conflict records of a run folder's metrics.jsonl, in step order (a line cut
    short by a killed process is skipped). ValueError, in one sentence, for anything else."""
    run = Path(run_dir)
    expected = "expected a run folder written by `geosem train`"
    if not run.exists():
        raise ValueError(f"{run} does not exist; {expected}")
    if not run.is_dir():
        raise ValueError(f"{run} is a file; {expected}")
    metrics = run / "metrics.jsonl"
    if not metrics.is_file() and not (run / "config.json").is_file():
        raise ValueError(f"{run} is not a geosem run folder (it has neither config.json nor metrics.jsonl)")
    records = [r for r in _lines(metrics) if r.get("stage") == RECORD_STAGE and "trunk" in r]
    if not records:
        raise ValueError(f"{run} has no gradient-conflict records in its metrics.jsonl; train with "
                         "--grad-conflict-every N (a variant with two or more objectives) to write them")
    return sorted(records, key=lambda r: r["step"])


def _lines(metrics: Path) -> list[dict]:
    out = []
    for line in metrics.read_text().splitlines() if metrics.is_file() else []:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a killed process
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def training_cost(run_dir) -> dict | None:
    """The measurement's cost over the whole run, from its last summary record ({"measurements",
    "seconds", "fraction"}), or None before the run has finished."""
    summaries = [r for r in _lines(Path(run_dir) / "metrics.jsonl") if r.get("stage") == "summary"]
    if not summaries or "grad_conflict_seconds" not in summaries[-1]:
        return None
    return {k: summaries[-1][f"grad_conflict_{k}"] for k in ("measurements", "seconds", "fraction")}


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def medians(records: list[dict]) -> dict:
    """{"cos": {pair: {"trunk": m, "blocks": [m per block], "negative": share of trunk cos < 0}},
    "norm": {objective: trunk median}}; None where no record has a value."""
    pairs = list(records[-1]["trunk"]["cos"])
    blocks = len(records[-1]["blocks"])
    cos = {}
    for p in pairs:
        trunk = [r["trunk"]["cos"].get(p) for r in records]
        known = [c for c in trunk if c is not None]
        cos[p] = {"trunk": _median(trunk),
                  "blocks": [_median(r["blocks"][b]["cos"].get(p) for r in records if b < len(r["blocks"]))
                             for b in range(blocks)],
                  "negative": sum(c < 0 for c in known) / len(known) if known else None}
    norm = {k: _median(r["trunk"]["norm"].get(k) for r in records) for k in records[-1]["objectives"]}
    return {"cos": cos, "norm": norm}


def phase_medians(records: list[dict], parts: int = 3) -> list[dict]:
    """The measurements split into `parts` consecutive, nearly equal runs (fewer with fewer
    records), early to late: [{"steps": (first, last), **`medians` of that run}]. When in
    training a pair conflicts."""
    n, parts = len(records), min(parts, len(records))
    out, start = [], 0
    for i in range(parts):
        part = records[start: start + n // parts + (i < n % parts)]
        start += len(part)
        out.append({"steps": (part[0]["step"], part[-1]["step"]), **medians(part)})
    return out


def _columns(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths))).rstrip()
            for r in rows]


def _fmt(v, spec: str = "+.3f") -> str:
    return "-" if v is None else format(v, spec)


def format_table(records: list[dict], run_dir, cost: dict | None = None) -> str:
    """The medians over the run's measurements as text: one row per objective pair (whole
    trunk, each block, the share of measurements with a negative trunk cosine), then the norms;
    then the trunk medians in each third of the run (`phase_medians`); then the cost
    (`training_cost`, else the running figure of the last record)."""
    m = medians(records)
    steps = [r["step"] for r in records]
    last = records[-1]
    head = (f"gradient conflict on the video expert of {run_dir}: {len(records)} measurements, steps "
            f"{steps[0]}-{steps[-1]}, surgery {last.get('surgery', 'none')}")
    blocks = len(last["blocks"])
    cols = ["median cos", "trunk"] + [f"block {b}" for b in range(blocks)] + ["cos < 0"]
    rows = [cols]
    for p, c in m["cos"].items():
        rows.append([p, _fmt(c["trunk"])] + [_fmt(v) for v in c["blocks"]]
                    + ["-" if c["negative"] is None else f"{100 * c['negative']:.0f} %"])
    rows.append(["median |g|", "trunk"] + [""] * (blocks + 1))
    for k, v in m["norm"].items():
        rows.append([k, _fmt(v, ".3g")] + [""] * (blocks + 1))
    phases = phase_medians(records)
    by_phase = [["trunk, by phase"] + [f"steps {a}-{b}" for a, b in (ph["steps"] for ph in phases)]]
    by_phase += [[p] + [_fmt(ph["cos"][p]["trunk"]) for ph in phases] for p in m["cos"]]
    by_phase += [[f"|g| {k}"] + [_fmt(ph["norm"][k], ".3g") for ph in phases] for k in m["norm"]]
    lines = [head] + _columns(rows) + [""] + _columns(by_phase)
    if cost is not None:
        lines.append(f"the measurement took {cost['seconds']:.1f} s, {100 * cost['fraction']:.1f} % of the training loop")
    elif last.get("fraction") is not None:
        lines.append(f"by step {last['step']} the measurement had taken {last['total_s']:.1f} s, "
                     f"{100 * last['fraction']:.1f} % of the training loop")
    return "\n".join(lines)


def conflict_figure(records: list[dict], path, title: str) -> Path:
    """Top: the whole trunk's cosine of each objective pair against the step (0 = orthogonal,
    below 0 = conflicting); bottom: each objective's gradient norm (log scale). One PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in records]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True, height_ratios=(3, 2))
    for p in records[-1]["trunk"]["cos"]:
        top.plot(steps, [_nan(r["trunk"]["cos"].get(p)) for r in records], marker=".", label=p)
    top.axhline(0.0, color="0.5", lw=0.8, ls="--")
    top.set_ylabel("cosine of the gradients")
    top.set_ylim(-1.05, 1.05)
    top.legend(fontsize=7, ncol=3)
    for k in records[-1]["objectives"]:
        bottom.plot(steps, [_nan(r["trunk"]["norm"].get(k) or None) for r in records], marker=".", label=k)
    bottom.set_yscale("log")
    bottom.set_ylabel("|lambda_k grad L_k|")
    bottom.set_xlabel("step")
    bottom.legend(fontsize=7, ncol=4)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    tmp = partial_path(path)
    with disk_writes(path, partial=tmp):  # whole or not at all, and a full disk in one sentence
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
    plt.close(fig)
    return path


def _nan(v) -> float:
    return float("nan") if v is None else v
