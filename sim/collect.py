"""Collecting expert demonstrations into a dataset file, optionally over worker processes.

Episode i of a collection uses seed `episode_seed(base_seed, i, "train")`. Episodes are consumed
in index order whatever the number of workers, and the first N successful ones are kept, so the
same command gives bit-identical data. Failed expert episodes are discarded and counted.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from geosem_common.schema import CAMERAS
from sim import scene as S
from sim.recording import DatasetWriter, EpisodeRecord, record_episode
from sim.seeds import episode_seed
from sim.tasks import TASKS, VARIANTS


@dataclass
class CollectConfig:
    task: str
    episodes: int
    out: Path
    variant: str = "base"
    workers: int = 1
    seed: int = 0
    resolution: int = 96
    mode: str = "w"  # "w": new file (replaces at the end), "a": append to an existing one
    max_attempts: int | None = None  # default: 2 * episodes + 10

    def __post_init__(self):
        self.out = Path(self.out)
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; expected one of {sorted(TASKS)}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {list(VARIANTS)}")
        if self.episodes <= 0:
            raise ValueError(f"episodes ({self.episodes}) must be positive")
        if self.workers <= 0:
            raise ValueError(f"workers ({self.workers}) must be positive")
        if not S.MIN_RESOLUTION <= self.resolution <= S.MAX_RESOLUTION:
            raise ValueError(f"resolution ({self.resolution}) must be between {S.MIN_RESOLUTION} and "
                             f"{S.MAX_RESOLUTION} pixels")
        if self.mode not in ("w", "a"):
            raise ValueError(f"mode must be 'w' or 'a', got {self.mode!r}")
        if self.max_attempts is None:
            self.max_attempts = 2 * self.episodes + 10


@dataclass
class CollectSummary:
    path: Path
    kept: int
    failed: int
    steps: int
    seconds: float

    @property
    def episodes_per_s(self) -> float:
        return (self.kept + self.failed) / max(self.seconds, 1e-9)

    @property
    def frames_per_s(self) -> float:
        return self.steps / max(self.seconds, 1e-9)


# --- worker side ---------------------------------------------------------------------------------
_ENV = None


def _init_worker(task: str, variant: str, resolution: int) -> None:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim.env import make_env

    global _ENV
    _ENV = make_env(task, variant, resolution)


def _run_episode(index: int, base_seed: int) -> EpisodeRecord:
    return record_episode(_ENV, episode_seed(base_seed, index, "train"), index, base_seed)


# --- main side -----------------------------------------------------------------------------------
def _records(cfg: CollectConfig, start: int):
    """Yield (index, record) in index order from `start`, running ahead by a few episodes."""
    if cfg.workers == 1:
        _init_worker(cfg.task, cfg.variant, cfg.resolution)
        try:
            index = start
            while True:
                yield index, _run_episode(index, cfg.seed)
                index += 1
        finally:
            _ENV.close()
        return
    import multiprocessing as mp

    pool = ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                               initargs=(cfg.task, cfg.variant, cfg.resolution))
    pending = {}
    next_submit = start
    try:
        index = start
        while True:
            while len(pending) < 2 * cfg.workers:
                pending[next_submit] = pool.submit(_run_episode, next_submit, cfg.seed)
                next_submit += 1
            try:
                rec = pending.pop(index).result()
            except BrokenProcessPool:
                raise RuntimeError("a collection worker process died; nothing was written") from None
            yield index, rec
            index += 1
    finally:
        for f in pending.values():
            f.cancel()
        pool.shutdown(wait=False, cancel_futures=True)


def collect(cfg: CollectConfig, progress: Callable[[int, int], None] | None = None) -> CollectSummary:
    """Collect cfg.episodes successful expert episodes into cfg.out.

    progress(kept, failed) is called after every episode (the CLI draws its bar with it).
    """
    t0 = time.perf_counter()
    kept = failed = steps = 0
    with DatasetWriter(cfg.out, cfg.resolution, CAMERAS, mode=cfg.mode) as writer:
        done_before = writer.existing_indices(cfg.task, cfg.variant, cfg.seed)
        start = max(done_before) + 1 if done_before else 0
        records = _records(cfg, start)
        try:
            for index, rec in records:
                if rec.success:
                    writer.add(rec)
                    kept += 1
                    steps += rec.num_samples
                else:
                    failed += 1
                if progress is not None:
                    progress(kept, failed)
                if kept >= cfg.episodes:
                    break
                if kept + failed >= cfg.max_attempts:
                    raise RuntimeError(
                        f"the expert succeeded in only {kept} of {kept + failed} episodes of "
                        f"{cfg.task}/{cfg.variant}; stopping before {cfg.episodes} were collected")
        finally:
            records.close()
        path = writer.close()
    return CollectSummary(path, kept, failed, steps, time.perf_counter() - t0)
