"""Scenes: the table, its mat, the robot, the objects of one episode and the two cameras, as MJCF.

A scene is rebuilt for every episode from an `EpisodeLayout` (what objects, where, which colours):
compiling it takes ~20 ms, far less than the episode, and it lets every episode carry exactly its
own objects. Every geom name starts with the name of its semantic class's owner ("robot/",
"table", "mat", "obj<i>/") so that `class_lookup` can map MuJoCo geom ids to the class table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geosem_common.schema import CLASS_IDS, DEPTH_RANGE, MAX_RESOLUTION
from sim.robot import HOME_QPOS, robot_mjcf

# Geometry of the world (m). The robot base is the world origin; the table top is at z=0 for the
# base scene and raised by TABLE_RAISE for scene "d".
TABLE_RAISE = 0.04
MAT_THICKNESS = 0.004
MAT_CENTER = (0.5, 0.0)
MAT_HALF = (0.24, 0.36)
# Objects are placed inside this box on the mat (x, y ranges), reachable top-down by the Panda.
WORKSPACE = ((0.36, 0.66), (-0.26, 0.26))

CUBE_HALF = 0.022
CYLINDER_RADIUS, CYLINDER_HALF = 0.021, 0.03
BOWL_RADIUS, BOWL_WALL_HEIGHT, BOWL_WALL = 0.08, 0.045, 0.008  # outer radius
CUP_RADIUS, CUP_HEIGHT, CUP_WALL = 0.03, 0.085, 0.005
BALL_RADIUS = 0.0095
OBJECT_MASS = 0.05  # kg, cubes and cylinders
CUP_MASS, BALL_MASS = 0.06, 0.004

# Footprint radius of each kind, for non-overlapping placement.
FOOTPRINT = {"cube": CUBE_HALF * 1.42, "cylinder": CYLINDER_RADIUS, "bowl": BOWL_RADIUS,
             "cup": CUP_RADIUS, "ball": BALL_RADIUS}

COLORS = {
    "red": (0.85, 0.12, 0.1),
    "green": (0.15, 0.65, 0.2),
    "blue": (0.12, 0.3, 0.85),
    "purple": (0.55, 0.2, 0.7),
    "orange": (0.95, 0.5, 0.1),
    "white": (0.93, 0.93, 0.9),
    "black": (0.1, 0.1, 0.1),
    "pink": (0.95, 0.5, 0.7),
    "cyan": (0.1, 0.75, 0.8),
}

# Mats per scene: the base mat is a muted grey-green; b1 a uniform yellow; b2 a blue-yellow
# checker texture; d keeps the base mat on a raised table. The selection scenes (sim.tasks
# SELECTION_SCENES), never evaluated in the reports: v1 a uniform mauve mat, v2 a dark mat with
# light speckles, v3 a pale mat ruled by a dark grid of lines at about the objects' scale (a strong
# pattern, where the keypoints' edges and corners are everywhere), for choosing a lever's strength
# without looking at b1, b2 or d.
MAT_RGBA = {"base": "0.36 0.42 0.38 1", "b1": "0.92 0.8 0.12 1", "d": "0.36 0.42 0.38 1",
            "v1": "0.55 0.3 0.6 1"}
MAT_TEXTURE = {
    "b2": ('<texture name="mat_tex" type="2d" builtin="checker" width="256" height="256" '
           'rgb1="0.12 0.25 0.8" rgb2="0.93 0.8 0.12"/>'
           '<material name="mat_mat" texture="mat_tex" texrepeat="6 9"/>'),
    "v2": ('<texture name="mat_tex" type="2d" builtin="flat" width="20" height="20" rgb1="0.3 0.22 0.15" '
           'mark="random" random="0.35" markrgb="0.85 0.85 0.8"/>'
           '<material name="mat_mat" texture="mat_tex" texrepeat="2 3"/>'),
    "v3": ('<texture name="mat_tex" type="2d" builtin="flat" width="8" height="8" rgb1="0.82 0.8 0.72" '
           'mark="edge" markrgb="0.1 0.12 0.2"/>'
           '<material name="mat_mat" texture="mat_tex" texrepeat="8 12"/>'),
}


@dataclass
class ObjectSpec:
    """One object of an episode: kind (a class name), colour name, pose on the mat."""

    kind: str  # cube | cylinder | bowl | cup | ball
    color: str
    xy: tuple[float, float]
    yaw: float = 0.0
    z: float | None = None  # centre height above the mat top; None: resting on the mat

    def __post_init__(self):
        if self.kind not in FOOTPRINT:
            raise ValueError(f"object kind {self.kind!r} is not one of {sorted(FOOTPRINT)}")
        if self.color not in COLORS:
            raise ValueError(f"colour {self.color!r} is not one of {sorted(COLORS)}")

    @property
    def name(self) -> str:
        return f"{self.color} {self.kind}"


@dataclass
class EpisodeLayout:
    scene: str
    objects: list[ObjectSpec] = field(default_factory=list)

    @property
    def table_top(self) -> float:
        return TABLE_RAISE if self.scene == "d" else 0.0

    @property
    def mat_top(self) -> float:
        return self.table_top + MAT_THICKNESS


def _rgba(color: str, alpha: float = 1.0) -> str:
    r, g, b = COLORS[color]
    return f"{r} {g} {b} {alpha}"


def _ring(prefix: str, radius: float, wall: float, height: float, z0: float, n: int, rgba: str,
          friction: str = "1 0.005 0.0001") -> str:
    """n boxes standing on a circle: the wall of a bowl or cup (concave shapes from convex parts)."""
    geoms = []
    half_len = radius * np.tan(np.pi / n) + 1e-3  # segments overlap slightly: no gaps
    for k in range(n):
        a = 2 * np.pi * k / n
        c, s = np.cos(a), np.sin(a)
        r = radius - wall / 2
        geoms.append(
            f'<geom name="{prefix}/wall{k}" type="box" size="{wall / 2} {half_len} {height / 2}" '
            f'pos="{r * c} {r * s} {z0 + height / 2}" quat="{np.cos(a / 2)} 0 0 {np.sin(a / 2)}" '
            f'rgba="{rgba}" friction="{friction}"/>'
        )
    return "".join(geoms)


def object_mjcf(i: int, spec: ObjectSpec, mat_top: float) -> str:
    """The body of object i. Pickable objects, cups and balls are free bodies; bowls are fixed."""
    prefix = f"obj{i}"
    rgba = _rgba(spec.color)
    x, y = spec.xy
    quat = f"{np.cos(spec.yaw / 2)} 0 0 {np.sin(spec.yaw / 2)}"
    lift = 0.0 if spec.z is None else spec.z
    if spec.kind == "cube":
        z = mat_top + CUBE_HALF + lift
        body = (f'<freejoint/><inertial pos="0 0 0" mass="{OBJECT_MASS}" diaginertia="{OBJECT_MASS * (2 * CUBE_HALF) ** 2 / 6:.3e}'
                f' {OBJECT_MASS * (2 * CUBE_HALF) ** 2 / 6:.3e} {OBJECT_MASS * (2 * CUBE_HALF) ** 2 / 6:.3e}"/>'
                f'<geom name="{prefix}/box" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" '
                f'rgba="{rgba}" friction="1.2 0.01 0.0001"/>')
    elif spec.kind == "cylinder":
        z = mat_top + CYLINDER_HALF + lift
        ixx = OBJECT_MASS * (3 * CYLINDER_RADIUS**2 + (2 * CYLINDER_HALF) ** 2) / 12
        izz = OBJECT_MASS * CYLINDER_RADIUS**2 / 2
        body = (f'<freejoint/><inertial pos="0 0 0" mass="{OBJECT_MASS}" diaginertia="{ixx:.3e} {ixx:.3e} {izz:.3e}"/>'
                f'<geom name="{prefix}/cyl" type="cylinder" size="{CYLINDER_RADIUS} {CYLINDER_HALF}" '
                f'rgba="{rgba}" friction="1.2 0.01 0.0001"/>')
    elif spec.kind == "ball":
        z = mat_top + BALL_RADIUS + lift
        inertia = 0.4 * BALL_MASS * BALL_RADIUS**2
        body = (f'<freejoint/><inertial pos="0 0 0" mass="{BALL_MASS}" diaginertia="{inertia:.3e} {inertia:.3e} {inertia:.3e}"/>'
                f'<geom name="{prefix}/ball" type="sphere" size="{BALL_RADIUS}" rgba="{rgba}" '
                f'friction="0.6 0.005 0.0001" solref="0.004 1"/>')
    elif spec.kind == "bowl":
        z = mat_top
        body = (f'<geom name="{prefix}/bottom" type="cylinder" size="{BOWL_RADIUS} 0.003" pos="0 0 0.003" '
                f'rgba="{rgba}"/>' + _ring(prefix, BOWL_RADIUS, BOWL_WALL, BOWL_WALL_HEIGHT, 0.0, 20, rgba))
    elif spec.kind == "cup":
        z = mat_top + lift
        # Thin walls and base; inertia of a thin-walled cylinder about its centre of mass.
        com = CUP_HEIGHT * 0.4
        ixx = CUP_MASS * (CUP_RADIUS**2 / 2 + CUP_HEIGHT**2 / 12)
        izz = CUP_MASS * CUP_RADIUS**2
        body = (f'<freejoint/><inertial pos="0 0 {com}" mass="{CUP_MASS}" diaginertia="{ixx:.3e} {ixx:.3e} {izz:.3e}"/>'
                f'<geom name="{prefix}/bottom" type="cylinder" size="{CUP_RADIUS} 0.0025" pos="0 0 0.0025" '
                f'rgba="{rgba}" friction="1.5 0.01 0.0001"/>'
                + _ring(prefix, CUP_RADIUS, CUP_WALL, CUP_HEIGHT, 0.0, 14, rgba, "1.5 0.02 0.0001"))
    else:  # guarded by ObjectSpec.__post_init__
        raise AssertionError(spec.kind)
    return f'<body name="{prefix}" pos="{x} {y} {z}" quat="{quat}">{body}</body>'


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MuJoCo camera axes (x right, y up, looking along -z) for a camera at pos aimed at target."""
    pos, target, up = (np.asarray(v, np.float64) for v in (pos, target, up))
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    return " ".join(f"{v:.9g}" for v in (*right, *cam_up))


