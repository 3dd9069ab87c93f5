"""The study's statistics: success counts, intervals of differences, and the sample sizes that
would resolve a difference. Pure functions of counts and rates."""

from __future__ import annotations

import math
import statistics

from sim.evaluation.stats import newcombe_diff, wilson_interval  # noqa: F401 (the eval table's, re-exported)

Z95, Z80 = 1.96, 0.8416  # two-sided 95% test, 80% power


def successes(records: list[dict]) -> tuple[int, int]:
    """(successes, episodes) of episode records."""
    return sum(bool(r["success"]) for r in records), len(records)


def median(xs: list[float]) -> float | None:
    """The upper median (an observed value), None for no values."""
    return statistics.median_high(xs) if xs else None


def episodes_needed(p1: float, p2: float) -> int | None:
    """Evaluation episodes per policy for a two-proportion z-test to tell p1 from p2 (95%, 80%
    power); None when they are equal."""
    if p1 == p2:
        return None
    pbar = (p1 + p2) / 2
    root = Z95 * math.sqrt(2 * pbar * (1 - pbar)) + Z80 * math.sqrt(p1 * (1 - p1) + p2 * (1 - p2))
    return math.ceil((root / (p2 - p1)) ** 2)


def seeds_needed(sd1: float, sd2: float, d: float) -> int | None:
    """Training seeds per variant for a difference d of mean success between seeds whose
    success rates spread by sd1 and sd2 (normal approximation; 95%, 80% power)."""
    if d == 0:
        return None
    return max(2, math.ceil((Z95 + Z80) ** 2 * (sd1 ** 2 + sd2 ** 2) / d ** 2))


def mean_sd(xs: list[float]) -> tuple[float, float]:
    """Mean and sample sd (0 for a single value)."""
    return statistics.mean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0
