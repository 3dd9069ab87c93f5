"""The closed loop every episode runs, whoever watches it: evaluation, deployment and recording.

    observe -> act (the whole chunk) -> execute its first actions_to_execute(...) -> observe ...

until the task succeeds or the step limit is reached (the protocol of Fast-WAM's LIBERO
evaluation, the paper's base model). What differs between the callers (video frames, a rerun
recording, pacing at the control rate, the recorded demonstration) is done in `LoopHooks`.

A simulation that diverges, or a policy that returns non-finite actions, ends the episode as a
failure whose kind is a `Failure` and whose message says where; other exceptions propagate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from geosem_common.lifetime import raise_if_interrupted
from geosem_common.policy import actions_to_execute, is_expert, reset_policy
from geosem_common.schema import ACTION_DIM, STATE_KEYS
from sim.env import SimulationDiverged
from sim.outcome import Reason


class Failure(StrEnum):
    """Why an episode failed. The values start every failure message and count failures in
    eval_info.json's aggregates, so they are part of its format."""

    NON_FINITE_ACTIONS = "policy returned non-finite actions"
    DIVERGED = "simulation diverged"
    STEP_LIMIT = "step limit"
    NO_SUCCESS = "episode ended without success"

    @classmethod
    def of(cls, message: str) -> Failure:
        """The kind of a failure message (one written by this loop, e.g. read back from a file)."""
        for kind in cls:
            if message.startswith(kind.value):
                return kind
        raise ValueError(f"{message!r} is not a failure message of the episode loop")


class LoopHooks:
    """What a caller does at the loop's moments; every method does nothing unless overridden."""

    def started(self, obs: dict, actor) -> None:
        """The environment was reset and the policy reset for the episode; obs is step 0."""

    def tick(self, step: int) -> None:
        """A control step begins (before the policy is asked, when its chunk is used up)."""

    def chunk(self, step: int, chunk: np.ndarray, n_exec: int, act_s: float, actor) -> None:
        """The policy returned chunk (n, ACTION_DIM) in act_s seconds; n_exec of it will run."""

    def applying(self, step: int, obs: dict, action: np.ndarray) -> None:
        """action is about to be applied to obs (the observation of step `step`)."""

    def stepped(self, step: int, action: np.ndarray, obs: dict) -> None:
        """action ran; obs is the observation after it, and `step` actions have run."""


@dataclass
class LoopResult:
    success: bool
    steps: int
    failure: Failure | None  # None on success
    message: str | None  # the failure in one sentence, e.g. "step limit (120) reached"
    limit: int
    reason: Reason | None = None  # None on success; what went wrong in the scene (sim.outcome)
    close_offset: float | None = None  # TCP to the nearest target at the first close (m; sim.outcome)
    goals: tuple[int, int] | None = None  # (goals met at the end, goals): env.goals_met(), where it has them
    act_s: list = field(default_factory=list)  # per policy call, measured around act()
    env_s: float = 0.0  # inside reset and step (physics, IK, rendering)


def _as_chunk(actions, action_dim: int = ACTION_DIM) -> np.ndarray:
    chunk = np.asarray(actions, dtype=np.float32)
    if chunk.ndim == 1:
        chunk = chunk[None]  # a single action is a chunk of one
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != action_dim:
        raise ValueError(f"policy returned an action chunk of shape {chunk.shape}, expected (n, {action_dim})")
    return chunk


def _finite_state(obs: dict) -> bool:
    return all(np.all(np.isfinite(np.asarray(obs[k], np.float64))) for k in STATE_KEYS if k in obs)


def divergence_message(step: int, error: Exception) -> str:
    # sim.env's own message already reads "simulation diverged at step t of seed s"
    text = str(error)
    return text if text.startswith(Failure.DIVERGED) else f"{Failure.DIVERGED} at step {step}: {text}"


def run_loop(
    env,
    seed: int,
    policy,
    n_action_steps: int | None = None,
    *,
    max_steps: int | None = None,
    hooks: LoopHooks | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> LoopResult:
    """Run one episode of `env` from `seed` with `policy` (or EXPERT) and return its outcome.

    max_steps: the step limit (None: the task's own). clock: what act_s and env_s are measured with.
    """
    hooks = hooks or LoopHooks()
    limit = max_steps if max_steps is not None else int(env.max_steps)
    result = LoopResult(success=False, steps=0, failure=None, message=None, limit=limit)

    t0 = clock()
    obs = env.reset(seed)
    result.env_s += clock() - t0
    actor = env.expert() if is_expert(policy) else policy
    reset_policy(actor, seed)
    watch = env.watch()
    hooks.started(obs, actor)

    queue: list[np.ndarray] = []
    done = False
    while not done and result.steps < limit:
        raise_if_interrupted()
        step = result.steps
        hooks.tick(step)
        if not queue:
            t0 = clock()
            chunk = _as_chunk(actor.act(obs), env.action_dim)
            result.act_s.append(clock() - t0)
            if not np.all(np.isfinite(chunk)):
                result.failure = Failure.NON_FINITE_ACTIONS
                result.message = f"{Failure.NON_FINITE_ACTIONS} at step {step}"
                break
            queue = list(chunk[: actions_to_execute(len(chunk), n_action_steps)])
            hooks.chunk(step, chunk, len(queue), result.act_s[-1], actor)
        action = queue.pop(0)
        hooks.applying(step, obs, action)
        t0 = clock()
        try:
            obs, done, _ = env.step(action)
        except SimulationDiverged as e:
            result.failure, result.message = Failure.DIVERGED, divergence_message(step, e)
            break
        finally:
            result.env_s += clock() - t0
        if not _finite_state(obs):
            result.failure = Failure.DIVERGED
            result.message = f"{Failure.DIVERGED} at step {step}: non-finite robot state"
            break
        result.steps += 1
        watch.update(env, action)
        hooks.stepped(result.steps, action, obs)

    if result.failure is None:
        result.success = bool(env.success())
        if not result.success and result.steps >= limit:
            result.failure, result.message = Failure.STEP_LIMIT, f"{Failure.STEP_LIMIT} ({limit}) reached"
        elif not result.success:
            result.failure, result.message = Failure.NO_SUCCESS, str(Failure.NO_SUCCESS)
    result.close_offset = watch.close_offset
    goals_met = getattr(env, "goals_met", None)
    result.goals = goals_met() if goals_met is not None else None
    if result.failure is not None:
        result.reason = watch.classify(env, diverged=result.failure in (Failure.DIVERGED, Failure.NON_FINITE_ACTIONS))
    return result
