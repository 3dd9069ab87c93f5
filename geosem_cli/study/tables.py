"""The report's tables (markdown lines) and its success figure, each from the stages' outputs.

Table A: the ablation; B: every task x scene cell; E: the training seeds; the failure reasons;
C: the frozen-backbone probes; D: the cost of training and inference.
"""

from __future__ import annotations

import json
import shutil
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from sim.tasks import SCENES

from geosem_cli.study.options import MODEL_VARIANTS, arm_variant
from geosem_cli.study.outputs import PROBE_METRICS, base_success_per_seed, probe_means, probe_rows
from geosem_cli.study.stats import newcombe_diff, successes, wilson_interval

if TYPE_CHECKING:
    from geosem_cli.study.layout import StudyFolder

# which inputs and supervision each model variant has: RGB, geometry, semantic (Table 3's marks)
VARIANT_MARKS = {"plain": ("x", "x", "x"), "rgb": ("v", "x", "x"), "geo": ("v", "v", "x"), "sem": ("v", "x", "v"),
                 "geosem": ("v", "v", "v")}


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def interval(d: float, lo: float, hi: float) -> str:
    """A difference and its interval in points: '+70.0 [+33.5, +87.9]'."""
    return f"{100 * d:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def _base(recs: list[dict]) -> list[dict]:
    return [r for r in recs if r["variant"] == "base"]


def table_a(study: StudyFolder, by_arm: dict[str, list[dict]]) -> tuple[list[str], dict[str, tuple[float, float, float]]]:
    """The ablation rows, and every arm's difference from rgb over all cells (for the reading)."""
    lines = ["## Table A: ablation (average success)", "",
             "| variant | RGB | geometry | semantic | base scenes SR % [95% CI] | all cells SR % [95% CI] | delta vs rgb, all cells [95% CI] |",
             "|---|---|---|---|---|---|---|"]
    ref = by_arm.get("rgb", [])
    diffs = {}
    for v in study.arms():
        marks = " | ".join(VARIANT_MARKS.get(arm_variant(v), ("?",) * 3))
        recs = by_arm.get(v, [])
        if not recs:
            lines.append(f"| {v} | {marks} | not evaluated | | |")
            continue
        kb, nb = successes(_base(recs))
        k, n = successes(recs)
        lo, hi = wilson_interval(kb, nb)
        lo2, hi2 = wilson_interval(k, n)
        delta = ""
        if ref and v != "rgb":
            diffs[v] = newcombe_diff(*successes(ref), k, n)
            delta = interval(*diffs[v])
        lines.append(f"| {v} | {marks} | {pct(kb / max(nb, 1))} [{pct(lo)}, {pct(hi)}] "
                     f"| {pct(k / max(n, 1))} [{pct(lo2)}, {pct(hi2)}] | {delta} |")
    lines.append("")
    if "geosem" in by_arm:
        kb, nb = successes(_base(by_arm["geosem"]))
        met = "met" if nb and kb / nb >= 0.70 else "not met"
        lines += [f"Bar: `{study.options.preset}` geosem averages {pct(kb / max(nb, 1))}% over the base tasks "
                  f"({kb}/{nb} episodes); the target is >= 70%: **{met}**.", ""]
    return lines, diffs


def table_b(study: StudyFolder, by_arm: dict[str, list[dict]]) -> list[str]:
    """Success in every task x scene cell, and geosem - rgb per cell."""
    shown = [v for v in (*MODEL_VARIANTS, *study.arms()[len(study.options.variants):]) if v in by_arm]
    lines = ["## Table B: per task and scene variant (success %, 95% CI)", "",
             "| cell | " + " | ".join(shown) + " | geosem - rgb [95% CI] |", "|---" * (len(shown) + 2) + "|"]
    for t in study.options.tasks:
        for s in SCENES:
            cells, ks = [], {}
            for v in shown:
                k, n = successes([r for r in by_arm[v] if r["task"] == t and r["variant"] == s])
                ks[v] = (k, n)
                lo, hi = wilson_interval(k, n)
                cells.append(f"{pct(k / n)} [{pct(lo)}, {pct(hi)}]" if n else "-")
            diff = ""
            if "rgb" in ks and "geosem" in ks and ks["rgb"][1] and ks["geosem"][1]:
                diff = interval(*newcombe_diff(*ks["rgb"], *ks["geosem"]))
            name = t if s == "base" else f"{t}-{s}"
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {diff} |")
    return lines + [""]


