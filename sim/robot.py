"""The Franka Panda: MJCF generated from example-robot-data's URDF, and Pinocchio kinematics.

MuJoCo and Pinocchio read the same URDF numbers (joint origins, axes, limits, inertias), so the
tool centre point (TCP, the URDF's `panda_hand_tcp` frame) agrees between them to round-off. The
MJCF is written here instead of going through MuJoCo's URDF importer because the importer drops
the hand body unless `fusestatic` is off and cannot read the DAE visual meshes; writing it lets us
add what the URDF lacks (actuators, gravity compensation, the finger tendon, contact exclusions).
"""

from __future__ import annotations

import functools
import importlib.metadata
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
TCP_FRAME = "panda_hand_tcp"
# SRDF "default" group state: elbow up, hand pointing down.
HOME_QPOS = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
FINGER_MAX = 0.04  # m per finger (URDF limit), so the pads open to 0.08 m

# Position gains, proximal to distal; kv = kp / 10 (measured on this setup).
ARM_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
# Finger tendon: with the fingers closed on a 5 cm cube the tendon pulls ~20 N.
GRIPPER_KP, GRIPPER_KV = 800.0, 40.0
PAD_FRICTION = 1.5  # measured: condim 4 pads with friction ~1.5 hold the objects


@functools.cache
def description_dir() -> Path:
    """The panda_description folder shipped by the installed example-robot-data package."""
    dist = importlib.metadata.distribution("example-robot-data")
    path = Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/panda_description"))
    if not (path / "urdf" / "panda.urdf").is_file():
        raise FileNotFoundError(f"example-robot-data is installed but {path}/urdf/panda.urdf is missing")
    return path


def urdf_path() -> Path:
    return description_dir() / "urdf" / "panda.urdf"


def srdf_path() -> Path:
    return description_dir() / "srdf" / "panda.srdf"


def _floats(text: str | None, n: int = 3) -> np.ndarray:
    if text is None:
        return np.zeros(n)
    return np.array([float(v) for v in text.split()])


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z (R = Rz Ry Rx)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_quat(mat: np.ndarray) -> np.ndarray:
    import mujoco  # loaded on first use, not when the CLI imports sim (about 0.5 s)

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(mat, np.float64).reshape(9))
    return quat


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(values))


def _pose_attrs(origin: ET.Element | None) -> dict[str, str]:
    if origin is None:
        return {}
    xyz, rpy = _floats(origin.get("xyz")), _floats(origin.get("rpy"))
    attrs = {"pos": _fmt(xyz)}
    if np.any(rpy != 0):
        attrs["quat"] = _fmt(matrix_to_quat(rpy_to_matrix(rpy)))
    return attrs


def srdf_disabled_pairs() -> list[tuple[str, str]]:
    """Link pairs whose contacts the SRDF disables (adjacent, never or by default in collision)."""
    root = ET.parse(srdf_path()).getroot()
    return [(e.get("link1"), e.get("link2")) for e in root.iter("disable_collisions")]


# Link colours for rendering: the real arm is white with a dark hand and fingers.
_LINK_RGBA = {"panda_hand": "0.25 0.25 0.27 1", "panda_leftfinger": "0.2 0.2 0.2 1",
              "panda_rightfinger": "0.2 0.2 0.2 1", "panda_link7": "0.3 0.3 0.32 1"}
_DEFAULT_RGBA = "0.92 0.92 0.92 1"


