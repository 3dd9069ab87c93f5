"""Why a failed episode failed, read from the simulator state, so the next gap shows in the
evaluation table without opening a video.

The episode loop keeps an `EpisodeWatch` of what happened to the objects (which ones left the
table, whether the policy ever commanded the gripper closed) and, when the episode fails,
`classify` turns it into one `Reason`:

    missed grasp   the policy closed the gripper, but the object it had to take never left the table
    wrong object   it took another object, and never the one named (or put another one in the bowl)
    wrong container the named object went into another container
    dropped        the named object was lifted, then ended outside its container, released
    too few balls  (pick-pour) the cup was lifted and poured, but too few balls reached the bowl
    timeout        the step limit came with no grasp tried, or with the object still in the hand
    diverged       the simulation or the policy's actions became non-finite

It also keeps where the first grasp was tried: the horizontal distance from the TCP to the
nearest object the task needs taken, at the first step the gripper was commanded closed
(`close_offset`, metres). A missed grasp that closed 1 cm off calls for precision; one 15 cm off
means the policy does not know where the object is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

# An object counts as taken once it is this far above where it rested at the start (m): the
# pickable objects are 4-6 cm tall and only a grasp lifts them (pushing slides them).
LIFT_HEIGHT = 0.03
GRIP_CLOSED = 0.5  # the action's gripper command closes at >= 0.5 (schema)


class Reason(StrEnum):
    MISSED_GRASP = "missed grasp"
    WRONG_OBJECT = "wrong object"
    WRONG_CONTAINER = "wrong container"
    DROPPED = "dropped"
    TOO_FEW_BALLS = "too few balls"
    TIMEOUT = "timeout"
    DIVERGED = "diverged"


@dataclass
class EpisodeWatch:
    """What the episode did to its objects, updated after every executed action."""

    movable: list[int]  # objects a gripper can take (not bowls, not balls)
    rest_z: dict[int, float]
    targets: list[int] = field(default_factory=list)  # the objects the task needs taken
    lifted: set[int] = field(default_factory=set)  # ever above rest + LIFT_HEIGHT
    closed: bool = False  # the policy commanded the gripper closed at least once
    close_offset: float | None = None  # TCP to the nearest target, horizontally, at the first close (m)

    @classmethod
    def start(cls, env) -> EpisodeWatch:
        objects = env.episode.layout.objects
        movable = [i for i, o in enumerate(objects) if o.kind not in ("bowl", "ball")]
        ep = env.episode
        targets = [ep.cup] if ep.cup is not None else [g.obj for g in ep.goals]
        return cls(movable, {i: float(env.object_pos(i)[2]) for i in movable}, targets)

    def update(self, env, action: np.ndarray) -> None:
        if action[9] >= GRIP_CLOSED and not self.closed and self.targets:
            tcp = env.tcp_pose()[0]
            self.close_offset = min(float(np.linalg.norm((tcp - env.object_pos(i))[:2])) for i in self.targets)
        self.closed |= bool(action[9] >= GRIP_CLOSED)
        for i in self.movable:
            if i not in self.lifted and env.object_pos(i)[2] > self.rest_z[i] + LIFT_HEIGHT:
                self.lifted.add(i)

    def classify(self, env, diverged: bool = False) -> Reason:
        """`classify` with this watch."""
        return classify(env, self, diverged)

    def held(self, env, i: int) -> bool:
        """Object i is in the hand now: off the table and touching a finger."""
        return env.object_pos(i)[2] > self.rest_z[i] + LIFT_HEIGHT and env.touching_fingers(i)


def classify(env, watch: EpisodeWatch, diverged: bool = False) -> Reason:
    """The reason a finished, failed episode failed (env as the episode left it)."""
    if diverged:
        return Reason.DIVERGED
    ep = env.episode
    if ep.cup is not None:
        return _classify_pour(env, watch)
    for goal in ep.goals:
        if env.in_container(goal.obj, goal.container):
            continue
        return _classify_goal(env, watch, goal)
    # every goal met, yet no success: something else sits in the bowl (multi-pick)
    return Reason.WRONG_OBJECT


def _classify_goal(env, watch: EpisodeWatch, goal) -> Reason:
    ep = env.episode
    containers = [i for i, o in enumerate(ep.layout.objects) if o.kind == "bowl"]
    if goal.obj in watch.lifted:
        if watch.held(env, goal.obj):
            return Reason.TIMEOUT
        if any(env.in_container(goal.obj, c) for c in containers if c != goal.container):
            return Reason.WRONG_CONTAINER
        return Reason.DROPPED
    targets = {g.obj for g in ep.goals}
    if any(i not in targets for i in watch.lifted):
        return Reason.WRONG_OBJECT
    return Reason.MISSED_GRASP if watch.closed else Reason.TIMEOUT


def _classify_pour(env, watch: EpisodeWatch) -> Reason:
    cup = env.episode.cup
    if cup not in watch.lifted:
        return Reason.MISSED_GRASP if watch.closed else Reason.TIMEOUT
    return Reason.TOO_FEW_BALLS