def seed_table(study: StudyFolder, records: list[dict]) -> list[str]:
    """Table E: base-scene success of every training seed, their mean and their spread (sample sd)."""
    per = base_success_per_seed(study, records)
    if not per:
        return []
    seeds = list(study.options.seeds)
    lines = ["## Table E: training seeds (base scenes, success %)", "",
             "| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | sd over seeds |",
             "|---" * (len(seeds) + 3) + "|"]
    for v in study.arms():
        if v not in per:
            continue
        rates = [k / n for k, n in per[v].values()]
        cells = [f"{pct(per[v][s][0] / per[v][s][1])} ({per[v][s][0]}/{per[v][s][1]})" if s in per[v] else "-" for s in seeds]
        sd = f"{100 * statistics.stdev(rates):.1f}" if len(rates) > 1 else "- (one seed)"
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {pct(statistics.mean(rates))} | {sd} |")
    return lines + [""]


def failure_table(study: StudyFolder, by_arm: dict[str, list[dict]]) -> list[str]:
    """How the episodes of every arm ended, over all cells (sim/outcome.py's failure reasons)."""
    if not by_arm:
        return []
    reason = lambda r: r.get("reason") or "unclassified"  # noqa: E731
    reasons = sorted({reason(r) for recs in by_arm.values() for r in recs if not r["success"]})
    lines = ["## Failure reasons (episodes, all cells)", "",
             "| variant | episodes | successes | " + " | ".join(reasons) + " |", "|---" * (len(reasons) + 3) + "|"]
    for v in study.arms():
        recs = by_arm.get(v, [])
        if recs:
            counts = [sum(1 for r in recs if not r["success"] and reason(r) == x) for x in reasons]
            lines.append(f"| {v} | {len(recs)} | {successes(recs)[0]} | " + " | ".join(map(str, counts)) + " |")
    return lines + [""]


