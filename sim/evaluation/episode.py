"""One evaluation episode: the episode loop of `sim.loop`, timed, as the record eval_info.json keeps."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from geosem_common.policy import observation_modalities
from geosem_common.schema import DEFAULT_RESOLUTION
from sim.env import make_env
from sim.evaluation.video import video_frame
from sim.loop import Failure, LoopHooks, run_loop

# eval_info.json (format version 1) names the scene "variant"; the file keeps its key names so
# that older files, and the study report read from them, stay as they are.
_ON_DISK = {"scene": "variant"}
_IN_MEMORY = {v: k for k, v in _ON_DISK.items()}


@dataclass
class EpisodeRecord:
    """Everything eval_info.json keeps about one closed-loop episode."""

    policy: str
    task: str
    scene: str
    index: int
    seed: int
    success: bool
    steps: int
    failure: str | None  # None on success; the failure in one sentence otherwise (starts with its Failure)
    reason: str | None = None  # None on success; what went wrong in the scene (a sim.outcome.Reason)
    # horizontal TCP-to-target distance at the first close command (m); None if it never closed
    close_offset_m: float | None = None
    # goals met at the episode's end and its goals (multi-goal has several); None for a pour, or
    # in files written before they were recorded
    goals_met: int | None = None
    goals: int | None = None
    instruction: str = ""
    inferences: int = 0
    latency_ms_mean: float | None = None  # per policy call, measured around act()
    latency_ms_median: float | None = None
    latency_ms_max: float | None = None
    policy_s: float = 0.0  # wall time inside the policy
    sim_s: float = 0.0  # wall time inside reset/step (physics, IK, rendering)
    wall_s: float = 0.0
    video: str | None = None
    # What the policy was: a checkpoint's content fingerprint, "expert"; None in older files,
    # whose records are known by their label alone.
    fingerprint: str | None = None

    def key(self) -> tuple:
        return (self.fingerprint or self.policy, self.task, self.scene, self.seed)

    @property
    def failure_kind(self) -> Failure | None:
        return Failure.of(self.failure) if self.failure is not None else None

    def to_json(self) -> dict:
        return {_ON_DISK.get(k, k): v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, data: dict) -> EpisodeRecord:
        return cls(**{_IN_MEMORY.get(k, k): v for k, v in data.items()})


class _Frames(LoopHooks):
    """One video frame per observation: the first, then one after every executed action."""

    def __init__(self, frames: list):
        self.frames = frames

    def started(self, obs: dict, actor) -> None:
        self.frames.append(video_frame(obs))

    def stepped(self, step: int, action: np.ndarray, obs: dict) -> None:
        self.frames.append(video_frame(obs))


def run_episode(
    task: str,
    scene: str,
    seed: int,
    policy,
    n_action_steps: int | None = None,
    *,
    env=None,
    resolution: int = DEFAULT_RESOLUTION,
    max_steps: int | None = None,
    frames: list | None = None,
    label: str = "",
    index: int = -1,
) -> EpisodeRecord:
    """Run one closed-loop episode and return its record.

    policy: an object with reset() (or reset(seed=...)) and act(obs) -> (n, ACTION_DIM), or EXPERT
    for the scripted expert of this episode. env: an environment to reuse (made for task/scene when None).
    frames: a list that receives one video frame per observation when given.
    """
    t_start = time.perf_counter()
    if env is None:
        env = make_env(task, scene=scene, resolution=resolution, modalities=observation_modalities(policy))
    result = run_loop(env, seed, policy, n_action_steps, max_steps=max_steps,
                      hooks=_Frames(frames) if frames is not None else None)
    lat_ms = [1e3 * x for x in result.act_s]
    return EpisodeRecord(
        policy=label,
        task=task,
        scene=scene,
        index=index,
        seed=int(seed),
        success=result.success,
        steps=result.steps,
        failure=result.message,
        reason=result.reason.value if result.reason is not None else None,
        close_offset_m=result.close_offset,
        goals_met=result.goals[0] if result.goals is not None else None,
        goals=result.goals[1] if result.goals is not None else None,
        instruction=str(getattr(env, "instruction", "")),
        inferences=len(lat_ms),
        latency_ms_mean=float(np.mean(lat_ms)) if lat_ms else None,
        latency_ms_median=float(np.median(lat_ms)) if lat_ms else None,
        latency_ms_max=float(np.max(lat_ms)) if lat_ms else None,
        policy_s=float(sum(result.act_s)),
        sim_s=float(result.env_s),
        wall_s=float(time.perf_counter() - t_start),
    )
