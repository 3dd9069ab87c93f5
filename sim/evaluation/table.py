"""The terminal table of an evaluation: policies x (task, scene) cells, then the average; with
several policies, each one's difference from the first, cell by cell."""

from __future__ import annotations

from collections.abc import Iterable

from sim.evaluation.stats import newcombe_diff
from sim.metaworld_suite import GROUPS

MAX_COLUMNS = 8  # more cells than this, all Meta-World's: the table shows its difficulty groups


def column_name(task: str, scene: str) -> str:
    """Paper-style column names: easy-pick, easy-pick-b1, ... (its Table 4)."""
    return task if scene == "base" else f"{task}-{scene}"


def format_table(summary: dict, tasks: Iterable[str], scenes: Iterable[str], labels: Iterable[str]) -> str:
    """Rows: policies; columns: task x scene then the average. Cells: SR% [95% CI]."""
    labels = list(labels)
    cols = [(t, s) for t in tasks for s in scenes]
    grouped = len(cols) > MAX_COLUMNS and all("groups" in summary.get(label, {}) for label in labels)
    groups = [g for g in GROUPS if any(g in summary[label]["groups"] for label in labels)] if grouped else []
    header = ["policy"] + ([f"{g} ({summary[labels[0]]['groups'].get(g, {}).get('tasks', 0)})" for g in groups]
                           if grouped else [column_name(t, s) for t, s in cols]) + ["average"]

    def cell(stats: dict | None, digits: int = 0) -> str:
        # Whole percents in the cells (50 episodes give steps of 2%), one decimal for the average,
        # as in the paper's table.
        if not stats or not stats["episodes"]:
            return "-"
        lo, hi = stats["ci95"]
        return f"{100 * stats['success_rate']:.{digits}f} [{100 * lo:.0f},{100 * hi:.0f}]"

    def stats_of(label: str) -> list[dict | None]:
        s = summary.get(label, {"cells": {}, "average": None})
        if grouped:  # Meta-World's many tasks by DP3's difficulty groups (per task: eval_info.json)
            return [s["groups"].get(g) for g in groups] + [s["average"]]
        return [s["cells"].get(f"{t}/{sc}") for t, sc in cols] + [s["average"]]

    def diff(a: dict | None, b: dict | None) -> str:
        if not a or not b or not a["episodes"] or not b["episodes"]:
            return "-"
        d, lo, hi = newcombe_diff(a["successes"], a["episodes"], b["successes"], b["episodes"])
        return f"{100 * d:+.0f} [{100 * lo:+.0f},{100 * hi:+.0f}]"

    digits = [1 if grouped else 0] * (len(header) - 2) + [1]
    rows = [[label] + [cell(st, k) for st, k in zip(stats_of(label), digits)] for label in labels]
    first = stats_of(labels[0]) if labels else []
    diffs = [[label] + [diff(a, b) for a, b in zip(first, stats_of(label))] for label in labels[1:]]
    widths = [max(len(r[i]) for r in [header] + rows + diffs) for i in range(len(header))]

    def line(r):
        return "  ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(r, widths)))

    rule = "-" * len(line(header))
    n = max((c["episodes"] for s in summary.values() for c in s["cells"].values()), default=0)
    note = f"success rate % [95% Wilson interval], up to {n} episodes per cell"
    out = [line(header), rule] + [line(r) for r in rows] + [rule, note]
    if diffs:  # the pooled episodes' difference: the average's, when every cell has as many episodes
        out += ["", f"difference from {labels[0]}, in points [95% Newcombe interval]:"]
        out += [line(r) for r in diffs] + [""]
    return "\n".join(out + goal_lines(summary, labels) + failure_lines(summary, labels))


def goal_lines(summary: dict, labels: Iterable[str]) -> list[str]:
    """One line per policy with episodes of several goals (multi-goal): the mean share of its
    goals met per episode, per cell that has them."""
    out = []
    for label in labels:
        cells = summary.get(label, {}).get("cells", {})
        shares = [f"{k} {100 * c['goals_met_share']:.0f}%" for k, c in cells.items() if c.get("goals_met_share") is not None]
        if shares:
            out.append(f"goals met per episode, {label}: " + ", ".join(shares))
    return out


def failure_lines(summary: dict, labels: Iterable[str]) -> list[str]:
    """One line per policy that failed: its failed episodes counted by reason (sim.outcome)."""
    out = []
    for label in labels:
        avg = summary.get(label, {}).get("average") or {}
        reasons = avg.get("reasons") or {}
        if reasons:
            line = f"failed {label}: " + ", ".join(f"{k} {v}" for k, v in reasons.items())
            offset = avg.get("missed_grasp_offset_m_median")
            if offset is not None:
                line += f" (missed grasps closed a median {100 * offset:.1f} cm from the object)"
            out.append(line)
    return out