def table_c(study: StudyFolder, fig_dir: Path, rel: Callable[[Path], str]) -> tuple[list[str], dict[str, dict], dict | None]:
    """The probes of every checkpoint, the per-arm means over seeds, and the probe figures (copied
    into fig_dir). Also returns the probe rows by checkpoint and the per-pixel-mean depth prior."""
    lines = ["## Table C: representations (frozen-backbone probes, held-out episodes)", ""]
    probe_file = study.out / "probe" / "probe.json"
    if not probe_file.exists():
        return lines + ["Not run yet.", ""], {}, None
    rep = json.loads(probe_file.read_text())
    rows = probe_rows(rep)
    smp = rep.get("samples", {})
    lines += [f"Depth probe and token clustering of every checkpoint on the same frames of "
              f"`{Path(rep.get('dataset', '?')).name}`: probes fit on {smp.get('num_train', '?')} frames and are "
              f"scored on {smp.get('num_heldout', '?')} frames of held-out episodes. AbsRel, RMSE (m) and d<1.25 over "
              "both cameras; AbsRel (third) over the third-person camera only (the wrist camera's near-lens "
              "pixels inflate relative errors). Lower AbsRel/RMSE and higher d<1.25, silhouette and balanced "
              "accuracies are better.", "",
              "| checkpoint | layer | AbsRel | AbsRel (third) | RMSE | d<1.25 | silhouette | kNN bal. acc | linear bal. acc | tokens kept |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    for ck in rep["checkpoints"]:
        for layer, e in ck["layers"].items():
            d, c = e.get("depth", {}), e.get("cluster", {})
            third = d.get("per_camera", {}).get("third", {}).get("abs_rel")
            lines.append(f"| {Path(ck['name']).name} | {layer} | {f(d.get('abs_rel'))} | {f(third)} | {f(d.get('rmse'))} | "
                         f"{f(d.get('delta1'))} | {f(c.get('silhouette'))} | {f(c.get('knn_bal_acc'))} | "
                         f"{f(c.get('linear_bal_acc'))} | {f(c.get('kept_fraction'))} |")
    prior = rep.get("depth_prior")
    if prior:
        third = prior.get("per_camera", {}).get("third", {}).get("abs_rel")
        lines.append(f"| (per-pixel mean depth) | - | {prior['abs_rel']:.3f} | {f(third)} | {prior['rmse']:.3f} | "
                     f"{prior['delta1']:.3f} | | | | |")
    lines.append("")
    lines += probe_seed_table(study, rows)
    for key, fig in rep.get("figures", {}).items():
        src = study.out / "probe" / fig
        if src.exists():
            dst = fig_dir / fig
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
            lines += [f"![{key}]({rel(dst)})", ""]
    return lines, rows, prior


def probe_seed_table(study: StudyFolder, rows: dict[str, dict]) -> list[str]:
    """Every arm's probe metrics at the figure layer: mean and spread (sample sd) over its seeds."""
    lines = []
    for arm, m in probe_means(study, rows).items():
        cells = ["-" if key not in m else f"{m[key][0]:.3f}" + (f" +- {m[key][1]:.3f}" if m[key][2] > 1 else " (one seed)")
                 for _, _, key in PROBE_METRICS]
        lines.append(f"| {arm} | {max(x[2] for x in m.values())} | " + " | ".join(cells) + " |")
    if not lines:
        return []
    head = ["Over training seeds (the figure layer; mean +- sample sd):", "",
            "| arm | seeds | " + " | ".join(m[0] for m in PROBE_METRICS) + " |", "|---" * (len(PROBE_METRICS) + 2) + "|"]
    return head + lines + [""]


def table_d(study: StudyFolder, costs: dict[str, tuple[dict, float | None]]) -> list[str]:
    """Training step time and inference latency of every run, and their ratio to rgb's."""
    lines = ["## Table D: cost", "",
             "Training: median over the run's logged WAM steps (`metrics.jsonl`), measured while nothing else ran. "
             "Inference: median over episodes of the per-episode median latency of one action chunk "
             "(observation in, chunk out; one torch thread per evaluation worker, two workers).", "",
             "| run | WAM step (ms) | vs rgb | samples/s | train wall (min) | inference per chunk (ms) | vs rgb |",
             "|---|---|---|---|---|---|---|"]
    ref_cost = next((costs[run.name] for v, _, run in study.runs() if v == "rgb"), (None, None))
    fmt = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    ratio = lambda x, y: "-" if x is None or not y else f"{x / y:.2f}x"  # noqa: E731
    for _, _, run in study.runs():
        c, lat = costs[run.name]
        lines.append(f"| {run.name} | {fmt(c['step_ms'], '.0f')} | {ratio(c['step_ms'], ref_cost[0] and ref_cost[0]['step_ms'])} "
                     f"| {fmt(c['samples_per_s'], '.1f')} | {fmt(c['wall_s'] and c['wall_s'] / 60, '.1f')} "
                     f"| {fmt(lat, '.1f')} | {ratio(lat, ref_cost[1])} |")
    return lines + [""]


def success_figure(study: StudyFolder, by_arm: dict[str, list[dict]], path: Path) -> bool:
    """Bar chart of success per task (base scenes) and on the perturbed scenes, with Wilson intervals."""
    arms = [v for v in study.arms() if v in by_arm]
    if not arms:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [(t, lambda r, t=t: r["task"] == t and r["variant"] == "base") for t in study.options.tasks]
    groups.append(("b1/b2/d (all tasks)", lambda r: r["variant"] != "base"))
    fig, ax = plt.subplots(figsize=(1.6 * len(groups) + 2, 3.2))
    width = 0.8 / len(arms)
    for j, v in enumerate(arms):
        ps, errs = [], [[], []]
        for _, keep in groups:
            k, n = successes([r for r in by_arm[v] if keep(r)])
            p = k / n if n else 0.0
            lo, hi = wilson_interval(k, n) if n else (0.0, 0.0)
            ps.append(100 * p)
            errs[0].append(100 * max(0.0, p - lo))  # the Wilson bounds can miss p by rounding at k = 0 or n
            errs[1].append(100 * max(0.0, hi - p))
        xs = [i + (j - (len(arms) - 1) / 2) * width for i in range(len(groups))]
        ax.bar(xs, ps, width, yerr=errs, capsize=2, label=v)
    ax.set_xticks(range(len(groups)), [g for g, _ in groups], fontsize=8)
    ax.set_ylabel("success % (95% Wilson CI)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=len(arms))
    ax.set_title("closed-loop success per task", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
