"""The policy protocol the simulator drives, and the rules every driver of it shares.

An observation is one step of the dataset schema without the time axis, plus the instruction::

    {"third_rgb": (H, W, 3) uint8, "third_depth": (H, W) float32, "third_seg": (H, W) uint8,
     "wrist_rgb": ..., "joint_pos": (7,), "gripper_opening": (1,), "ee_pos": (3,),
     "ee_rot6d": (6,), "instruction": str, ...}

A policy returns its whole action chunk (n, ACTION_DIM) float32 in the schema's action
convention. How many actions of it run before the next observation is not the policy's choice:
the episode loop executes ``actions_to_execute(len(chunk), n_action_steps)`` of them, where
``n_action_steps`` is the user's or, by default, a third of the chunk (the reference's 10 of 32).
The scripted expert, a trained checkpoint and any baseline all implement this.

A policy may say which image modalities it reads in a `modalities` attribute (e.g. ``("rgb",)``);
the evaluation harness then renders only those, which skips the second render pass (depth,
segmentation, instance ids) of every camera at every step. Without the attribute every modality
is rendered. RGB is always rendered, and is the same either way.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from geosem_common.schema import IMAGE_MODALITIES

# The scripted expert of an environment: it reads the simulator's privileged state, so the
# episode loop builds it from the environment instead of receiving an object.
EXPERT = "expert"

# Fast-WAM's evaluation code predicts 32 actions and executes 10 before replanning (the LIBERO
# protocol of the reference); by default the same fraction of any chunk is executed.
REFERENCE_EXECUTED, REFERENCE_CHUNK = 10, 32


@runtime_checkable
class Policy(Protocol):
    def reset(self) -> None:
        """Forget everything about the previous episode.

        A stochastic policy may also accept `reset(seed=...)`: the harness then passes the episode
        seed so that an episode replays identically in any worker and order."""

    def act(self, observation: dict) -> np.ndarray:
        """Return the whole action chunk (n, ACTION_DIM) float32 for this observation, n >= 1."""


# A zero-argument callable that builds a policy (in a worker or server process), or EXPERT.
PolicyFactory = Callable[[], Policy]


class Prebuilt:
    """A factory returning a policy already built in this process (no reload when workers=1)."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self):
        return self.policy


def is_expert(policy) -> bool:
    return isinstance(policy, str) and policy == EXPERT


# The image modalities an environment can render per camera (the schema's, less the extrinsics
# that every observation carries).
RENDERED_MODALITIES = tuple(m for m in IMAGE_MODALITIES if m != "extrinsics")


def observation_modalities(policy) -> tuple[str, ...]:
    """The image modalities to render for this policy: its declared `modalities` (rgb always
    among them), rgb alone for the scripted expert (it reads the simulator's state), else all."""
    if is_expert(policy):
        return ("rgb",)
    declared = getattr(policy, "modalities", None)
    if declared is None:
        return RENDERED_MODALITIES
    bad = [m for m in declared if m not in RENDERED_MODALITIES]
    if bad:
        raise ValueError(f"the policy's modalities {list(declared)} name unknown ones {bad}; "
                         f"choose among {', '.join(RENDERED_MODALITIES)}")
    return tuple(m for m in RENDERED_MODALITIES if m == "rgb" or m in declared)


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


def default_n_action_steps(chunk_len: int) -> int:
    """Actions executed per replan when the user gives none: about a third of the chunk (10/32)."""
    return max(1, round(chunk_len * REFERENCE_EXECUTED / REFERENCE_CHUNK))


def actions_to_execute(chunk_len: int, n_action_steps: int | None) -> int:
    """How many actions of a returned chunk run before replanning: the user's n_action_steps
    (never more than the chunk holds), else a third of the chunk."""
    if n_action_steps is not None:
        return min(n_action_steps, chunk_len)
    return default_n_action_steps(chunk_len)


def check_n_action_steps(n_action_steps: int | None, chunk_size: int) -> None:
    """Refuse an n_action_steps a policy of this chunk size cannot honour (ValueError, one sentence)."""
    if n_action_steps is not None and not 1 <= n_action_steps <= chunk_size:
        raise ValueError(f"n_action_steps ({n_action_steps}) must be in [1, chunk_size ({chunk_size})]")


def check_grasp_hold_from(grasp_hold: float, grasp_hold_from: float) -> None:
    """A ValueError unless grasp_hold_from (WAMPolicy's: 0 = off) lies beyond a grasp_hold > 0."""
    if grasp_hold_from and not grasp_hold_from > grasp_hold > 0:
        raise ValueError(f"grasp_hold_from ({grasp_hold_from} m) must be beyond a grasp_hold > 0 (got {grasp_hold} m)")


def check_grasp_hold(grasp_hold: float, s) -> None:
    """A ValueError when a grasp hold (WAMPolicy's grasp_hold) is asked of a checkpoint whose
    experts read no grasp point; s: its checkpoint summary (model.training.checkpoint.summary)."""
    if grasp_hold and not s.waypoint_input:
        raise ValueError(f"{s.folder} has no waypoint head feeding its experts (pixel_waypoint_input): "
                         "grasp_hold needs a pixel pathway with one")
