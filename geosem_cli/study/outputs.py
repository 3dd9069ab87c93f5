"""What the stages wrote, read back for the report: the evaluated episodes grouped by run and by
arm, the datasets' sizes, the runs' training cost and the probes' metrics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from geosem_cli.study.stats import mean_sd, median, successes

if TYPE_CHECKING:
    from geosem_cli.study.layout import StudyFolder

# (column name, part of a probe layer's record, metric key), in the order the tables show them
PROBE_METRICS = (("AbsRel", "depth", "abs_rel"), ("d<1.25", "depth", "delta1"),
                 ("kNN bal. acc", "cluster", "knn_bal_acc"), ("silhouette", "cluster", "silhouette"))


def episodes_by_run(study: StudyFolder, records: list[dict]) -> dict[tuple[str, int], list[dict]]:
    """The episodes of every study run, keyed (arm, seed); a policy label names its run by
    path or folder name. Episodes of other policies are left out."""
    runs = {}
    for arm, seed, run in study.runs():
        runs[run.name] = runs[str(run)] = (arm, seed)
    by = {}
    for r in records:
        key = runs.get(r["policy"]) or runs.get(Path(r["policy"]).name)
        if key is not None:
            by.setdefault(key, []).append(r)
    return by


def episodes_by_arm(study: StudyFolder, records: list[dict]) -> dict[str, list[dict]]:
    """Pool the episodes of every seed of an arm."""
    by = {}
    for (arm, _), recs in episodes_by_run(study, records).items():
        by.setdefault(arm, []).extend(recs)
    return by


def base_success_per_seed(study: StudyFolder, records: list[dict]) -> dict[str, dict[int, tuple[int, int]]]:
    """arm -> seed -> (successes, episodes) on the base scenes."""
    by_run = episodes_by_run(study, [r for r in records if r["variant"] == "base"])
    out = {}
    for arm, seed, _ in study.runs():  # in the study's order of arms and seeds
        if (arm, seed) in by_run:
            out.setdefault(arm, {})[seed] = successes(by_run[(arm, seed)])
    return out


def data_counts(path: Path) -> tuple[int, int] | None:
    """(episodes, control steps) of a collected dataset, None when it is missing."""
    if not path.exists():
        return None
    from geosem_common.schema import validate

    info = validate(path)
    return len(info.episodes), sum(info.lengths)


def train_cost(run: Path) -> dict:
    """Median WAM samples/s and step time, and the run's wall time (summed over its sittings: each
    ends with a summary record), from its metrics.jsonl."""
    rates, wall, batch = [], None, None
    cfg = run / "config.json"
    if cfg.exists():
        batch = json.loads(cfg.read_text())["train"]["batch_size"]
    mfile = run / "metrics.jsonl"
    if mfile.exists():
        for line in mfile.read_text().splitlines():
            rec = json.loads(line)
            if rec.get("stage") == "wam" and "samples_per_s" in rec:
                rates.append(rec["samples_per_s"])
            if rec.get("stage") == "summary" and rec.get("wall_s") is not None:
                wall = (wall or 0.0) + rec["wall_s"]
    rate = median(rates)
    step_ms = 1000.0 * batch / rate if rate and batch else None
    return {"samples_per_s": rate, "step_ms": step_ms, "wall_s": wall}


def run_costs(study: StudyFolder, records: list[dict]) -> dict[str, tuple[dict, float | None]]:
    """Run folder name -> (its training cost, the median over its episodes of their median chunk latency)."""
    lat_by_label = {}
    for r in records:
        if r.get("latency_ms_median") is not None:
            lat_by_label.setdefault(Path(r["policy"]).name, []).append(r["latency_ms_median"])
    return {run.name: (train_cost(run), median(lat_by_label.get(run.name, []))) for _, _, run in study.runs()}


def probe_rows(rep: dict) -> dict[str, dict]:
    """Checkpoint folder name -> the figure layer's metrics of its first entry (the layer Figure 3 shows)."""
    out = {}
    for ck in rep["checkpoints"]:
        layer = str(ck.get("figure_layer", next(iter(ck["layers"]))))
        e = ck["layers"].get(layer) or next(iter(ck["layers"].values()))
        out.setdefault(Path(ck["name"]).name, {"layer": layer, **e})
    return out


def probe_means(study: StudyFolder, rows: dict[str, dict]) -> dict[str, dict[str, tuple[float, float, int]]]:
    """arm -> metric -> (mean, sample sd (0 for one), seeds) over the arm's probed checkpoints, at the figure layer."""
    out = {}
    for arm in study.arms():
        got = [rows[run.name] for a, _, run in study.runs() if a == arm and run.name in rows]
        for _, part, key in PROBE_METRICS:
            xs = [r[part][key] for r in got if r.get(part, {}).get(key) is not None]
            if xs:
                out.setdefault(arm, {})[key] = (*mean_sd(xs), len(xs))
    return out
