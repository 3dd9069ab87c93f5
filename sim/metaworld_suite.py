"""Meta-World v3 (metaworld 3.1.1) as a task suite of geosem: its 50 Sawyer tasks under the names
`metaworld/<task>` (e.g. metaworld/pick-place-v3), with the task sets metaworld/mt10 and
metaworld/mt50, collected, evaluated and deployed through the same loop as our own tasks.

    env = make_env("metaworld/pick-place-v3", resolution=64)   # sim.env.make_env
    obs = env.reset(seed)            # the layout follows the seed (Meta-World's own seeding)
    obs, done, info = env.step(a)    # a (4,): Meta-World's own action (schema.METAWORLD)

- Cameras (the schema's two): `third` is Meta-World's corner2 placed where LeRobot puts it
  (position (0.75, 0.075, 0.7)) and turned 180 degrees about its optical axis, which is the
  upright image LeRobot gets by flipping corner2's; `wrist` is gripperPOV, on the hand.
- Classes (schema.METAWORLD_CLASS_NAMES): every geom by the root body it hangs from: the world's
  own geoms are background, the table and its retaining wall are table, the Sawyer and its mocap
  are robot, every other body (what a task moves or works on: puck, drawer, door, button box, ...)
  is object, with the root body's id as its instance. The goal marker (the site "goal", drawn by
  MuJoCo) is goal.
- State (what a policy may see): ee_pos, the hand's position in the world frame (Meta-World's
  tcp_center, m), and gripper_opening, the distance between the finger pads (m, clipped at 0.1 as
  Meta-World's own observation clips it). Object poses and the goal stay inside the environment,
  for the expert (metaworld.policies) alone.
- Seeding: env.seed(seed) with seeded_rand_vec, then reset(): the layout is drawn from the
  environment's own generator, never from numpy's global state.
- Success: Meta-World's info["success"], within its own step cap (max_path_length, 500 steps);
  an episode ends at the first successful step.
- Rendering: no shadows and no multisampling (a frame costs 9-11 ms instead of 95-150 ms).
"""

from __future__ import annotations

import warnings

import numpy as np

from geosem_common import schema
from sim.camera import CameraRig

PREFIX = "metaworld/"
MAX_STEPS = 500  # Meta-World's max_path_length
THIRD_POSITION = (0.75, 0.075, 0.7)  # LeRobot's corner2
CAMERA_OF = {"third": "corner2", "wrist": "gripperPOV"}
TABLE_ROOTS = ("tablelink", "RetainingWall")
ROBOT_ROOTS = ("base", "mocap")
GRIPPER_CLIP = 0.1  # m: Meta-World's observation clips the pads' distance at 0.1 m

