"""Seeded, resumable sampling of training windows (re-exported by model.training.data)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EpochSampler:
    """Seeded shuffling of window starts in epochs; a position (epoch, offset) resumes it exactly.

    Each global batch of `batch_size` starts is drawn from the epoch's permutation; with several
    processes, rank r takes every world-th element of the global batch (DistributedSampler's
    interleaving), so the union over ranks is the single-process batch.
    """

    starts: np.ndarray  # (M,) candidate global frames
    batch_size: int
    seed: int
    rank: int = 0
    world: int = 1
    epoch: int = 0
    offset: int = 0
    _perm: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size ({self.batch_size}) must be >= 1")
        if self.batch_size % self.world:
            raise ValueError(f"batch_size ({self.batch_size}) must be divisible by the world size ({self.world})")
        if len(self.starts) == 0:
            raise ValueError("no training windows: the training split is empty")

    def _permutation(self) -> np.ndarray:
        if self._perm is None:
            self._perm = np.random.default_rng([int(self.seed), int(self.epoch)]).permutation(len(self.starts))
        return self._perm

    def next_global(self) -> np.ndarray:
        """The next global batch of starts (batch_size,), crossing epochs when needed."""
        out = []
        need = self.batch_size
        while need:
            perm = self._permutation()
            take = perm[self.offset : self.offset + need]
            out.append(take)
            need -= len(take)
            self.offset += len(take)
            if self.offset >= len(perm):
                self.epoch, self.offset, self._perm = self.epoch + 1, 0, None
        return self.starts[np.concatenate(out)]

    def next(self) -> np.ndarray:
        """This rank's share of the next global batch (batch_size / world,)."""
        return self.next_global()[self.rank :: self.world]

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "offset": self.offset}

    def load_state_dict(self, d: dict) -> None:
        self.epoch, self.offset, self._perm = int(d["epoch"]), int(d["offset"]), None
