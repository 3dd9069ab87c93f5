"""Scripted experts: waypoints in TCP space, executed by the environment's IK.

An expert is a generator of motion segments. Each segment's goal is computed when the segment
starts, from the simulator state at that moment (privileged access: true object poses), so a
cube that slid while the gripper approached is still grasped where it is. The expert implements
the policy protocol and returns one action per call.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from geosem_common.schema import ACTION_DIM
from sim import scene as S
from sim.metaworld_suite import is_metaworld
from sim.robot import rot6d

# Motion limits of the scripted TCP: ~0.25 m/s in free space, slower near the objects, and
# ~1 rad/s of rotation; at 10 Hz these are per-step increments.
FAST, SLOW = 0.025, 0.012  # m per control step
TURN = 0.10  # rad per control step
TOP_DOWN = np.diag([1.0, -1.0, -1.0])  # TCP z down, the Panda's home orientation
APPROACH_HEIGHT = 0.10  # above an object's grasp point before descending
CARRY_CLEARANCE = 0.08  # above the container rim while carrying
# The approach detour (EnvConfig.expert_detour = R > 0, `geosem collect --detour R`): the expert
# arrives at its approach height up to R to the side of the grasp point (uniform on the disk,
# drawn from the episode's seed) and descends diagonally to DETOUR_END above it before the last
# straight descent, so that the demos' frames, the wrist camera's above all, also show the object
# off the straight path, labelled with the expert's own grasp (DART's off-path states, without
# its noise in the executed actions). 0: the straight approach, the demos as before.
DETOUR_END = 0.03  # m above the grasp point where the diagonal descent meets the straight one
DETOUR_MAX = 0.15  # m: beyond this the approach leaves the table's workspace
DETOUR_STREAM = 0xDE70  # the detour's random stream: the layout's own draws stay as they were


def check_detour(detour: float, task: str) -> None:
    """A ValueError unless `detour` lies in [0, DETOUR_MAX], and is 0 for a Meta-World task."""
    if not 0.0 <= detour <= DETOUR_MAX:
        raise ValueError(f"the expert's approach detour ({detour} m) must be in [0, {DETOUR_MAX}]")
    if detour and is_metaworld(task):
        raise ValueError("the approach detour is our experts' (sim/experts.py); Meta-World's experts take none")


def rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _angle_between(r1: np.ndarray, r2: np.ndarray) -> float:
    cos = (np.trace(r1.T @ r2) - 1) / 2
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _slerp_matrix(r1: np.ndarray, r2: np.ndarray, frac: float) -> np.ndarray:
    """Rotation a fraction of the way from r1 to r2 (axis-angle of the relative rotation)."""
    rel = r1.T @ r2
    angle = _angle_between(r1, r2)
    if angle < 1e-9:
        return r2.copy()
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # 180 degrees: any perpendicular axis
        w, v = np.linalg.eigh(rel + rel.T)
        axis = v[:, -1]
    else:
        axis = axis / norm
    a = angle * frac
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return r1 @ (np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k)


FINGER_REACH = 0.06  # m from the TCP axis to the outside of an open finger pad


def _finger_clearance(env, obj: int, yaw: float) -> float:
    """Smallest gap between the open fingers (at this hand yaw) and any other object's footprint."""
    p = env.object_pos(obj)[:2]
    hand_y = rotz(yaw)[:2, 1]
    fingers = (p + FINGER_REACH * hand_y, p - FINGER_REACH * hand_y)
    gaps = [np.inf]
    for k, other in enumerate(env.episode.layout.objects):
        if k == obj or other.kind == "ball":
            continue
        q = env.object_pos(k)[:2]
        gaps += [float(np.linalg.norm(f - q)) - S.FOOTPRINT[other.kind] for f in fingers]
    return min(gaps)