# The 50 tasks: (instruction, DP3's difficulty group). The sentences are ours, written from
# Meta-World's own task descriptions; the groups are those DP3 (arXiv 2403.03954) reports by.
TASKS: dict[str, tuple[str, str]] = {
    "assembly-v3": ("pick up the nut and place it onto the peg", "hard"),
    "basketball-v3": ("dunk the basketball into the basket", "medium"),
    "bin-picking-v3": ("grasp the puck from one bin and place it into the other bin", "medium"),
    "box-close-v3": ("grasp the cover and close the box with it", "medium"),
    "button-press-topdown-v3": ("press the button from the top", "easy"),
    "button-press-topdown-wall-v3": ("press the button behind the wall from the top", "easy"),
    "button-press-v3": ("press the button", "easy"),
    "button-press-wall-v3": ("press the button behind the wall", "easy"),
    "coffee-button-v3": ("push the button on the coffee machine", "easy"),
    "coffee-pull-v3": ("pull the mug from the coffee machine", "medium"),
    "coffee-push-v3": ("push the mug under the coffee machine", "medium"),
    "dial-turn-v3": ("rotate the dial 180 degrees", "easy"),
    "disassemble-v3": ("pick the nut off the peg", "very hard"),
    "door-close-v3": ("close the door with its revolving joint", "easy"),
    "door-lock-v3": ("lock the door by rotating the lock clockwise", "easy"),
    "door-open-v3": ("open the door with its revolving joint", "easy"),
    "door-unlock-v3": ("unlock the door by rotating the lock counter-clockwise", "easy"),
    "drawer-close-v3": ("push the drawer closed", "easy"),
    "drawer-open-v3": ("open the drawer", "easy"),
    "faucet-close-v3": ("rotate the faucet clockwise", "easy"),
    "faucet-open-v3": ("rotate the faucet counter-clockwise", "easy"),
    "hammer-v3": ("hammer the screw on the wall", "medium"),
    "hand-insert-v3": ("insert the gripper into the hole", "hard"),
    "handle-press-side-v3": ("press the handle down sideways", "easy"),
    "handle-press-v3": ("press the handle down", "easy"),
    "handle-pull-side-v3": ("pull the handle up sideways", "easy"),
    "handle-pull-v3": ("pull the handle up", "easy"),
    "lever-pull-v3": ("pull the lever down 90 degrees", "easy"),
    "peg-insert-side-v3": ("insert the peg sideways into the hole", "medium"),
    "peg-unplug-side-v3": ("unplug the peg sideways", "easy"),
    "pick-out-of-hole-v3": ("pick up the puck out of the hole", "hard"),
    "pick-place-v3": ("pick up the puck and place it at the goal", "hard"),
    "pick-place-wall-v3": ("pick up the puck and place it at the goal behind the wall", "very hard"),
    "plate-slide-back-side-v3": ("slide the plate back sideways into the cabinet", "easy"),
    "plate-slide-back-v3": ("slide the plate back into the cabinet", "easy"),
    "plate-slide-side-v3": ("slide the plate sideways into the cabinet", "easy"),
    "plate-slide-v3": ("slide the plate into the cabinet", "easy"),
    "push-back-v3": ("push the puck back to the goal", "hard"),
    "push-v3": ("push the puck to the goal", "hard"),
    "push-wall-v3": ("push the puck to the goal behind the wall", "medium"),
    "reach-v3": ("reach the goal position", "easy"),
    "reach-wall-v3": ("reach the goal position behind the wall", "easy"),
    "shelf-place-v3": ("pick up the puck and place it onto the shelf", "very hard"),
    "soccer-v3": ("kick the ball into the goal", "medium"),
    "stick-pull-v3": ("grasp the stick and pull the box with it", "very hard"),
    "stick-push-v3": ("grasp the stick and push the box with it", "very hard"),
    "sweep-into-v3": ("sweep the puck into the hole", "medium"),
    "sweep-v3": ("sweep the puck off the table", "medium"),
    "window-close-v3": ("push the window closed", "easy"),
    "window-open-v3": ("push the window open", "easy"),
}
GROUPS = ("easy", "medium", "hard", "very hard")
MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")
TASK_SETS = {"mt10": MT10, "mt50": tuple(sorted(TASKS))}


def is_metaworld(task: str) -> bool:
    return task.startswith(PREFIX)


def task_names() -> list[str]:
    """Every Meta-World task under its geosem name."""
    return [PREFIX + t for t in sorted(TASKS)]


def expand(name: str) -> list[str]:
    """A task or task set's geosem name -> the geosem names of its tasks (ValueError if unknown)."""
    inner = name[len(PREFIX):] if is_metaworld(name) else name
    if inner in TASK_SETS:
        return [PREFIX + t for t in TASK_SETS[inner]]
    if is_metaworld(name) and inner in TASKS:
        return [name]
    raise ValueError(f"unknown Meta-World task {name!r}; expected {PREFIX}<task> (see `geosem collect --list`) "
                     f"or one of {', '.join(PREFIX + s for s in TASK_SETS)}")


def group_of(task: str) -> str:
    return TASKS[task[len(PREFIX):]][1]


def _require_metaworld():
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as e:  # an install without the extra
        raise RuntimeError(f"Meta-World tasks need the metaworld package ({e}); run `make setup`") from None
    return ALL_V3_ENVIRONMENTS, ENV_POLICY_MAP


