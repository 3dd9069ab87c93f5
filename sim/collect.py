"""Collecting expert demonstrations into a dataset file, optionally over worker processes.

Episode i of a collection uses seed `episode_seed(base_seed, i, "train")`. Episodes are consumed
in index order whatever the number of workers, and the first N successful ones are kept, so the
same command gives bit-identical data. Failed expert episodes are discarded and counted.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from geosem_common.lifetime import watch_parent
from geosem_common.schema import CAMERAS, DEFAULT_RESOLUTION
from sim.env import check_resolution, make_env
from sim.recording import DatasetWriter, EpisodeRecord, record_episode
from sim.seeds import episode_seed
from sim.tasks import check_scene, check_task


@dataclass
class CollectConfig:
    task: str
    episodes: int
    out: Path
    scene: str = "base"
    workers: int = 1
    seed: int = 0
    resolution: int = DEFAULT_RESOLUTION
    mode: str = "w"  # "w": new file (replaces at the end), "a": append to an existing one
    max_attempts: int | None = None  # default: 2 * episodes + 10

    def __post_init__(self):
        self.out = Path(self.out)
        check_task(self.task)
        check_scene(self.scene)
        if self.episodes <= 0:
            raise ValueError(f"episodes ({self.episodes}) must be positive")
        if self.workers <= 0:
            raise ValueError(f"workers ({self.workers}) must be positive")
        check_resolution(self.resolution)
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


def _init_worker(task: str, scene: str, resolution: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        watch_parent(parent_pid)  # a killed collection must not leave its workers running
        # Ctrl-C reaches the whole process group; the parent alone handles it and ends us.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("MUJOCO_GL", "egl")  # before the environment loads mujoco
    global _ENV
    _ENV = make_env(task, scene, resolution)


def _run_episode(index: int, base_seed: int) -> EpisodeRecord:
    return record_episode(_ENV, episode_seed(base_seed, index, "train"), index, base_seed)


# --- main side -----------------------------------------------------------------------------------
def _records(cfg: CollectConfig, start: int):
    """Yield (index, record) in index order from `start`, running ahead by a few episodes."""
    if cfg.workers == 1:
        _init_worker(cfg.task, cfg.scene, cfg.resolution)
        try:
            index = start
            while True:
                yield index, _run_episode(index, cfg.seed)
                index += 1
        finally:
            _ENV.close()
        return
    pool = ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                               initargs=(cfg.task, cfg.scene, cfg.resolution, os.getpid()))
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
        _stop(pool, pending)


def _stop(pool: ProcessPoolExecutor, pending: dict) -> None:
    """End the workers now: the episodes still running are not needed (enough were kept, or the
    collection was interrupted), and waiting for them would keep an interrupted command alive."""
    for f in pending.values():
        f.cancel()
    # The executor has no public way to stop running tasks before Python 3.14's terminate_workers().
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(5.0)


def collect(cfg: CollectConfig, progress: Callable[[int, int], None] | None = None) -> CollectSummary:
    """Collect cfg.episodes successful expert episodes into cfg.out.

    progress(kept, failed) is called after every episode (the CLI draws its bar with it).
    """
    t0 = time.perf_counter()
    kept = failed = steps = 0
    with DatasetWriter(cfg.out, cfg.resolution, CAMERAS, mode=cfg.mode) as writer:
        done_before = writer.existing_indices(cfg.task, cfg.scene, cfg.seed)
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
                        f"{cfg.task}/{cfg.scene}; stopping before {cfg.episodes} were collected")
        finally:
            records.close()
        path = writer.close()
    return CollectSummary(path, kept, failed, steps, time.perf_counter() - t0)