def yaw_of(mat: np.ndarray) -> float:
    """The yaw (rad) of a rotation matrix: the angle of its x axis in the world's xy plane."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


def face_angle(a: float) -> float:
    """An angle (rad) folded into [-pi/4, pi/4): a cube looks the same every quarter turn."""
    return (a + np.pi / 4) % (np.pi / 2) - np.pi / 4


def grasp_yaw(env, obj: int) -> float:
    """Hand yaw for a top-down grasp: across two faces of a cube, clear of the neighbours.

    Candidates stay within 90 degrees of the home orientation (joint 7 far from its limits):
    for a cube its two face-aligned yaws, for a round object a fan of yaws. Among them the one
    whose open fingers keep farthest from other objects wins; a finger landing on a bowl's rim
    next to the target was the expert's main failure in multi-object scenes.
    """
    if env.episode.layout.objects[obj].kind == "cube":
        base = face_angle(yaw_of(env.object_mat(obj)))
        candidates = [base, base + np.pi / 2 if base < 0 else base - np.pi / 2]
    else:
        candidates = list(np.linspace(-np.pi / 2, np.pi / 2, 7))
    # prefer clearance; among nearly equal clearances, the smaller turn
    return max(candidates, key=lambda y: (round(min(_finger_clearance(env, obj, y), 0.03), 3), -abs(y)))


class ScriptedExpert:
    """Follows the task's script; `act` returns a (1, ACTION_DIM) chunk."""

    def __init__(self, env, script):
        self.env = env
        self._script_fn = script
        self.detour = float(getattr(env.config, "expert_detour", 0.0))
        self.reset()

    def reset(self) -> None:
        pos, rot = self.env.tcp_pose()
        self.pos, self.rot, self.grip = pos, rot, 0.0
        self._rng = np.random.default_rng([self.env.episode.seed, DETOUR_STREAM]) if self.detour else None
        self._queue: Iterator[tuple[np.ndarray, np.ndarray, float]] = self._run()

    def _action(self) -> np.ndarray:
        a = np.zeros(ACTION_DIM, np.float32)
        a[:3], a[3:9], a[9] = self.pos, rot6d(self.rot), self.grip
        return a

    def act(self, observation: dict) -> np.ndarray:
        try:
            self.pos, self.rot, self.grip = next(self._queue)
        except StopIteration:
            pass  # the script is over: hold the last pose
        return self._action()[None]

    # --- segments ------------------------------------------------------------------------------
    def move(self, pos, rot=None, speed: float = FAST, grip: float | None = None, settle: int = 0):
        """Straight line to pos (and rotation) at `speed` m per step, then `settle` steps of waiting."""
        pos = np.asarray(pos, np.float64)
        rot = self.rot if rot is None else rot
        grip = self.grip if grip is None else grip
        start_pos, start_rot = self.pos.copy(), self.rot.copy()
        dist = float(np.linalg.norm(pos - start_pos))
        n = max(1, int(np.ceil(max(dist / speed, _angle_between(start_rot, rot) / TURN))))
        for k in range(1, n + 1):
            f = k / n
            yield start_pos + (pos - start_pos) * f, _slerp_matrix(start_rot, rot, f), grip
        for _ in range(settle):
            yield pos, rot, grip

    def detour_offset(self) -> np.ndarray:
        """(2,) the next approach's horizontal offset from its target (m): zero without a detour."""
        if self._rng is None:
            return np.zeros(2)
        r, a = self.detour * np.sqrt(self._rng.random()), 2 * np.pi * self._rng.random()
        return r * np.array([np.cos(a), np.sin(a)])

    def approach(self, target: np.ndarray, rot: np.ndarray, settle: int, refresh=None):
        """From above `target` (3,), APPROACH_HEIGHT over it, down to it at SLOW; with a detour the
        arrival point is offset (detour_offset) and the descent runs diagonally to DETOUR_END above
        the target first. refresh() (optional) re-reads the target once the arm is above it (an
        object nudged on the way); the target reached is returned."""
        off = self.detour_offset()
        high = np.asarray(target, np.float64) + [off[0], off[1], APPROACH_HEIGHT]
        yield from self.move(high, rot, speed=FAST, grip=0.0, settle=1)
        target = np.asarray(target if refresh is None else refresh(), np.float64)
        if off.any():
            yield from self.move(target + [0.0, 0.0, DETOUR_END], speed=SLOW)
        yield from self.move(target, speed=SLOW, settle=settle)
        return target

    def hold(self, steps: int, grip: float | None = None):
        grip = self.grip if grip is None else grip
        for _ in range(steps):
            yield self.pos, self.rot, grip

    def _run(self):
        for item in self._script_fn(self):
            yield item
            self.pos, self.rot, self.grip = item


