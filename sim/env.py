"""The environment loop: one 10 Hz control step = IK of the TCP target + 50 physics steps of 2 ms.

    env = make_env("easy-pick", scene="base", resolution=DEFAULT_RESOLUTION)
    obs = env.reset(seed)
    obs, done, info = env.step(action)     # action (ACTION_DIM,) in schema.ACTION_CONVENTION

Observations follow the policy protocol (geosem_common/policy.py): the dataset keys of one step
without the time axis, plus "instruction".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geosem_common.schema import (ACTION_DIM, CAMERAS, DEFAULT_RESOLUTION, GEOSEM, IMAGE_MODALITIES,
                                  MAX_RESOLUTION, MIN_RESOLUTION)
from sim import scene as S
from sim.camera import CameraRig
from sim.experts import check_detour, make_expert
from sim.robot import FINGER_MAX, HOME_QPOS, PandaKinematics, rot6d, rot6d_to_matrix
from sim.metaworld_suite import is_metaworld
from sim.tasks import TASKS, Episode, check_scene, check_task, inside_container, sample_episode

CONTROL_HZ = 10.0
PHYSICS_DT = 0.002
SUBSTEPS = int(round(1.0 / (CONTROL_HZ * PHYSICS_DT)))  # 50
# Panda joint speed limits (URDF, rad/s). MuJoCo does not enforce them (measured on this setup), so
# the targets are clipped to what the real arm could reach in one control step.
JOINT_SPEED = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
SETTLE_STEPS = 100  # 0.2 s of physics at reset so objects rest on the mat before step 0


class SimulationDiverged(RuntimeError):
    """The physics state became non-finite (or MuJoCo reset it after a bad acceleration)."""


def check_resolution(resolution: int) -> int:
    """The resolution itself, or a ValueError: the renderer draws squares of 16 to 512 pixels."""
    if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution ({resolution}) must be between {MIN_RESOLUTION} and {MAX_RESOLUTION} pixels")
    return resolution


@dataclass
class EnvConfig:
    task: str
    scene: str = "base"
    resolution: int = DEFAULT_RESOLUTION
    cameras: tuple[str, ...] = CAMERAS
    # Image modalities to render each step ("rgb", "depth", "seg", "instance"); extrinsics are
    # always included. Dropping depth/seg/instance skips the second render pass.
    modalities: tuple[str, ...] = ("rgb", "depth", "seg", "instance")
    # The scripted expert's approach detour (m; sim/experts.py): 0 approaches straight from above.
    expert_detour: float = 0.0

    def __post_init__(self):
        check_task(self.task)
        check_detour(self.expert_detour, self.task)
        check_scene(self.scene)
        if is_metaworld(self.task) and self.scene != "base":
            raise ValueError(f"{self.task} has one scene, base (got {self.scene!r})")
        check_resolution(self.resolution)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad or not self.cameras:
            raise ValueError(f"cameras {list(self.cameras)} must be a non-empty subset of {list(CAMERAS)}")
        bad = [m for m in self.modalities if m not in IMAGE_MODALITIES or m == "extrinsics"]
        if bad or "rgb" not in self.modalities:
            raise ValueError(f"modalities {list(self.modalities)} must include rgb and be among "
                             f"rgb, depth, seg, instance")


class PandaEnv:
    """A task of the suite in MuJoCo; rebuilds its scene at every reset."""

    suite = GEOSEM
    action_dim = ACTION_DIM

    def __init__(self, config: EnvConfig):
        import mujoco  # lazily: the CLI and the task listing import this module without a renderer

        self._mj = mujoco
        self.config = config
        self.spec = TASKS[config.task]
        self.kin = PandaKinematics()
        self.rig = CameraRig(config.resolution, config.cameras)
        self.model = None
        self.data = None
        self.episode: Episode | None = None
        self.t = 0

    # --- episode -------------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        self._require_episode()
        return self.episode.instruction

    @property
    def max_steps(self) -> int:
        return self.spec.max_steps

    @property
    def intrinsics(self) -> dict[str, np.ndarray]:
        self._require_episode()
        return {c: self.rig.intrinsics(c) for c in self.config.cameras}

    def reset(self, seed: int) -> dict:
        mj = self._mj
        self.episode = sample_episode(self.config.task, self.config.scene, int(seed))
        xml = S.scene_mjcf(self.episode.layout)
        self.model = mj.MjModel.from_xml_string(xml)
        self.data = mj.MjData(self.model)
        mj.mj_resetDataKeyframe(self.model, self.data, 0)
        self.geom_class, self.geom_instance = S.class_lookup(self.model, self.episode.layout)
        self.rig.set_model(self.model, self.geom_class, self.geom_instance)
        self._arm_qadr = np.array([self.model.joint(f"panda_joint{i}").qposadr[0] for i in range(1, 8)])
        self._finger_qadr = np.array([self.model.joint(n).qposadr[0]
                                      for n in ("panda_finger_joint1", "panda_finger_joint2")])
        self._tcp = self.model.site("tcp").id
        self._finger_bodies = {self.model.body(n).id for n in ("panda_leftfinger", "panda_rightfinger")}
        self._obj_bodies = [self.model.body(f"obj{i}").id for i in range(len(self.episode.layout.objects))]
        self.q_target = HOME_QPOS.copy()
        self.gripper_cmd = 0.0
        mj.mj_step(self.model, self.data, SETTLE_STEPS)
        mj.mj_forward(self.model, self.data)  # positions of the settled state (see _simulate)
        self._check_finite()
        self.t = 0
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[dict, bool, dict]:
        """Apply one action for 0.1 s; done when the task succeeds or the step limit is reached."""
        self._require_episode()
        action = np.asarray(action, np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be {ACTION_DIM} finite numbers, got shape {action.shape}")
        pos, rot = action[:3], rot6d_to_matrix(action[3:9])
        posture = HOME_QPOS.copy()
        posture[6] = self.q_target[6]  # leave the wrist roll to the task
        ik = self.kin.ik(pos, rot, self.q_target, iters=50, posture=posture)
        step_max = JOINT_SPEED / CONTROL_HZ
        q_next = self.q_target + np.clip(ik.q - self.q_target, -step_max, step_max)
        self.gripper_cmd = 1.0 if action[9] >= 0.5 else 0.0
        self._simulate(self.q_target, q_next)
        self.q_target = q_next
        self.t += 1
        success = self.success()
        done = success or self.t >= self.max_steps
        info = {"success": success, "t": self.t, "ik_pos_error": ik.pos_error, "ik_converged": ik.converged}
        return self.observation(), done, info

    def _simulate(self, q_from: np.ndarray, q_to: np.ndarray) -> None:
        """Interpolate the joint targets linearly over the substeps (no 10 Hz steps in the torques)."""
        mj, m, d = self._mj, self.model, self.data
        d.ctrl[7] = FINGER_MAX * (1.0 - self.gripper_cmd)
        for k in range(1, SUBSTEPS + 1):
            d.ctrl[:7] = q_from + (q_to - q_from) * (k / SUBSTEPS)
            mj.mj_step(m, d)
        # mj_step computes positions, contacts and camera poses before it integrates: without
        # this, the observation's TCP pose, images and contacts would be those of one substep
        # (2 ms) before its joint positions (measured: up to 0.5 mm of TCP position).
        mj.mj_forward(m, d)
        self._check_finite()

    def _check_finite(self) -> None:
        d = self.data
        w = self._mj.mjtWarning
        # MuJoCo resets the state itself when it meets a non-finite value and counts a warning.
        bad = sum(int(d.warning[k].number) for k in (w.mjWARN_BADQPOS, w.mjWARN_BADQVEL, w.mjWARN_BADQACC))
        if bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise SimulationDiverged(f"simulation diverged at step {self.t} of seed {self.episode.seed}")

    # --- state ---------------------------------------------------------------------------------
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return d.site_xpos[self._tcp].copy(), d.site_xmat[self._tcp].reshape(3, 3).copy()

    def object_pos(self, i: int) -> np.ndarray:
        return self.data.xpos[self._obj_bodies[i]].copy()

    def object_mat(self, i: int) -> np.ndarray:
        return self.data.xmat[self._obj_bodies[i]].reshape(3, 3).copy()

    def gripper_opening(self) -> float:
        return float(self.data.qpos[self._finger_qadr].sum())

    def touching_fingers(self, i: int) -> bool:
        """Object i is in contact with a finger (held, or being pushed)."""
        m, d = self.model, self.data
        body = self._obj_bodies[i]
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if (b1 == body and b2 in self._finger_bodies) or (b2 == body and b1 in self._finger_bodies):
                return True
        return False

    def in_container(self, obj: int, container: int) -> bool:
        return inside_container(self.object_pos(obj), self.object_pos(container)) and not self.touching_fingers(obj)

    def object_table(self) -> list[dict]:
        """Per object of the layout, in order: its kind, colour name, the colour's RGB and its
        MuJoCo body id (the instance id its pixels carry): what a recorded episode keeps of its
        layout (data/demo_i attrs "objects"), so training can tell its objects apart by pixel."""
        self._require_episode()
        return [{"kind": o.kind, "color": o.color, "rgb": [float(c) for c in S.COLORS[o.color]], "body": int(b)}
                for o, b in zip(self.episode.layout.objects, self._obj_bodies)]

    def goals_met(self) -> tuple[int, int] | None:
        """(goals whose object lies in its container now, goals), or None for a pour (its success
        counts balls, not goals)."""
        self._require_episode()
        ep = self.episode
        if ep.cup is not None:
            return None
        return sum(self.in_container(g.obj, g.container) for g in ep.goals), len(ep.goals)

    def balls_in_bowl(self) -> int:
        ep = self.episode
        bowl = [i for i, o in enumerate(ep.layout.objects) if o.kind == "bowl"][0]
        bowl_pos = self.object_pos(bowl)
        return sum(inside_container(self.object_pos(b), bowl_pos) for b in ep.balls)

    def success(self) -> bool:
        self._require_episode()
        ep = self.episode
        if ep.cup is not None:
            return self.balls_in_bowl() >= ep.min_balls
        # every goal met, and in multi-pick no other object in the bowl
        if not all(self.in_container(g.obj, g.container) for g in ep.goals):
            return False
        if ep.task == "multi-pick":
            bowl = ep.goals[0].container
            others = [i for i, o in enumerate(ep.layout.objects) if o.kind != "bowl" and i != ep.goals[0].obj]
            return not any(inside_container(self.object_pos(i), self.object_pos(bowl)) for i in others)
        return True

    def state(self) -> dict[str, np.ndarray]:
        pos, rot = self.tcp_pose()
        return {
            "joint_pos": self.data.qpos[self._arm_qadr].astype(np.float32),
            "gripper_opening": np.array([self.gripper_opening()], np.float32),
            "ee_pos": pos.astype(np.float32),
            "ee_rot6d": rot6d(rot).astype(np.float32),
        }

    def observation(self) -> dict:
        obs: dict = {}
        maps = any(m in self.config.modalities for m in ("depth", "seg", "instance"))
        for cam in self.config.cameras:
            frames = self.rig.render(self.data, cam, rgb=True, maps=maps)
            for mod in self.config.modalities:
                obs[f"{cam}_{mod}"] = frames[mod]
            obs[f"{cam}_extrinsics"] = self.rig.extrinsics(self.data, cam).astype(np.float32)
        obs.update(self.state())
        obs["instruction"] = self.episode.instruction
        return obs

    def watch(self):
        """What the episode loop keeps of the objects, to say why an episode failed (sim.outcome)."""
        from sim.outcome import EpisodeWatch

        return EpisodeWatch.start(self)

    def expert(self):
        """The scripted expert for the current episode (privileged: it reads the simulator state)."""
        self._require_episode()
        return make_expert(self)

    def _require_episode(self) -> None:
        if self.episode is None:
            raise RuntimeError("call reset(seed) before using the environment")

    def close(self) -> None:
        self.rig.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_env(task: str, scene: str = "base", resolution: int = DEFAULT_RESOLUTION,
             cameras: tuple[str, ...] = CAMERAS,
             modalities: tuple[str, ...] = ("rgb", "depth", "seg", "instance"), expert_detour: float = 0.0):
    """A PandaEnv for our tasks, a MetaWorldEnv (sim/metaworld_suite.py) for metaworld/<task>."""
    config = EnvConfig(task, scene, resolution, tuple(cameras), tuple(modalities), expert_detour)
    if is_metaworld(task):
        from sim.metaworld_suite import MetaWorldEnv

        return MetaWorldEnv(config)
    return PandaEnv(config)