# Cameras. The third-person camera faces the robot from the far side of the table, framed on the
# workspace: the mat fills its width and the gripper stays in view down to the table. An object
# covers about 29 px of a 64 px image, against 13 px from the earlier view from farther back and
# to the right, (1.08, 0.42, 0.68) at 52 degrees, which spent most of its pixels on background
# (measured over the first frames of 6 easy-pick episodes). The wrist camera sits on the gripper
# axis between the fingers looking along the approach direction, so the object stays centred
# through the descent (an off-centre wrist camera lost the cube at the end of the descent).
THIRD_CAMERA = {"pos": (1.05, 0.0, 0.62), "target": (0.5, 0.0, 0.06), "fovy": 44.0}
WRIST_CAMERA = {"name": "wrist", "pos": "0 0 0.066", "xyaxes": "0 1 0 1 0 0", "fovy": "80"}


def scene_mjcf(layout: EpisodeLayout) -> str:
    """The complete MJCF of one episode."""
    assets, robot_body, robot_extra = robot_mjcf(WRIST_CAMERA)
    top = layout.table_top
    if layout.scene in MAT_TEXTURE:
        mat_material = MAT_TEXTURE[layout.scene]
        mat_attr = 'material="mat_mat"'
    else:
        mat_material = ""
        mat_attr = f'rgba="{MAT_RGBA[layout.scene]}"'
    objects = "".join(object_mjcf(i, o, layout.mat_top) for i, o in enumerate(layout.objects))
    # statistic extent is 1, so znear / zfar are in metres; zfar beyond the depth clip range
    znear, zfar = 0.01, DEPTH_RANGE[1] + 1.0
    third = THIRD_CAMERA
    return f"""
<mujoco model="geosem">
  <compiler angle="radian" autolimits="true"/>
  <!-- measured on this setup: 2 ms steps with implicitfast, elliptic cones and impratio 10; at
       4-5 ms the light fingers oscillate and grasps fail. -->
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <statistic extent="1" center="0.4 0 0.2"/>
  <visual>
    <global offwidth="{MAX_RESOLUTION}" offheight="{MAX_RESOLUTION}"/>
    <map znear="{znear}" zfar="{zfar}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>{assets}{mat_material}</asset>
  <worldbody>
    <light name="sun" pos="0.6 0.3 2.0" dir="-0.2 -0.1 -1" directional="true" castshadow="false"
           diffuse="0.5 0.5 0.5"/>
    <camera name="third" pos="{' '.join(map(str, third['pos']))}"
            xyaxes="{look_at_xyaxes(third['pos'], third['target'])}" fovy="{third['fovy']}"/>
    <geom name="table" type="box" size="0.42 0.62 0.02" pos="0.58 0 {top - 0.02}" rgba="0.55 0.4 0.27 1"/>
    <geom name="robot/pedestal" type="box" size="0.14 0.14 0.02" pos="0 0 -0.02" rgba="0.3 0.3 0.32 1"/>
    <geom name="mat" type="box" size="{MAT_HALF[0]} {MAT_HALF[1]} {MAT_THICKNESS / 2}"
          pos="{MAT_CENTER[0]} {MAT_CENTER[1]} {top + MAT_THICKNESS / 2}" {mat_attr}/>
    {robot_body}
    {objects}
  </worldbody>
  {robot_extra}
  <keyframe><key name="home" qpos="{' '.join(map(str, HOME_QPOS))} {0.04} {0.04}{_object_qpos(layout)}"
                 ctrl="{' '.join(map(str, HOME_QPOS))} 0.04"/></keyframe>
</mujoco>"""


