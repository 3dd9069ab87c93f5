"""Collecting expert demonstrations into a dataset file, optionally over worker processes.

Episode i of a collection uses seed `episode_seed(base_seed, i, "train")`. Episodes are consumed
in index order whatever the number of workers, and the first N successful ones are kept, so the
same command gives bit-identical data. Failed expert episodes are discarded and counted.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import pickle
import signal
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from geosem_common.lifetime import raise_if_interrupted, watch_parent
from geosem_common.outputs import DiskFull, free_space, human_bytes
from geosem_common.schema import CAMERAS, DEFAULT_RESOLUTION
from sim.env import check_resolution, make_env
from sim.experts import check_detour
from sim.recording import DatasetWriter, EpisodeRecord, record_episode
from sim.seeds import episode_seed
from sim.tasks import check_scene, check_task, suite_of_task, task_list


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
    detour: float = 0.0  # the expert's approach detour (m; sim/experts.py): 0 the straight approach

    def __post_init__(self):
        self.out = Path(self.out)
        for task in task_list(self.task):
            check_task(task)
        check_scene(self.scene)
        if self.episodes <= 0:
            raise ValueError(f"episodes ({self.episodes}) must be positive")
        if self.workers <= 0:
            raise ValueError(f"workers ({self.workers}) must be positive")
        check_resolution(self.resolution)
        for task in task_list(self.task):
            check_detour(self.detour, task)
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
    per_task: dict[str, tuple[int, int]] = field(default_factory=dict)  # task -> (kept, failed)

    @property
    def episodes_per_s(self) -> float:
        return (self.kept + self.failed) / max(self.seconds, 1e-9)

    @property
    def frames_per_s(self) -> float:
        return self.steps / max(self.seconds, 1e-9)


# --- one episode, in a worker or in this process -------------------------------------------------
_ENV = None


def _init_worker(task: str, scene: str, resolution: int, detour: float = 0.0, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        watch_parent(parent_pid)  # a killed collection must not leave its workers running
        # Ctrl-C reaches the whole process group; the parent alone handles it and ends us.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("MUJOCO_GL", "egl")  # before the environment loads mujoco
    global _ENV
    _ENV = make_env(task, scene, resolution, expert_detour=detour)


def _run_episode(index: int, base_seed: int) -> EpisodeRecord:
    return record_episode(_ENV, episode_seed(base_seed, index, "train"), index, base_seed)


# --- worker processes ----------------------------------------------------------------------------
def _serve(conn, task: str, scene: str, resolution: int, detour: float, base_seed: int, parent_pid: int) -> None:
    """A worker: run each episode index received on `conn` and send back (index, record) or
    (index, exception); None or a closed pipe ends it."""
    try:
        _init_worker(task, scene, resolution, detour, parent_pid)
    except Exception as e:  # noqa: BLE001 - reported by the parent as the collection's error
        conn.send((None, _picklable(e)))
        return
    while True:
        try:
            index = conn.recv()
        except (EOFError, OSError):
            return
        if index is None:
            return
        try:
            result = _run_episode(index, base_seed)
        except Exception as e:  # noqa: BLE001
            result = _picklable(e)
        try:
            conn.send((index, result))
        except OSError:  # the parent closed its end (stopped us, or died): nothing to report to
            return


def _picklable(e: Exception) -> Exception:
    try:
        pickle.dumps(e)
        return e
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(e).__name__}: {e}")


DIED = "a collection worker process died; nothing was written"
POLL_S = 0.25  # how often the waiting parent looks for a lost interrupt (s)


class _Workers:
    """Spawned worker processes, one pipe each, read by the calling thread alone.

    Not a ProcessPoolExecutor: its reader thread, when a worker is stopped halfway through sending
    a result, blocks forever on the half-sent message, and the interpreter waits for that thread at
    exit, so an interrupted collection would never end. Here nothing but the caller reads, and
    stopping closes the pipes.
    """

    def __init__(self, n: int, cfg: "CollectConfig"):
        ctx = mp.get_context("spawn")  # MuJoCo's EGL context does not survive a fork
        self.procs, self.conns, self.queued = [], [], []
        try:
            for _ in range(n):
                conn, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, daemon=True, name="geosem-collect-worker",
                                   args=(child, cfg.task, cfg.scene, cfg.resolution, cfg.detour, cfg.seed, os.getpid()))
                proc.start()
                child.close()
                self.procs.append(proc)
                self.conns.append(conn)
                self.queued.append(0)
        except BaseException:
            self.stop()
            raise

    def submit(self, index: int) -> None:
        """Queue episode `index` on the worker with the fewest queued episodes."""
        w = min(range(len(self.conns)), key=self.queued.__getitem__)
        try:
            self.conns[w].send(index)
        except OSError:  # its process is gone
            raise RuntimeError(DIED) from None
        self.queued[w] += 1

    def receive(self) -> list[tuple[int, EpisodeRecord]]:
        """Block until at least one worker answers; its (index, record) pairs."""
        by_conn = {c: w for w, c in enumerate(self.conns)}
        by_sentinel = {p.sentinel: w for w, p in enumerate(self.procs)}
        out = []
        ready_list = []
        while not ready_list:
            raise_if_interrupted()
            ready_list = mp_connection.wait(list(by_conn) + list(by_sentinel), timeout=POLL_S)
        for ready in ready_list:
            if ready in by_conn:
                w = by_conn[ready]
                try:
                    index, result = ready.recv()
                except (EOFError, OSError):
                    raise RuntimeError(DIED) from None
                if isinstance(result, Exception):
                    raise result
                self.queued[w] -= 1
                out.append((index, result))
            elif not self.conns[by_sentinel[ready]].poll():  # dead, and nothing left to read
                raise RuntimeError(DIED)
        return out

    def stop(self) -> None:
        """End the workers now: the episodes still running are not needed (enough were kept, or
        the collection was interrupted), and waiting for them would keep the command alive."""
        for proc in self.procs:
            if proc.is_alive():
                proc.terminate()
        for proc in self.procs:
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        for conn in self.conns:
            conn.close()


# --- main side -----------------------------------------------------------------------------------
def _records(cfg: CollectConfig, start: int):
    """Yield (index, record) in index order from `start`, running ahead by a few episodes."""
    if cfg.workers == 1:
        _init_worker(cfg.task, cfg.scene, cfg.resolution, cfg.detour)
        try:
            index = start
            while True:
                yield index, _run_episode(index, cfg.seed)
                index += 1
        finally:
            _ENV.close()
        return
    workers = _Workers(cfg.workers, cfg)
    done: dict[int, EpisodeRecord] = {}
    try:
        index = next_submit = start
        while True:
            while next_submit < index + 2 * cfg.workers:
                workers.submit(next_submit)
                next_submit += 1
            while index not in done:
                done.update(workers.receive())
            yield index, done.pop(index)
            index += 1
    finally:
        workers.stop()


def collect(cfg: CollectConfig, progress: Callable[[int, int], None] | None = None) -> CollectSummary:
    """Collect cfg.episodes successful expert episodes into cfg.out (cfg.episodes of each task of a
    task set, such as metaworld/mt10, one task after the other, into the one file).

    progress(kept, failed) is called after every episode (the CLI draws its bar with it), with the
    counts over the whole collection. A full disk raises DiskFull with the space the whole
    collection needs (estimated from the episodes written) and leaves cfg.out as it was; a second
    collection into cfg.out while this one runs is refused with OutputBusy.
    """
    t0 = time.perf_counter()
    tasks = task_list(cfg.task)
    total = {"kept": 0, "failed": 0, "steps": 0}
    per_task: dict[str, tuple[int, int]] = {}
    opened: list[DatasetWriter] = []
    try:
        with DatasetWriter(cfg.out, cfg.resolution, CAMERAS, mode=cfg.mode, suite=suite_of_task(tasks[0])) as writer:
            opened.append(writer)
            for task in tasks:
                per_task[task] = _collect_task(replace(cfg, task=task), writer, total, progress)
            path = writer.close()
    except DiskFull as e:  # the writer has removed its file: what is free now is what the user has
        per_episode = opened[0].bytes_per_episode() if opened else None
        if per_episode is None:
            raise e.replace(free=free_space(cfg.out)) from None
        wanted = cfg.episodes * len(tasks)
        needed = int(opened[0].start_size + per_episode * wanted)
        raise e.replace(needed=needed, free=free_space(cfg.out),
                        what=f"{wanted} episodes of about {human_bytes(per_episode)}") from None
    return CollectSummary(path, total["kept"], total["failed"], total["steps"], time.perf_counter() - t0, per_task)


def _collect_task(cfg: CollectConfig, writer: DatasetWriter, total: dict, progress) -> tuple[int, int]:
    """cfg.episodes successful episodes of the one task cfg.task into `writer`; (kept, failed)."""
    kept = failed = 0
    done_before = writer.existing_indices(cfg.task, cfg.scene, cfg.seed)
    start = max(done_before) + 1 if done_before else 0
    records = _records(cfg, start)
    try:
        for index, rec in records:
            raise_if_interrupted()
            if rec.success:
                writer.add(rec)
                kept += 1
                total["kept"] += 1
                total["steps"] += rec.num_samples
            else:
                failed += 1
                total["failed"] += 1
            if progress is not None:
                progress(total["kept"], total["failed"])
            if kept >= cfg.episodes:
                break
            if kept + failed >= cfg.max_attempts:
                raise RuntimeError(
                    f"the expert succeeded in only {kept} of {kept + failed} episodes of "
                    f"{cfg.task}/{cfg.scene}; stopping before {cfg.episodes} were collected")
    finally:
        records.close()
    return kept, failed