def pick_and_place(ex: ScriptedExpert, obj: int, container: int):
    """Top-down grasp of a cube or cylinder, carry above the container, release over its centre."""
    env = ex.env
    spec = env.episode.layout.objects[obj]
    half = S.CUBE_HALF if spec.kind == "cube" else S.CYLINDER_HALF
    p = env.object_pos(obj)
    yaw = grasp_yaw(env, obj)
    rot = rotz(yaw) @ TOP_DOWN
    # Grasp a little below the centre of a cylinder (taller), at the centre of a cube.
    grasp_z = p[2] - (0.006 if spec.kind == "cylinder" else 0.0)
    safe_z = max(ex.pos[2], env.episode.layout.mat_top + 0.18)
    yield from ex.move([ex.pos[0], ex.pos[1], safe_z], speed=FAST)
    # re-read above it: the object may have been nudged
    p = yield from ex.approach([p[0], p[1], grasp_z], rot, settle=2,
                               refresh=lambda: [*env.object_pos(obj)[:2], grasp_z])
    yield from ex.hold(4, grip=1.0)
    bowl = env.object_pos(container)
    carry_z = bowl[2] + S.BOWL_WALL_HEIGHT + CARRY_CLEARANCE + half
    yield from ex.move([p[0], p[1], carry_z], speed=SLOW)
    yield from ex.move([bowl[0], bowl[1], carry_z], speed=FAST, settle=2)
    yield from ex.move([bowl[0], bowl[1], bowl[2] + S.BOWL_WALL_HEIGHT + half + 0.015], speed=SLOW, settle=1)
    yield from ex.hold(4, grip=0.0)
    yield from ex.move([bowl[0], bowl[1], carry_z + 0.03], speed=FAST)


def script_pick_place(ex: ScriptedExpert):
    for goal in ex.env.episode.goals:
        yield from pick_and_place(ex, goal.obj, goal.container)
    yield from ex.hold(30)


def roty(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


POUR_TILT = np.deg2rad(115.0)  # past 90 degrees the cup's wall slopes down and the balls roll out
POUR_STAND_OFFSET = 0.022  # the TCP's offset from the bowl centre (along y) while it pours
# The TCP closes 6 mm under the rim (pad half height 9 mm: the pads' top 3 mm above it, the balls
# pass the palm). bench/pour_depth.py: the pour holds from 0.6 to 2.2 cm and fails at 2.7, so a
# grasp this high leaves a policy 1.6 cm of depth error (1.0 at the 1.2 cm grasp used before).
POUR_GRASP_DEPTH = 0.006
POUR_HEIGHT = 0.16  # TCP above the bowl rim while pouring; lower poses put joint 6 at its limit


def script_pour(ex: ScriptedExpert, grasp_depth: float = POUR_GRASP_DEPTH, tilt: float = POUR_TILT):
    """Grasp the cup just under its rim from above (`grasp_depth` below it), hold it beside the
    bowl centre, tilt it sideways by `tilt` radians.

    The hand is turned so that the fingers close along world x, and the tilt is a rotation about
    world x, i.e. about the finger axis: the mouth then swings out between the fingers, not into
    one of them, and the pads' torsional friction (condim 4) holds the cup's ~0.03 N m. Of the
    tilts tried with the IK, only this sideways one has continuous joint paths over the whole
    workspace (tilting forward or back runs joint 6 into its limit).
    """
    env, ep = ex.env, ex.env.episode
    cup = env.object_pos(ep.cup)
    bowl = [i for i, o in enumerate(ep.layout.objects) if o.kind == "bowl"][0]
    bowl_pos = env.object_pos(bowl)
    grasp_z = cup[2] + S.CUP_HEIGHT - grasp_depth
    rot = rotz(np.pi / 2) @ TOP_DOWN  # joint 7 near -0.8 rad, far from its limits
    safe_z = max(ex.pos[2], ep.layout.mat_top + 0.2)
    yield from ex.move([ex.pos[0], ex.pos[1], safe_z])
    yield from ex.approach([cup[0], cup[1], grasp_z], rot, settle=2)
    yield from ex.hold(5, grip=1.0)
    rim = bowl_pos[2] + S.BOWL_WALL_HEIGHT
    pour_z = rim + POUR_HEIGHT
    yield from ex.move([cup[0], cup[1], pour_z], speed=SLOW)
    # Stand on the side of the bowl nearer the workspace centre line; the mouth swings over it.
    side = 1.0 if bowl_pos[1] < 0 else -1.0  # +1: stand at +y of the bowl, mouth swings to -y
    stand = [bowl_pos[0], bowl_pos[1] + side * POUR_STAND_OFFSET, pour_z]
    yield from ex.move(stand, speed=FAST, settle=2)
    tilted = rotx(side * tilt) @ rot
    yield from ex.move(stand, tilted, speed=FAST)
    yield from ex.hold(25)


SCRIPTS = {"easy-pick": script_pick_place, "multi-pick": script_pick_place,
           "multi-goal": script_pick_place, "pick-pour": script_pour}


def make_expert(env) -> ScriptedExpert:
    return ScriptedExpert(env, SCRIPTS[env.episode.task])
