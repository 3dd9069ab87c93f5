"""Success statistics of an evaluation: Wilson intervals and the per-cell aggregates."""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from sim.evaluation.episode import EpisodeRecord

# Two-sided 95% normal quantile for the Wilson interval.
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (Wilson 1927; Brown, Cai & DasGupta 2001).

    Preferred over the normal approximation because it stays inside [0, 1] and keeps its
    coverage at 0/n and n/n, which is where good policies and experts sit.
    """
    if n <= 0:
        return (0.0, 1.0)
    if not 0 <= successes <= n:
        raise ValueError(f"successes ({successes}) must lie in [0, n={n}]")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def newcombe_diff(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """p2 - p1 and its 95% interval by Newcombe's hybrid score method (from the Wilson intervals)."""
    p1, p2 = k1 / max(n1, 1), k2 / max(n2, 1)
    l1, u1 = wilson_interval(k1, n1)
    l2, u2 = wilson_interval(k2, n2)
    d = p2 - p1
    lo = d - math.sqrt((p2 - l2) ** 2 + (u1 - p1) ** 2)
    hi = d + math.sqrt((u2 - p2) ** 2 + (p1 - l1) ** 2)
    return d, lo, hi


@dataclass
class Cell:
    n: int = 0
    successes: int = 0
    steps: list = field(default_factory=list)
    latencies: list = field(default_factory=list)
    failures: dict = field(default_factory=dict)
    reasons: dict = field(default_factory=dict)
    missed_offsets: list = field(default_factory=list)  # close_offset_m of the missed grasps
    goal_shares: list = field(default_factory=list)  # goals met / goals, of the episodes with several goals

    def add(self, r: EpisodeRecord) -> None:
        self.n += 1
        self.successes += int(r.success)
        self.steps.append(r.steps)
        if r.latency_ms_median is not None:
            self.latencies.append(r.latency_ms_median)
        kind = r.failure_kind
        if kind is not None:
            self.failures[kind.value] = self.failures.get(kind.value, 0) + 1
        if r.reason is not None:
            self.reasons[r.reason] = self.reasons.get(r.reason, 0) + 1
        if r.reason == "missed grasp" and r.close_offset_m is not None:
            self.missed_offsets.append(r.close_offset_m)
        if r.goals is not None and r.goals > 1 and r.goals_met is not None:
            self.goal_shares.append(r.goals_met / r.goals)

    def as_dict(self) -> dict:
        lo, hi = wilson_interval(self.successes, self.n)
        return {
            "episodes": self.n,
            "successes": self.successes,
            "success_rate": self.successes / self.n if self.n else None,
            "ci95": [lo, hi],
            "mean_steps": float(np.mean(self.steps)) if self.steps else None,
            "latency_ms_median": float(statistics.median(self.latencies)) if self.latencies else None,
            "failures": dict(sorted(self.failures.items())),
            "reasons": dict(sorted(self.reasons.items(), key=lambda kv: (-kv[1], kv[0]))),
            "missed_grasp_offset_m_median": (float(statistics.median(self.missed_offsets))
                                             if self.missed_offsets else None),
            # the mean share of goals met per episode, over the episodes with several goals (multi-goal)
            "goals_met_share": float(np.mean(self.goal_shares)) if self.goal_shares else None,
        }


def summarize(records: Iterable[EpisodeRecord]) -> dict:
    """{policy: {"cells": {"task/scene": stats}, "average": stats}}.

    The average is the mean of the per-cell success rates (the paper's "Average SR"); its
    interval is Wilson's on the pooled episodes, which is exact when every cell has as many
    episodes, as they do in one call.
    """
    from sim import metaworld_suite as MW

    cells: dict[str, dict[str, Cell]] = {}
    pooled: dict[str, Cell] = {}
    grouped: dict[str, dict[str, Cell]] = {}  # Meta-World's tasks also pooled by DP3's difficulty groups
    for r in records:
        cells.setdefault(r.policy, {}).setdefault(f"{r.task}/{r.scene}", Cell()).add(r)
        pooled.setdefault(r.policy, Cell()).add(r)
        if MW.is_metaworld(r.task):
            grouped.setdefault(r.policy, {}).setdefault(MW.group_of(r.task), Cell()).add(r)
    out = {}
    for label, by_cell in cells.items():
        stats = {k: c.as_dict() for k, c in sorted(by_cell.items())}
        avg = pooled[label].as_dict()
        avg["success_rate"] = float(np.mean([s["success_rate"] for s in stats.values()]))
        out[label] = {"cells": stats, "average": avg}
        if label in grouped:
            # each group's rate the mean of its cells' rates (as the average's), its interval
            # Wilson's on its episodes
            of_group = {g: [s["success_rate"] for k, s in stats.items()
                            if MW.is_metaworld(k.rsplit("/", 1)[0]) and MW.group_of(k.rsplit("/", 1)[0]) == g]
                        for g in grouped[label]}
            out[label]["groups"] = {g: {**grouped[label][g].as_dict(), "tasks": len(of_group[g]),
                                        "success_rate": float(np.mean(of_group[g]))}
                                    for g in MW.GROUPS if g in grouped[label]}
    return out