def _object_qpos(layout: EpisodeLayout) -> str:
    """Free-joint qpos of the objects in body order, matching their initial body poses."""
    parts = []
    for o in layout.objects:
        if o.kind == "bowl":
            continue
        lift = 0.0 if o.z is None else o.z
        half = {"cube": CUBE_HALF, "cylinder": CYLINDER_HALF, "ball": BALL_RADIUS, "cup": 0.0}[o.kind]
        z = layout.mat_top + half + lift
        parts.append(f" {o.xy[0]} {o.xy[1]} {z} {np.cos(o.yaw / 2)} 0 0 {np.sin(o.yaw / 2)}")
    return "".join(parts)


def class_lookup(model, layout: EpisodeLayout) -> tuple[np.ndarray, np.ndarray]:
    """Per geom: semantic class id (uint8) and instance id (object body id, -1 for non-objects).

    The owner is the geom name's prefix: "robot/..." -> robot, "table", "mat", and "obj<i>/..."
    -> the class of object i's kind in the layout.
    """
    import mujoco  # loaded on first use, not when the CLI imports sim (about 0.5 s)

    classes = np.zeros(model.ngeom, np.uint8)
    instances = np.full(model.ngeom, -1, np.int16)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        owner = name.split("/")[0]
        if owner in ("table", "mat", "robot"):
            classes[g] = CLASS_IDS[owner]
        elif owner.startswith("obj"):
            classes[g] = CLASS_IDS[layout.objects[int(owner[3:])].kind]
            instances[g] = model.geom_bodyid[g]
        else:
            raise ValueError(f"geom {g} named {name!r} has no semantic class owner")
    return classes, instances
