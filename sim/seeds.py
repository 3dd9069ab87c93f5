"""Episode seeds: derived from a base seed, an episode index and a split, never overlapping.

Collection (split "train") and evaluation (split "eval") draw from disjoint halves of the 31-bit
range, so no evaluation episode can repeat a training episode whatever the base seeds.
"""

from __future__ import annotations

import numpy as np

SPLITS = {"train": 0, "eval": 1}
_HALF = 2**30


def episode_seed(base_seed: int, index: int, split: str = "train") -> int:
    """A 31-bit seed for episode `index`; the same arguments always give the same seed."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    if index < 0:
        raise ValueError(f"episode index must be >= 0, got {index}")
    draw = np.random.SeedSequence([int(base_seed), int(index), 0x9E05]).generate_state(1)[0]
    return int(draw % _HALF) + SPLITS[split] * _HALF


def split_of(seed: int) -> str:
    return "eval" if seed >= _HALF else "train"