def class_tables(model) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(geom class, geom instance, site class, site instance) of a Meta-World model (module docstring)."""
    ids = {n: i for i, n in enumerate(schema.METAWORLD_CLASS_NAMES)}

    def of_body(body: int) -> tuple[int, int]:
        root = int(model.body_rootid[body])
        name = model.body(root).name
        if root == 0:
            return ids["background"], -1
        if name in TABLE_ROOTS:
            return ids["table"], -1
        if name in ROBOT_ROOTS:
            return ids["robot"], -1
        return ids["object"], root

    geoms = [of_body(int(model.geom_bodyid[g])) for g in range(model.ngeom)]
    sites = [(ids["goal"], -1) if model.site(s).name == "goal" else of_body(int(model.site_bodyid[s]))
             for s in range(model.nsite)]
    return (np.array([c for c, _ in geoms], np.uint8), np.array([i for _, i in geoms], np.int16),
            np.array([c for c, _ in sites], np.uint8), np.array([i for _, i in sites], np.int16))


class MetaWorldEnv:
    """One Meta-World v3 task behind sim.env's interface (reset, step, observation, expert)."""

    suite = schema.METAWORLD
    max_steps = MAX_STEPS
    control_hz = schema.METAWORLD.control_hz

    def __init__(self, config):
        import mujoco

        envs, policies = _require_metaworld()
        self._mj = mujoco
        self.config = config
        self.name = config.task[len(PREFIX):]
        env = envs[self.name](render_mode=None)
        env._partially_observable = False  # the expert reads the goal from the vector; the policy never sees it
        # the observation space (a cached property) was built with the goal hidden, and step() clips to it
        env.__dict__.pop("sawyer_observation_space", None)
        env._set_task_called = True
        env._freeze_rand_vec = False  # a new layout at every reset ...
        env.seeded_rand_vec = True  # ... drawn from env.np_random, which env.seed() sets
        self.env, self.model, self.data = env, env.model, env.data
        self._policy_cls = policies[self.name]
        m = self.model
        third = m.camera(CAMERA_OF["third"]).id
        m.cam_pos[third] = THIRD_POSITION
        turned = np.empty(4)
        mujoco.mju_mulQuat(turned, m.cam_quat[third].copy(), np.array([0.0, 0.0, 0.0, 1.0]))
        m.cam_quat[third] = turned
        m.vis.quality.offsamples = 0
        m.light_castshadow[:] = 0
        self.rig = CameraRig(config.resolution, tuple(CAMERA_OF[c] for c in config.cameras))
        gc, gi, sc, si = class_tables(m)
        self.rig.set_model(m, gc, gi, sc, si)
        self.episode = None  # the seed of the current episode
        self._raw = None
        self._success = False
        self.t = 0

    @property
    def instruction(self) -> str:
        return TASKS[self.name][0]

    @property
    def action_dim(self) -> int:
        return self.suite.action_dim

    @property
    def intrinsics(self) -> dict[str, np.ndarray]:
        return {c: self.rig.intrinsics(CAMERA_OF[c]) for c in self.config.cameras}

    def reset(self, seed: int) -> dict:
        self.env.seed(int(seed))
        self._raw, _ = self.env.reset()
        self._mj.mj_forward(self.model, self.data)  # camera poses and images of the state reset left
        self.episode, self.t, self._success = int(seed), 0, False
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[dict, bool, dict]:
        if self.episode is None:
            raise RuntimeError("call reset(seed) before using the environment")
        action = np.asarray(action, np.float64).reshape(-1)
        if action.shape != (self.action_dim,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be {self.action_dim} finite numbers, got shape {action.shape}")
        self._raw, _, _, _, info = self.env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
        self._mj.mj_forward(self.model, self.data)  # mj_step leaves positions one substep behind
        self.t += 1
        self._success = bool(info["success"])
        return self.observation(), self._success or self.t >= self.max_steps, {"success": self._success, "t": self.t}

    def success(self) -> bool:
        return self._success

    def state(self) -> dict[str, np.ndarray]:
        return {"ee_pos": np.asarray(self._raw[:3], np.float32),
                "gripper_opening": np.array([self._raw[3] * GRIPPER_CLIP], np.float32)}

    def observation(self) -> dict:
        obs: dict = {}
        maps = any(m in self.config.modalities for m in ("depth", "seg", "instance"))
        for cam in self.config.cameras:
            frames = self.rig.render(self.data, CAMERA_OF[cam], rgb=True, maps=maps)
            for mod in self.config.modalities:
                obs[f"{cam}_{mod}"] = frames[mod]
            obs[f"{cam}_extrinsics"] = self.rig.extrinsics(self.data, CAMERA_OF[cam]).astype(np.float32)
        obs.update(self.state())
        obs["instruction"] = self.instruction
        return obs

    def expert(self) -> "MetaWorldExpert":
        """Meta-World's scripted policy for this task (privileged: it reads object poses and the goal)."""
        return MetaWorldExpert(self)

    def watch(self) -> "NoWatch":
        return NoWatch()

    def close(self) -> None:
        self.rig.close()
        self.env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class MetaWorldExpert:
    """metaworld.policies' expert, on the environment's full state vector."""

    def __init__(self, env: MetaWorldEnv):
        # metaworld.policies warns at every step that its gains exceed the action's range (it clips)
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
        self.env = env
        self.policy = env._policy_cls()

    def reset(self) -> None:
        self.policy = self.env._policy_cls()

    def act(self, obs: dict) -> np.ndarray:
        return np.clip(self.policy.get_action(self.env._raw), -1.0, 1.0).astype(np.float32)[None]


class NoWatch:
    """Meta-World's tasks say only whether they succeeded: a failed episode reached the step cap."""

    close_offset = None

    def update(self, env, action) -> None:
        pass

    def classify(self, env, diverged: bool = False):
        from sim.outcome import Reason

        return Reason.DIVERGED if diverged else Reason.TIMEOUT
