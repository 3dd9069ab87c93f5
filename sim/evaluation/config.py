"""What an evaluation runs: tasks x scenes x episodes, the protocol of every episode, and the jobs."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from geosem_common.policy import check_grasp_hold_from
from geosem_common.schema import DEFAULT_RESOLUTION
from sim.env import check_resolution
from sim.seeds import episode_seed
from sim.tasks import check_scene, check_task, task_list


@dataclass
class EvalConfig:
    """What to evaluate: tasks x scenes x episodes, and the protocol of every episode."""

    tasks: tuple[str, ...]
    scenes: tuple[str, ...] = ("base",)
    episodes: int = 50  # per task and scene; the paper's 50 trials per setting
    seed: int = 0  # base seed; episode i uses episode_seed(seed, i, "eval")
    n_action_steps: int | None = None  # executed per replan; None = a third of the chunk
    workers: int = 1
    resolution: int = DEFAULT_RESOLUTION  # camera images, pixels (square); must match the policy's training
    max_steps: int | None = None  # override of the per-task step limit (None = the task's own)
    videos: int = 0  # mp4 of the first N episodes of every (policy, task, scene)
    threads: int | None = None  # torch/OpenMP threads per worker; None = the cores shared among workers
    grasp_hold: float = 0.0  # checkpoints: hold the grasp point within this many m of the TCP (WAMPolicy); 0 = off
    grasp_hold_from: float = 0.0  # with grasp_hold: hold the median of the head's points since this many m (WAMPolicy)

    def __post_init__(self):
        self.tasks = tuple(t for name in self.tasks for t in task_list(name))  # a task set: its tasks
        self.scenes = tuple(self.scenes)
        if not self.tasks:
            raise ValueError("at least one task is needed")
        for task in self.tasks:
            check_task(task)
        if not self.scenes:
            raise ValueError("at least one scene is needed")
        for scene in self.scenes:
            check_scene(scene)
        if len(set(self.tasks)) != len(self.tasks) or len(set(self.scenes)) != len(self.scenes):
            raise ValueError(f"tasks {list(self.tasks)} and scenes {list(self.scenes)} must not repeat")
        if self.episodes < 1:
            raise ValueError(f"episodes ({self.episodes}) must be >= 1")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must be >= 1")
        if self.workers < 1:
            raise ValueError(f"workers ({self.workers}) must be >= 1")
        check_resolution(self.resolution)
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps ({self.max_steps}) must be >= 1")
        if self.videos < 0:
            raise ValueError(f"videos ({self.videos}) must be >= 0")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads ({self.threads}) must be >= 1")
        if self.grasp_hold < 0:
            raise ValueError(f"grasp_hold ({self.grasp_hold}) must be >= 0 m")
        check_grasp_hold_from(self.grasp_hold, self.grasp_hold_from)

    def protocol(self) -> dict:
        """The settings two evaluations must share for their episodes to be pooled on resume."""
        return {
            "seed": self.seed,
            "n_action_steps": self.n_action_steps,
            "resolution": self.resolution,
            "max_steps": self.max_steps,
            "grasp_hold": self.grasp_hold,
            "grasp_hold_from": self.grasp_hold_from,
        }

    def hold(self) -> dict:
        """WAMPolicy's keyword arguments of the grasp hold."""
        return {"grasp_hold": self.grasp_hold, "grasp_hold_from": self.grasp_hold_from}


@dataclass(frozen=True)
class EpisodeJob:
    policy: str
    task: str
    scene: str
    index: int
    seed: int
    video: bool = False

    def key(self) -> tuple:
        return (self.policy, self.task, self.scene, self.seed)


def iter_jobs(config: EvalConfig, policies: Iterable[str]) -> Iterator[EpisodeJob]:
    """Every (policy, task, scene, episode), planned as they are needed (a seed costs ~10 us:
    millions of episodes planned up front kept the command silent for a minute); the seed
    depends on the episode index only."""
    labels = list(policies)
    # Index-major order so that an interrupted multi-policy run leaves comparable prefixes.
    for i in range(config.episodes):
        seed = episode_seed(config.seed, i, "eval")
        for task in config.tasks:
            for scene in config.scenes:
                for label in labels:
                    yield EpisodeJob(label, task, scene, i, seed, video=i < config.videos)


def plan_jobs(config: EvalConfig, policies: Iterable[str]) -> list[EpisodeJob]:
    return list(iter_jobs(config, policies))


def count_jobs(config: EvalConfig, policies: Iterable[str]) -> int:
    return config.episodes * len(config.tasks) * len(config.scenes) * len(list(policies))


def is_planned(config: EvalConfig, task: str, scene: str, index: int, seed: int) -> bool:
    """Whether an episode (of any policy) is one that `config` plans."""
    return (task in config.tasks and scene in config.scenes and 0 <= index < config.episodes
            and seed == episode_seed(config.seed, index, "eval"))
