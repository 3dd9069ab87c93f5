"""Many episodes: the runner of one process, and the worker pool.

Each worker process (spawn context) builds every policy once and keeps one environment per
(task, scene).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
from collections.abc import Callable, Iterable
from pathlib import Path

from geosem_common.lifetime import interrupts_deferred, raise_if_interrupted, watch_parent
from geosem_common.policy import EXPERT, RENDERED_MODALITIES, is_expert, observation_modalities
from sim.env import CONTROL_HZ, make_env
from sim.evaluation.config import EpisodeJob, EvalConfig
from sim.evaluation.episode import EpisodeRecord, run_episode
from sim.evaluation.video import write_video
from sim.policy_server import limit_threads


def slug(label: str) -> str:
    """A policy label (often a path) as a short file-name part."""
    keep = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in label.strip("/"))
    return keep[-60:] or "policy"


class EpisodeRunner:
    """Runs jobs in one process: builds each policy once, keeps one env per (task, scene)."""

    def __init__(self, factories: dict, config: EvalConfig, video_dir: Path | None):
        self.factories = factories
        self.config = config
        self.video_dir = video_dir
        self.policies: dict[str, object] = {}
        self.envs: dict[tuple[str, str], object] = {}

    def policy(self, label: str):
        if label not in self.policies:
            factory = self.factories[label]
            self.policies[label] = EXPERT if is_expert(factory) else factory()
        return self.policies[label]

    def env(self, task: str, scene: str, modalities: tuple[str, ...] = RENDERED_MODALITIES):
        """The environment of a cell rendering these modalities (one per cell and modality set)."""
        key = (task, scene, modalities)
        if key not in self.envs:
            self.envs[key] = make_env(task, scene=scene, resolution=self.config.resolution, modalities=modalities)
        return self.envs[key]

    def close(self) -> None:
        """Close the environments (their OpenGL contexts), not left to the interpreter's exit."""
        for env in self.envs.values():
            env.close()
        self.envs.clear()

    def run(self, job: EpisodeJob) -> EpisodeRecord:
        frames = [] if (job.video and self.video_dir is not None) else None
        policy = self.policy(job.policy)
        env = self.env(job.task, job.scene, observation_modalities(policy))
        record = run_episode(
            job.task,
            job.scene,
            job.seed,
            policy,
            self.config.n_action_steps,
            env=env,
            max_steps=self.config.max_steps,
            frames=frames,
            label=job.policy,
            index=job.index,
        )
        if frames:
            name = f"{slug(job.policy)}_{job.task}_{job.scene}_{job.index:03d}.mp4"
            hz = float(getattr(env, "control_hz", CONTROL_HZ))
            record.video = str(write_video(frames, self.video_dir / name, fps=hz))
        return record


_RUNNER: EpisodeRunner | None = None
POLL_S = 0.25  # how often the waiting parent looks for an interrupt (s)


def _worker_init(blob: bytes, threads: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        watch_parent(parent_pid)  # a killed evaluation must not leave its workers running
    # Ctrl-C reaches the whole process group; the parent alone handles it and terminates us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Unpickling the factories may import torch: limit its threads first so that W workers
    # share the cores instead of each spawning one thread per core.
    limit_threads(threads)
    global _RUNNER
    factories, config, video_dir = pickle.loads(blob)
    _RUNNER = EpisodeRunner(factories, config, video_dir)


def _worker_run(job: EpisodeJob) -> EpisodeRecord:
    assert _RUNNER is not None, "worker used before its initializer ran"
    return _RUNNER.run(job)


def run_pool(jobs: Iterable[EpisodeJob], n_jobs: int, policies: dict, config: EvalConfig, video_dir: Path | None,
             finished: Callable[[EpisodeRecord], None]) -> None:
    """Run the n_jobs jobs on min(config.workers, n_jobs) spawned processes; finished(record) as each ends."""
    try:
        blob = pickle.dumps((policies, config, video_dir))
    except (pickle.PicklingError, AttributeError, TypeError) as e:
        raise ValueError(f"a policy factory cannot be sent to worker processes ({e}); use workers=1") from None
    workers = min(config.workers, n_jobs)
    threads = config.threads or max(1, (os.cpu_count() or 1) // workers)
    # spawn, not fork: MuJoCo's EGL context and torch's thread pools do not survive a fork.
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(blob, threads, os.getpid()))
    try:
        with interrupts_deferred():  # Ctrl-C is taken here, between waits, never inside the pool's locks
            results = pool.imap_unordered(_worker_run, jobs)
            while True:
                raise_if_interrupted()
                try:
                    record = results.next(timeout=POLL_S)
                except StopIteration:
                    break
                except mp.TimeoutError:
                    continue
                finished(record)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
