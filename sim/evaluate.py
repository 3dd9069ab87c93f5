"""Closed-loop evaluation: run policies on seeded episodes of the simulated tasks and score them.

The protocol (Fast-WAM's LIBERO protocol, the paper's base model): observe, ask the policy for an
action chunk, execute its first ``n_action_steps`` actions, observe again and replan, until the
task succeeds or its step limit is reached. Success is decided by the simulator. The reference
predicts 32 actions and executes 10, so by default a third of whatever chunk the policy returns is
executed (``default_n_action_steps``).

Episode ``i`` of a call with base seed ``S`` uses ``sim.seeds.episode_seed(S, i, "eval")``: the
evaluation half of the seed range, disjoint from every collection seed, and the same seed for every
policy, so that several checkpoints in one call are compared on identical episodes.

Results go to ``OUT/eval_info.json``, rewritten atomically after every finished episode: one record
per episode and the aggregates. A rerun with the same output folder skips the episodes already
recorded, so an interrupted evaluation continues where it stopped.

Policies are given as picklable factories (``functools.partial(WAMPolicy, path)``, a class, ...)
or the string ``EXPERT`` for the environment's scripted expert. Each worker process (spawn
context) builds every policy once and keeps one environment per (task, variant). This module
never imports ``model``: the CLI builds the factories.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import pickle
import signal
import statistics
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from geosem_common.schema import ACTION_DIM, CAMERAS, STATE_KEYS

EXPERT = "expert"

# Fast-WAM's evaluation code predicts 32 actions and executes 10 before replanning
# (the LIBERO protocol of the reference).
REFERENCE_EXECUTED, REFERENCE_CHUNK = 10, 32

# Two-sided 95% normal quantile for the Wilson interval.
Z95 = 1.959963984540054

EVAL_INFO = "eval_info.json"
EVAL_INFO_VERSION = 1

PolicyFactory = Callable[[], object]


def default_n_action_steps(chunk_len: int) -> int:
    """Actions executed per replan when the user gives none: about a third of the chunk (10/32)."""
    return max(1, round(chunk_len * REFERENCE_EXECUTED / REFERENCE_CHUNK))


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


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass
class EvalConfig:
    """What to evaluate: tasks x variants x episodes, and the protocol of every episode."""

    tasks: tuple[str, ...]
    variants: tuple[str, ...] = ("base",)
    episodes: int = 50  # per task and variant; the paper's 50 trials per setting
    seed: int = 0  # base seed; episode i uses episode_seed(seed, i, "eval")
    n_action_steps: int | None = None  # executed per replan; None = a third of the chunk
    workers: int = 1
    resolution: int = 96  # camera images, pixels (square); must match what the policy was trained on
    max_steps: int | None = None  # override of the per-task step limit (None = the task's own)
    videos: int = 0  # mp4 of the first N episodes of every (policy, task, variant)
    threads: int | None = None  # torch/OpenMP threads per worker; None = the cores shared among workers

    def __post_init__(self):
        from sim.tasks import TASKS, VARIANTS

        self.tasks = tuple(self.tasks)
        self.variants = tuple(self.variants)
        if not self.tasks:
            raise ValueError("at least one task is needed")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; expected some of {sorted(TASKS)}")
        if not self.variants:
            raise ValueError("at least one variant is needed")
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown variant(s) {unknown}; expected some of {list(VARIANTS)}")
        if len(set(self.tasks)) != len(self.tasks) or len(set(self.variants)) != len(self.variants):
            raise ValueError(f"tasks {list(self.tasks)} and variants {list(self.variants)} must not repeat")
        if self.episodes < 1:
            raise ValueError(f"episodes ({self.episodes}) must be >= 1")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must be >= 1")
        if self.workers < 1:
            raise ValueError(f"workers ({self.workers}) must be >= 1")
        if self.resolution < 8:
            raise ValueError(f"resolution ({self.resolution}) must be >= 8 pixels")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps ({self.max_steps}) must be >= 1")
        if self.videos < 0:
            raise ValueError(f"videos ({self.videos}) must be >= 0")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads ({self.threads}) must be >= 1")

    def protocol(self) -> dict:
        """The settings two evaluations must share for their episodes to be pooled on resume."""
        return {
            "seed": self.seed,
            "n_action_steps": self.n_action_steps,
            "resolution": self.resolution,
            "max_steps": self.max_steps,
        }


class EvalResumeError(ValueError):
    """An output folder holds an evaluation made with another protocol; the message says which."""


# --------------------------------------------------------------------------------------------
# One episode


@dataclass
class EpisodeRecord:
    """Everything eval_info.json keeps about one closed-loop episode."""

    policy: str
    task: str
    variant: str
    index: int
    seed: int
    success: bool
    steps: int
    failure: str | None  # None on success; why the episode failed otherwise
    instruction: str = ""
    inferences: int = 0
    latency_ms_mean: float | None = None  # per policy call, measured around act()
    latency_ms_median: float | None = None
    latency_ms_max: float | None = None
    policy_s: float = 0.0  # wall time inside the policy
    sim_s: float = 0.0  # wall time inside reset/step (physics, IK, rendering)
    wall_s: float = 0.0
    video: str | None = None

    def key(self) -> tuple:
        return (self.policy, self.task, self.variant, self.seed)


def is_expert(policy) -> bool:
    return isinstance(policy, str) and policy == EXPERT


def reset_policy(policy, seed: int) -> None:
    """reset() before an episode; a policy whose reset takes a seed gets the episode's, so that a
    stochastic policy (flow-matching noise) replays an episode identically in any worker and order."""
    try:
        params = inspect.signature(policy.reset).parameters
    except (TypeError, ValueError):
        params = {}
    if "seed" in params:
        policy.reset(seed=int(seed))
    else:
        policy.reset()


def actions_to_execute(policy, chunk_len: int, n_action_steps: int | None) -> int:
    """How many actions of a returned chunk to execute before replanning.

    An explicit n_action_steps wins. A policy with its own ``n_action_steps`` (WAMPolicy) already
    cut its chunk to it, so all of it runs; otherwise a third of the chunk (the reference's 10/32).
    """
    if n_action_steps is not None:
        return min(n_action_steps, chunk_len)
    if isinstance(getattr(policy, "n_action_steps", None), int):
        return chunk_len
    return default_n_action_steps(chunk_len)


def divergence_reason(step: int, error: Exception) -> str:
    # sim.env's own message already reads "simulation diverged at step t of seed s"
    text = str(error)
    return text if text.startswith("simulation diverged") else f"simulation diverged at step {step}: {text}"


def _finite_state(obs: dict) -> bool:
    return all(np.all(np.isfinite(np.asarray(obs[k], np.float64))) for k in STATE_KEYS if k in obs)


def _video_frame(obs: dict, scale: int = 3) -> np.ndarray:
    """Both cameras side by side, upscaled for viewing: (scale*H, scale*n_cam*W, 3) uint8 RGB."""
    images = [obs[f"{c}_rgb"] for c in CAMERAS if f"{c}_rgb" in obs]
    frame = np.concatenate(images, axis=1)  # (H, n_cam*W, 3)
    return np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Write RGB frames to an mp4 (MPEG-4 Part 2, which OpenCV's wheels encode without extras)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    tmp = path.with_suffix(".tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an mp4 to {tmp}")
    try:
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    os.replace(tmp, path)
    return path


def run_episode(
    task: str,
    variant: str,
    seed: int,
    policy,
    n_action_steps: int | None = None,
    *,
    env=None,
    resolution: int = 96,
    max_steps: int | None = None,
    frames: list | None = None,
    label: str = "",
    index: int = -1,
) -> EpisodeRecord:
    """Run one closed-loop episode and return its record.

    policy: an object with reset() (or reset(seed=...)) and act(obs) -> (n, ACTION_DIM), or EXPERT
    for the scripted expert of this episode. env: an environment to reuse (made for task/variant when None).
    frames: a list that receives one video frame per observation when given.
    A simulation that diverges, or a policy that returns non-finite actions, ends the episode as
    a failure with the reason in ``failure``; other exceptions propagate.
    """
    from sim.env import SimulationDiverged, make_env

    t_start = time.perf_counter()
    if env is None:
        env = make_env(task, variant=variant, resolution=resolution)
    limit = max_steps if max_steps is not None else int(env.max_steps)
    latencies: list[float] = []
    sim_s = 0.0
    steps = 0
    failure: str | None = None
    success = False

    t0 = time.perf_counter()
    obs = env.reset(seed)
    sim_s += time.perf_counter() - t0
    actor = env.expert() if is_expert(policy) else policy
    reset_policy(actor, seed)
    if frames is not None:
        frames.append(_video_frame(obs))

    done = False
    while not done and steps < limit:
        t0 = time.perf_counter()
        chunk = np.asarray(actor.act(obs), dtype=np.float32)
        latencies.append(time.perf_counter() - t0)
        if chunk.ndim == 1:
            chunk = chunk[None]  # a single action is a chunk of one
        if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != ACTION_DIM:
            raise ValueError(f"policy returned an action chunk of shape {chunk.shape}, expected (n, {ACTION_DIM})")
        if not np.all(np.isfinite(chunk)):
            failure = f"policy returned non-finite actions at step {steps}"
            break
        for action in chunk[: actions_to_execute(actor, len(chunk), n_action_steps)]:
            t0 = time.perf_counter()
            try:
                obs, done, info = env.step(action)
            except SimulationDiverged as e:
                failure = divergence_reason(steps, e)
            sim_s += time.perf_counter() - t0
            if failure is None and not _finite_state(obs):
                failure = f"simulation diverged at step {steps}: non-finite robot state"
            if failure is not None:
                break
            steps += 1
            if frames is not None:
                frames.append(_video_frame(obs))
            if done or steps >= limit:
                break
        if failure is not None:
            break

    if failure is None:
        success = bool(env.success())
        if not success:
            failure = f"step limit ({limit}) reached" if steps >= limit else "episode ended without success"
    lat_ms = [1e3 * x for x in latencies]
    return EpisodeRecord(
        policy=label,
        task=task,
        variant=variant,
        index=index,
        seed=int(seed),
        success=success,
        steps=steps,
        failure=failure,
        instruction=str(getattr(env, "instruction", "")),
        inferences=len(lat_ms),
        latency_ms_mean=float(np.mean(lat_ms)) if lat_ms else None,
        latency_ms_median=float(np.median(lat_ms)) if lat_ms else None,
        latency_ms_max=float(np.max(lat_ms)) if lat_ms else None,
        policy_s=float(sum(latencies)),
        sim_s=float(sim_s),
        wall_s=float(time.perf_counter() - t_start),
    )


# --------------------------------------------------------------------------------------------
# Many episodes: jobs, the per-process runner, the worker pool


@dataclass(frozen=True)
class EpisodeJob:
    policy: str
    task: str
    variant: str
    index: int
    seed: int
    video: bool = False


def plan_jobs(config: EvalConfig, policies: Iterable[str]) -> list[EpisodeJob]:
    """Every (policy, task, variant, episode); the seed depends on the episode index only."""
    from sim.seeds import episode_seed

    labels = list(policies)
    jobs = []
    # Index-major order so that an interrupted multi-policy run leaves comparable prefixes.
    for i in range(config.episodes):
        seed = episode_seed(config.seed, i, "eval")
        for task in config.tasks:
            for variant in config.variants:
                for label in labels:
                    jobs.append(EpisodeJob(label, task, variant, i, seed, video=i < config.videos))
    return jobs


class EpisodeRunner:
    """Runs jobs in one process: builds each policy once, keeps one env per (task, variant)."""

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

    def env(self, task: str, variant: str):
        from sim.env import make_env

        if (task, variant) not in self.envs:
            self.envs[(task, variant)] = make_env(task, variant=variant, resolution=self.config.resolution)
        return self.envs[(task, variant)]

    def run(self, job: EpisodeJob) -> EpisodeRecord:
        frames = [] if (job.video and self.video_dir is not None) else None
        record = run_episode(
            job.task,
            job.variant,
            job.seed,
            self.policy(job.policy),
            self.config.n_action_steps,
            env=self.env(job.task, job.variant),
            max_steps=self.config.max_steps,
            frames=frames,
            label=job.policy,
            index=job.index,
        )
        if frames:
            name = f"{_slug(job.policy)}_{job.task}_{job.variant}_{job.index:03d}.mp4"
            from sim.env import CONTROL_HZ

            hz = float(getattr(self.env(job.task, job.variant), "control_hz", CONTROL_HZ))
            record.video = str(write_video(frames, self.video_dir / name, fps=hz))
        return record


def _slug(label: str) -> str:
    keep = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in label.strip("/"))
    return keep[-60:] or "policy"


_RUNNER: EpisodeRunner | None = None


def _worker_init(blob: bytes, threads: int) -> None:
    # Ctrl-C reaches the whole process group; the parent alone handles it and terminates us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Unpickling the factories may import torch: limit its threads first so that W workers
    # share the cores instead of each spawning one thread per core.
    from sim.policy_server import limit_threads

    limit_threads(threads)
    global _RUNNER
    factories, config, video_dir = pickle.loads(blob)
    _RUNNER = EpisodeRunner(factories, config, video_dir)


def _worker_run(job: EpisodeJob) -> EpisodeRecord:
    assert _RUNNER is not None, "worker used before its initializer ran"
    return _RUNNER.run(job)


# --------------------------------------------------------------------------------------------
# Results: incremental, atomic, resumable


class EvalLog:
    """The records of one output folder, kept on disk in eval_info.json after every change."""

    def __init__(self, out: Path | None, config: EvalConfig, policy_info: dict[str, dict]):
        self.out = Path(out) if out is not None else None
        self.config = config
        self.policy_info = dict(policy_info)
        self.records: dict[tuple, EpisodeRecord] = {}
        if self.out is not None and (self.out / EVAL_INFO).exists():
            self._load()

    @property
    def path(self) -> Path | None:
        return self.out / EVAL_INFO if self.out is not None else None

    def _load(self) -> None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise EvalResumeError(f"{self.path} exists but is not readable JSON ({e}); remove it or use another --out")
        if data.get("version") != EVAL_INFO_VERSION:
            raise EvalResumeError(
                f"{self.path} has format version {data.get('version')}, expected {EVAL_INFO_VERSION}; use another --out"
            )
        old = data.get("protocol", {})
        new = self.config.protocol()
        diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
        if diff:
            what = ", ".join(f"{k}={a} there but {b} now" for k, (a, b) in diff.items())
            raise EvalResumeError(f"{self.out} holds an evaluation with another protocol ({what}); use another --out")
        for label, info in data.get("policies", {}).items():
            self.policy_info.setdefault(label, info)
        for r in data.get("episodes", []):
            rec = EpisodeRecord(**r)
            self.records[rec.key()] = rec

    def done(self, job: EpisodeJob) -> bool:
        return (job.policy, job.task, job.variant, job.seed) in self.records

    def add(self, record: EpisodeRecord) -> None:
        self.records[record.key()] = record
        self.write()

    def write(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        data = {
            "version": EVAL_INFO_VERSION,
            "protocol": self.config.protocol(),
            "config": asdict(self.config),
            "policies": self.policy_info,
            "aggregates": summarize(self.records.values()),
            "episodes": [asdict(r) for r in sorted(self.records.values(), key=_record_order)],
        }
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)  # atomic on POSIX: readers see the old or the new file

    def selected(self, config: EvalConfig, labels: Iterable[str]) -> list[EpisodeRecord]:
        """The records this call asked for (a folder may also hold earlier, wider evaluations)."""
        wanted = {(j.policy, j.task, j.variant, j.seed) for j in plan_jobs(config, labels)}
        return [r for k, r in self.records.items() if k in wanted]


def _record_order(r: EpisodeRecord):
    return (r.policy, r.task, r.variant, r.index)


# --------------------------------------------------------------------------------------------
# Aggregates and the table


@dataclass
class Cell:
    n: int = 0
    successes: int = 0
    steps: list = field(default_factory=list)
    latencies: list = field(default_factory=list)
    failures: dict = field(default_factory=dict)

    def add(self, r: EpisodeRecord) -> None:
        self.n += 1
        self.successes += int(r.success)
        self.steps.append(r.steps)
        if r.latency_ms_median is not None:
            self.latencies.append(r.latency_ms_median)
        if r.failure is not None:
            kind = r.failure.split(" at step")[0].split(" (")[0]
            self.failures[kind] = self.failures.get(kind, 0) + 1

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
        }


def summarize(records: Iterable[EpisodeRecord]) -> dict:
    """{policy: {"cells": {"task/variant": stats}, "average": stats}}.

    The average is the mean of the per-cell success rates (the paper's "Average SR"); its
    interval is Wilson's on the pooled episodes, which is exact when every cell has as many
    episodes, as they do in one call.
    """
    cells: dict[str, dict[str, Cell]] = {}
    pooled: dict[str, Cell] = {}
    for r in records:
        cells.setdefault(r.policy, {}).setdefault(f"{r.task}/{r.variant}", Cell()).add(r)
        pooled.setdefault(r.policy, Cell()).add(r)
    out = {}
    for label, by_cell in cells.items():
        stats = {k: c.as_dict() for k, c in sorted(by_cell.items())}
        avg = pooled[label].as_dict()
        avg["success_rate"] = float(np.mean([s["success_rate"] for s in stats.values()]))
        out[label] = {"cells": stats, "average": avg}
    return out


def column_name(task: str, variant: str) -> str:
    """Paper-style column names: easy-pick, easy-pick-b1, ... (its Table 4)."""
    return task if variant == "base" else f"{task}-{variant}"


def format_table(summary: dict, tasks: Iterable[str], variants: Iterable[str], labels: Iterable[str]) -> str:
    """Rows: policies; columns: task x variant then the average. Cells: SR% [95% CI]."""
    cols = [(t, v) for t in tasks for v in variants]
    header = ["policy"] + [column_name(t, v) for t, v in cols] + ["average"]

    def cell(stats: dict | None, digits: int = 0) -> str:
        # Whole percents in the cells (50 episodes give steps of 2%), one decimal for the average,
        # as in the paper's table.
        if not stats or not stats["episodes"]:
            return "-"
        lo, hi = stats["ci95"]
        return f"{100 * stats['success_rate']:.{digits}f} [{100 * lo:.0f},{100 * hi:.0f}]"

    rows = []
    for label in labels:
        s = summary.get(label, {"cells": {}, "average": None})
        row = [label] + [cell(s["cells"].get(f"{t}/{v}")) for t, v in cols] + [cell(s["average"], 1)]
        rows.append(row)
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

    def line(r):
        return "  ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(r, widths)))

    rule = "-" * len(line(header))
    n = max((c["episodes"] for s in summary.values() for c in s["cells"].values()), default=0)
    note = f"success rate % [95% Wilson interval], up to {n} episodes per cell"
    return "\n".join([line(header), rule] + [line(r) for r in rows] + [rule, note])


# --------------------------------------------------------------------------------------------
# The entry point


@dataclass
class EvalResult:
    records: list[EpisodeRecord]
    summary: dict
    table: str
    path: Path | None
    interrupted: bool = False


def _progress_postfix(tally: dict[str, list[int]]) -> str:
    parts = [f"{_slug(k)[-16:]} {100 * s / n:.0f}% ({s}/{n})" for k, (s, n) in tally.items() if n]
    return "success " + " | ".join(parts) if parts else ""


def evaluate(
    config: EvalConfig,
    policies: dict[str, PolicyFactory | str],
    out: str | Path | None = None,
    *,
    policy_info: dict[str, dict] | None = None,
    progress: bool = True,
    max_new_episodes: int | None = None,
) -> EvalResult:
    """Evaluate every policy on every (task, variant, episode) of config; resume from `out`.

    policies: label -> picklable zero-argument factory, or EXPERT.
    max_new_episodes: stop after this many newly run episodes (a deterministic interruption,
    used by tests and for a quick look); the result is marked interrupted.
    KeyboardInterrupt stops the workers; finished episodes stay in eval_info.json and the result
    comes back marked interrupted.
    """
    from tqdm import tqdm

    out = Path(out) if out is not None else None
    labels = list(policies)
    log = EvalLog(out, config, policy_info or {k: {} for k in labels})
    pending = [j for j in plan_jobs(config, labels) if not log.done(j)]
    jobs = pending if max_new_episodes is None else pending[:max_new_episodes]
    video_dir = out / "videos" if (out is not None and config.videos) else None
    tally = {k: [0, 0] for k in labels}
    for r in log.selected(config, labels):
        tally[r.policy][0] += int(r.success)
        tally[r.policy][1] += 1

    bar = tqdm(total=len(jobs), desc="eval", unit="ep", disable=not progress, dynamic_ncols=True)
    interrupted = len(jobs) < len(pending)

    def finished(record: EpisodeRecord) -> None:
        log.add(record)
        tally[record.policy][0] += int(record.success)
        tally[record.policy][1] += 1
        bar.set_postfix_str(_progress_postfix(tally), refresh=False)
        bar.update(1)

    try:
        if config.workers == 1 or len(jobs) <= 1:
            runner = EpisodeRunner(policies, config, video_dir)
            for job in jobs:
                finished(runner.run(job))
        else:
            _run_pool(jobs, policies, config, video_dir, finished)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        log.write()

    records = log.selected(config, labels)
    summary = summarize(records)
    return EvalResult(
        records=sorted(records, key=_record_order),
        summary=summary,
        table=format_table(summary, config.tasks, config.variants, labels),
        path=log.path,
        interrupted=interrupted,
    )


def _run_pool(jobs, policies, config, video_dir, finished) -> None:
    import multiprocessing as mp

    try:
        blob = pickle.dumps((policies, config, video_dir))
    except (pickle.PicklingError, AttributeError, TypeError) as e:
        raise ValueError(f"a policy factory cannot be sent to worker processes ({e}); use workers=1") from None
    workers = min(config.workers, len(jobs))
    threads = config.threads or max(1, (os.cpu_count() or 1) // workers)
    # spawn, not fork: MuJoCo's EGL context and torch's thread pools do not survive a fork.
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(blob, threads))
    try:
        for record in pool.imap_unordered(_worker_run, jobs):
            finished(record)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
