"""The policy protocol the simulator drives.

An observation is one step of the dataset schema without the time axis, plus the instruction::

    {"third_rgb": (H, W, 3) uint8, "third_depth": (H, W) float32, "third_seg": (H, W) uint8,
     "wrist_rgb": ..., "joint_pos": (7,), "gripper_opening": (1,), "ee_pos": (3,),
     "ee_rot6d": (6,), "instruction": str, ...}

A policy returns an action chunk (n, ACTION_DIM) float32 in the schema's action convention; the
environment executes some prefix of it and asks again. The scripted expert, a trained checkpoint
and any baseline all implement this.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    def reset(self) -> None:
        """Forget everything about the previous episode.

        A stochastic policy may also accept `reset(seed=...)`: the harness then passes the episode
        seed so that an episode replays identically in any worker and order."""

    def act(self, observation: dict) -> np.ndarray:
        """Return an action chunk (n, ACTION_DIM) float32 for this observation, n >= 1."""