def robot_mjcf(wrist_camera: dict | None = None) -> tuple[str, str, str]:
    """MJCF fragments for the Panda: (assets, body tree, actuators + tendon + equality + contacts).

    wrist_camera: attributes of a camera element placed in the hand body (None: no camera).
    Every robot geom name starts with "robot/" so the scene can map them to the robot class.
    """
    root = ET.parse(urdf_path()).getroot()
    links = {link.get("name"): link for link in root.iter("link")}
    joints = list(root.iter("joint"))
    children: dict[str, list[ET.Element]] = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)
    mesh_dir = description_dir() / "meshes" / "collision"

    assets = ET.Element("asset")
    meshes: set[str] = set()

    def add_geoms(body: ET.Element, link: ET.Element) -> None:
        name = link.get("name")
        rgba = _LINK_RGBA.get(name, _DEFAULT_RGBA)
        finger = "finger" in name
        for k, col in enumerate(link.findall("collision")):
            geom = col.find("geometry")
            mesh, box = geom.find("mesh"), geom.find("box")
            attrs = {"name": f"robot/{name}/{k}"}
            attrs.update(_pose_attrs(col.find("origin")))
            if mesh is not None:
                file = Path(mesh.get("filename")).name
                mesh_name = Path(file).stem
                if mesh_name not in meshes:
                    ET.SubElement(assets, "mesh", name=mesh_name, file=str(mesh_dir / file))
                    meshes.add(mesh_name)
                attrs.update(type="mesh", mesh=mesh_name, rgba=rgba)
            elif box is not None:
                # Finger boxes collide but are drawn by the finger mesh below: hidden group 3.
                attrs.update(type="box", size=_fmt(_floats(box.get("size")) / 2), group="3",
                             rgba="0.2 0.2 0.2 1")
                if finger and k == 3:  # the rubber tip that grasps
                    attrs.update(condim="4", friction=f"{PAD_FRICTION} 0.02 0.0001",
                                 solref="0.004 1", priority="1")
            ET.SubElement(body, "geom", attrs)
        if finger:
            # The URDF's finger collision is boxes; the STL is used for the picture only.
            if "finger" not in meshes:
                ET.SubElement(assets, "mesh", name="finger", file=str(mesh_dir / "finger.stl"))
                meshes.add("finger")
            vis = {"name": f"robot/{name}/visual", "type": "mesh", "mesh": "finger", "rgba": rgba,
                   "contype": "0", "conaffinity": "0"}
            if name == "panda_rightfinger":
                vis["quat"] = _fmt(matrix_to_quat(rpy_to_matrix(np.array([0, 0, np.pi]))))
            ET.SubElement(body, "geom", vis)

    def add_inertial(body: ET.Element, link: ET.Element) -> None:
        inertial = link.find("inertial")
        if inertial is None:
            return
        mass = float(inertial.find("mass").get("value"))
        if mass <= 0:
            return
        i = inertial.find("inertia")
        full = [float(i.get(k)) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")]
        ET.SubElement(body, "inertial", pos=_fmt(_floats(inertial.find("origin").get("xyz"))),
                      mass=_fmt([mass]), fullinertia=_fmt(full))

    def build(parent_el: ET.Element, link_name: str) -> None:
        for j in children.get(link_name, []):
            child = j.find("child").get("link")
            attrs = {"name": child}
            attrs.update(_pose_attrs(j.find("origin")))
            body = ET.SubElement(parent_el, "body", attrs)
            if child != "panda_link0":
                body.set("gravcomp", "1")  # measured: 12 mm static error without it
            jtype = j.get("type")
            if jtype in ("revolute", "prismatic"):
                lim = j.find("limit")
                jattrs = {
                    "name": j.get("name"),
                    "type": "hinge" if jtype == "revolute" else "slide",
                    "axis": _fmt(_floats(j.find("axis").get("xyz"))),
                    "range": f"{lim.get('lower')} {lim.get('upper')}",
                }
                if jtype == "revolute":
                    jattrs.update(armature="0.1", damping="1")
                else:
                    jattrs.update(armature="0.01", damping="0.3")
                ET.SubElement(body, "joint", jattrs)
            add_inertial(body, links[child])
            add_geoms(body, links[child])
            if child == "panda_hand":
                ET.SubElement(body, "site", name="tcp", pos="0 0 0.1034", size="0.005", group="4")
                if wrist_camera is not None:
                    ET.SubElement(body, "camera", wrist_camera)
            build(body, child)

    base = ET.Element("body", name="panda_link0", pos="0 0 0")
    add_inertial(base, links["panda_link0"])
    add_geoms(base, links["panda_link0"])
    build(base, "panda_link0")

    extra = ET.Element("extra")
    act = ET.SubElement(extra, "actuator")
    limits = {j.get("name"): j.find("limit") for j in joints if j.find("limit") is not None}
    for name, kp in zip(ARM_JOINTS, ARM_KP):
        lim = limits[name]
        # `general` with affine bias: force = kp * ctrl - kp * q - kv * qdot (a PD position servo);
        # without biastype="affine" biasprm is ignored and the arm collapses (measured on this setup).
        ET.SubElement(act, "general", name=f"act_{name}", joint=name, gaintype="fixed",
                      biastype="affine", gainprm=_fmt([kp]), biasprm=_fmt([0, -kp, -kp / 10]),
                      ctrlrange=f"{lim.get('lower')} {lim.get('upper')}", ctrllimited="true",
                      forcerange=f"-{lim.get('effort')} {lim.get('effort')}", forcelimited="true")
    ET.SubElement(act, "general", name="act_gripper", tendon="split", gaintype="fixed",
                  biastype="affine", gainprm=_fmt([GRIPPER_KP]),
                  biasprm=_fmt([0, -GRIPPER_KP, -GRIPPER_KV]), ctrlrange=f"0 {FINGER_MAX}",
                  ctrllimited="true", forcerange="-100 100", forcelimited="true")
    tendon = ET.SubElement(extra, "tendon")
    fixed = ET.SubElement(tendon, "fixed", name="split")
    for fj in FINGER_JOINTS:
        ET.SubElement(fixed, "joint", joint=fj, coef="0.5")
    eq = ET.SubElement(extra, "equality")
    ET.SubElement(eq, "joint", joint1=FINGER_JOINTS[0], joint2=FINGER_JOINTS[1],
                  polycoef="0 1 0 0 0", solimp="0.95 0.99 0.001", solref="0.005 1")
    contact = ET.SubElement(extra, "contact")
    for a, b in srdf_disabled_pairs():
        ET.SubElement(contact, "exclude", body1=a, body2=b)

    def inner(el: ET.Element) -> str:
        return "".join(ET.tostring(c, encoding="unicode") for c in el)

    return (inner(assets), ET.tostring(base, encoding="unicode"),
            "".join(f"<{c.tag}>{inner(c)}</{c.tag}>" for c in extra))


def rot6d(mat: np.ndarray) -> np.ndarray:
    """First two columns of a rotation matrix, column-major: (r00, r10, r20, r01, r11, r21)."""
    mat = np.asarray(mat)
    return np.concatenate([mat[..., :, 0], mat[..., :, 1]], axis=-1)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """Gram-Schmidt on the two columns (Zhou et al. 2019); tolerates a non-orthonormal input."""
    r6 = np.asarray(r6, np.float64)
    a, b = r6[:3], r6[3:6]
    x = a / max(np.linalg.norm(a), 1e-9)
    b = b - np.dot(x, b) * x
    y = b / max(np.linalg.norm(b), 1e-9)
    return np.stack([x, y, np.cross(x, y)], axis=1)


@dataclass
class IKResult:
    q: np.ndarray
    pos_error: float  # m
    rot_error: float  # rad
    converged: bool


class PandaKinematics:
    """Pinocchio model of the arm with the fingers locked: FK and damped-least-squares IK of the TCP."""

    def __init__(self, damping: float = 1e-2):
        import pinocchio as pin  # loaded with the first kinematics, not when the CLI imports sim

        self._pin = pin
        full = pin.buildModelFromUrdf(str(urdf_path()))
        lock = [full.getJointId(n) for n in FINGER_JOINTS]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full))
        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        if tuple(names) != ARM_JOINTS:
            raise RuntimeError(f"reduced Panda model has joints {names}, expected {list(ARM_JOINTS)}")
        self.data = self.model.createData()
        self.frame = self.model.getFrameId(TCP_FRAME)
        self.lower = np.array(self.model.lowerPositionLimit)
        self.upper = np.array(self.model.upperPositionLimit)
        self.damping = damping

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and rotation (3, 3) in the base frame."""
        pin = self._pin
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, np.float64))
        pose = self.data.oMf[self.frame]
        return pose.translation.copy(), pose.rotation.copy()

    def ik(self, pos: np.ndarray, rot: np.ndarray, q0: np.ndarray, iters: int = 100,
           tol: float = 1e-5, posture: np.ndarray | None = None, posture_gain: float = 0.02) -> IKResult:
        """Damped least squares on the log6 error, warm-started at q0, clamped to the joint limits.

        posture: a preferred configuration pulled toward in the Jacobian's null space, which keeps
        the redundant 7th degree of freedom from drifting over an episode.
        """
        pin = self._pin
        target = pin.SE3(np.asarray(rot, np.float64), np.asarray(pos, np.float64))
        q = np.clip(np.asarray(q0, np.float64).copy(), self.lower, self.upper)
        eye6 = np.eye(6)
        err = np.full(6, np.inf)
        for _ in range(iters):
            pin.framesForwardKinematics(self.model, self.data, q)
            cur_to_target = self.data.oMf[self.frame].actInv(target)
            err = pin.log6(cur_to_target).vector  # (6,) local frame: linear then angular
            if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < tol * 10:
                break
            jac = pin.computeFrameJacobian(self.model, self.data, q, self.frame)  # (6, 7) LOCAL
            jac = pin.Jlog6(cur_to_target.inverse()) @ jac
            jjt = jac @ jac.T + self.damping**2 * eye6
            dq = jac.T @ np.linalg.solve(jjt, err)
            if posture is not None:
                null = np.eye(7) - jac.T @ np.linalg.solve(jjt, jac)
                dq += null @ (posture_gain * (posture - q))
            q = np.clip(pin.integrate(self.model, q, dq), self.lower, self.upper)
        pos_err, rot_err = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
        return IKResult(q=q, pos_error=pos_err, rot_error=rot_err,
                        converged=pos_err < 1e-3 and rot_err < 1e-2)
