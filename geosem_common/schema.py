"""The dataset schema: written once by `sim` (collect), read by `model` (train, probe) and by eval.

Layout (HDF5, the robomimic / LIBERO convention, read by robomimic's own dataset code)::

    /data                               attrs: see DATASET_ATTRS and ROBOMIMIC_ATTRS
    /data/demo_<i>                      attrs: see EPISODE_ATTRS
    /data/demo_<i>/actions              (T, ACTION_DIM) float32   see ACTION_CONVENTION
    /data/demo_<i>/rewards              (T,) float32              sparse: 1 on the step that succeeds
    /data/demo_<i>/dones                (T,) uint8                1 on the last step
    /data/demo_<i>/obs/<key>            see obs_keys(cameras)
    /mask/train, /mask/valid            demo names (bytes): robomimic's filter keys, a fixed split

Per camera ``c`` (``third`` = fixed third-person, ``wrist`` = on the hand), per step:

    <c>_rgb         (T, H, W, 3) uint8
    <c>_depth       (T, H, W, 1) float32  metres along the optical axis, clipped to DEPTH_RANGE;
                                          (T, H, W) in version 1 files, which stay readable:
                                          read it through depth_frames()
    <c>_seg         (T, H, W)    uint8    semantic class id, an index into the class table
    <c>_instance    (T, H, W)    int16    instance id (MuJoCo body id of the object, -1 for none)
    <c>_extrinsics  (T, 4, 4)    float32  camera-to-base transform (OpenCV camera axes:
                                          x right, y down, z forward)

Robot state, per step:

    joint_pos       (T, 7)  float32  rad, Panda joints 1..7
    gripper_opening (T, 1)  float32  m, distance between the finger pads (0 .. 0.08)
    ee_pos          (T, 3)  float32  m, tool centre point in the robot base frame
    ee_rot6d        (T, 6)  float32  first two columns of the TCP rotation matrix, column-major

Step ``t`` holds the observation before action ``t`` is applied. Intrinsics are fixed per
camera and stored in the dataset attrs. The class table (id -> name) is stored with the data;
id 0 is always background.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# 2: depth with a channel axis, and robomimic's total, env_args, rewards and masks.
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)

CAMERAS = ("third", "wrist")

# Square camera images (px): the default when neither the user nor a checkpoint says otherwise,
# and the range the offscreen renderer supports (its framebuffer is MAX_RESOLUTION wide).
DEFAULT_RESOLUTION = 96
MIN_RESOLUTION, MAX_RESOLUTION = 16, 512

# Semantic classes. Fixed order so that ids mean the same in every dataset; the table is also
# written into each file and checked on read.
CLASS_NAMES: tuple[str, ...] = (
    "background",
    "table",
    "mat",
    "robot",
    "cube",
    "cylinder",
    "ball",
    "bowl",
    "cup",
)
CLASS_IDS = {name: i for i, name in enumerate(CLASS_NAMES)}
# The classes a task manipulates: what the policy must see to act (small next to the scene).
OBJECT_CLASSES = ("cube", "cylinder", "ball", "cup")
# The scene behind the task: what a new table, mat or room changes (the background augmentation).
BACKGROUND_CLASSES = ("background", "table", "mat")

# Depth clip range (m): the far value is what an empty background pixel reads.
DEPTH_RANGE = (0.01, 3.0)

# Action: end-effector target pose in the robot base frame + gripper command.
#   [0:3]  TCP target position (m)
#   [3:9]  TCP target rotation, 6D = first two columns of the rotation matrix (Zhou et al. 2019),
#          laid out as (r00, r10, r20, r01, r11, r21)
#   [9]    gripper command: 0 = open, 1 = closed (a policy's value is thresholded at 0.5)
ACTION_DIM = 10
ACTION_CONVENTION = (
    "absolute TCP target pose in the robot base frame: pos xyz (m), rot6d = first two columns "
    "of the rotation matrix (r00,r10,r20,r01,r11,r21), gripper (0 open, 1 closed); 10 Hz"
)

STATE_KEYS = ("joint_pos", "gripper_opening", "ee_pos", "ee_rot6d")
STATE_DIMS = {"joint_pos": 7, "gripper_opening": 1, "ee_pos": 3, "ee_rot6d": 6}
STATE_DIM = sum(STATE_DIMS.values())


@dataclass(frozen=True)
class Suite:
    """What differs between the task suites a dataset can come from: the action, the robot state,
    the class table and the control rate. Everything else in this schema (cameras, image keys,
    layout) is shared. A file names its suite in data.attrs["suite"]; a file without it is ours."""

    name: str
    action_dim: int
    action_convention: str
    state_dims: tuple[tuple[str, int], ...]  # (key, width) in state-vector order
    class_names: tuple[str, ...]
    control_hz: float
    object_classes: tuple[str, ...]  # what a task manipulates (OBJECT_CLASSES)
    background_classes: tuple[str, ...]  # the scene behind the task (BACKGROUND_CLASSES)
    gripper_action: int  # the action's gripper column (its last), closing above gripper_closed
    gripper_closed: float

    @property
    def state_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.state_dims)

    @property
    def state_dim(self) -> int:
        return sum(n for _, n in self.state_dims)


GEOSEM = Suite("geosem", ACTION_DIM, ACTION_CONVENTION, tuple(STATE_DIMS.items()), CLASS_NAMES, 10.0,
               OBJECT_CLASSES, BACKGROUND_CLASSES, 9, 0.5)
# Meta-World v3 (metaworld 3.1.1, sim/metaworld_suite.py): its own 4-D action, the hand's position and
# the gripper, one class for everything a task moves or works on and one for the goal marker.
METAWORLD_CLASS_NAMES = ("background", "table", "robot", "object", "goal")
METAWORLD = Suite(
    "metaworld", 4,
    "Meta-World's own action: hand xyz displacement in [-1, 1] (x 1 cm per step, world frame), gripper "
    "effort in [-1, 1] (1 closes); 80 Hz (5 physics substeps of 2.5 ms)",
    (("ee_pos", 3), ("gripper_opening", 1)), METAWORLD_CLASS_NAMES, 80.0, ("object",), ("background", "table"), 3, 0.0)
SUITES = {s.name: s for s in (GEOSEM, METAWORLD)}


def suite_of(attrs) -> Suite:
    """The suite a file's /data attributes name (ours when they name none)."""
    name = attrs.get("suite", GEOSEM.name)
    name = name.decode() if isinstance(name, bytes) else str(name)
    if name not in SUITES:
        raise SchemaError(f"unknown suite {name!r}; expected one of {', '.join(SUITES)}")
    return SUITES[name]


IMAGE_MODALITIES = ("rgb", "depth", "seg", "instance", "extrinsics")
_IMAGE_DTYPES = {
    "rgb": np.uint8,
    "depth": np.float32,
    "seg": np.uint8,
    "instance": np.int16,
    "extrinsics": np.float32,
}

DATASET_ATTRS = (
    "schema_version",  # int
    "cameras",  # json list of camera names
    "intrinsics",  # json {camera: [[fx,0,cx],[0,fy,cy],[0,0,1]]}
    "resolution",  # json [H, W]
    "class_names",  # json list, index = class id
    "control_hz",  # float
    "action_convention",  # str, ACTION_CONVENTION
    "action_dim",  # int
    "state_keys",  # json list
    "total_steps",  # int
)
# What robomimic reads beside them (version 2 on): its name for the step count, and the
# environment's description as JSON (see env_args()).
ROBOMIMIC_ATTRS = ("total", "env_args")
# robomimic's type codes name its own simulators (robosuite 1, gym 2, iGibson 3); this one is none.
ENV_TYPE = "geosem-mujoco"
VALID_FRACTION = 0.1  # share of demos in /mask/valid (robomimic's split_train_val default)
EPISODE_ATTRS = ("instruction", "seed", "task", "variant", "num_samples", "success")


def obs_keys(cameras=CAMERAS, suite: Suite = GEOSEM) -> dict[str, type]:
    """All observation keys of a complete dataset and their dtypes."""
    keys = {f"{c}_{m}": _IMAGE_DTYPES[m] for c in cameras for m in IMAGE_MODALITIES}
    keys.update({k: np.float32 for k in suite.state_keys})
    return keys


def state_vector(obs: dict, keys: tuple[str, ...] = STATE_KEYS) -> np.ndarray:
    """Concatenate the robot state in `keys` order (a suite's state_keys; ours by default):
    (..., state_dim) float32."""
    return np.concatenate([np.asarray(obs[k], np.float32) for k in keys], axis=-1)


def depth_frames(depth) -> np.ndarray:
    """A stored depth array (T, H, W, 1), or (T, H, W) from a version 1 file, as (T, H, W)."""
    depth = np.asarray(depth)
    return depth[..., 0] if depth.ndim == 4 and depth.shape[-1] == 1 else depth


def env_args(tasks, scenes, control_hz: float, cameras, resolution) -> str:
    """data.attrs["env_args"]: robomimic's env_meta (env_name, type, env_kwargs) as JSON."""
    tasks, scenes = sorted(set(tasks)), sorted(set(scenes))
    kwargs = {
        "task": tasks[0] if len(tasks) == 1 else tasks,
        "scene": scenes[0] if len(scenes) == 1 else scenes,
        "control_hz": float(control_hz),
        "cameras": list(cameras),
        "resolution": list(resolution),
        "camera_depths": True,
    }
    return json.dumps({"env_name": "+".join(tasks), "type": ENV_TYPE, "env_kwargs": kwargs})


def split_masks(num_demos: int) -> dict[str, list[str]]:
    """/mask/train and /mask/valid: a fixed tenth of the demos held out (at least one of two or
    more), the same for the same count, so that the same collection writes the same file."""
    order = np.random.default_rng(0).permutation(num_demos)
    n_valid = max(1, int(round(VALID_FRACTION * num_demos))) if num_demos >= 2 else 0
    valid = set(order[:n_valid].tolist())
    names = [f"demo_{i}" for i in range(num_demos)]
    return {"train": [n for i, n in enumerate(names) if i not in valid],
            "valid": [n for i, n in enumerate(names) if i in valid]}


class SchemaError(ValueError):
    """A dataset file does not match the schema; the message says what differs."""


def read_masks(f) -> dict[str, list[str]]:
    """The filter keys of an open dataset file: {"train": [demo names], "valid": [...], ...} from
    /mask (robomimic's split; none in a version 1 file). Raises OSError for a damaged mask."""
    masks = f.get("mask")
    if masks is None:
        return {}
    return {key: [n.decode() if isinstance(n, bytes) else str(n) for n in masks[key][()]]
            for key in masks if hasattr(masks[key], "shape")}


def masks_without_episode(masks: dict[str, list[str]], episodes) -> dict[str, list[str]]:
    """{filter key: the names it lists that are not episodes of the file} (keys that list none left out)."""
    present = set(episodes)
    missing = {key: [n for n in names if n not in present] for key, names in masks.items()}
    return {key: names for key, names in missing.items() if names}


@dataclass(frozen=True)
class DatasetInfo:
    path: Path
    schema_version: int
    cameras: tuple[str, ...]
    resolution: tuple[int, int]
    intrinsics: dict
    class_names: tuple[str, ...]
    control_hz: float
    action_dim: int
    episodes: tuple[str, ...]  # demo group names, sorted by index
    lengths: tuple[int, ...]
    has_depth: bool
    has_seg: bool
    suite: str = "geosem"  # a key of SUITES


def _demo_index(name: str) -> int:
    return int(name.split("_")[1])


def episode_names(data) -> list[str]:
    """The episode groups ("demo_<i>") of a file's /data group, in index order."""
    return sorted((k for k in data.keys() if k.startswith("demo_")), key=_demo_index)


def validate(path: str | Path, require: tuple[str, ...] = ()) -> DatasetInfo:
    """Check a dataset file against the schema and return its description.

    require: modalities that must be present ("depth", "seg", "instance", "rgb"); a missing one raises
    SchemaError naming it. Everything else in the schema must be present and well-typed.
    """
    import h5py

    path = Path(path)
    if path.is_dir():
        raise SchemaError(f"dataset {path} is a directory; expected a file written by `geosem collect` (.hdf5)")
    if not path.is_file():
        raise SchemaError(f"dataset {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SchemaError(f"{path} is not a readable HDF5 file ({e})") from None
    with f:
        if "data" not in f:
            raise SchemaError(f"{path} has no /data group: not a geosem dataset")
        data = f["data"]
        missing = [a for a in DATASET_ATTRS if a not in data.attrs]
        if missing:
            raise SchemaError(f"{path}: /data is missing attributes {missing} (incomplete file?)")
        version = int(data.attrs["schema_version"])
        if version not in READABLE_VERSIONS:
            raise SchemaError(f"{path}: schema version {version}, expected one of {list(READABLE_VERSIONS)}")
        cameras = tuple(json.loads(data.attrs["cameras"]))
        suite = suite_of(data.attrs)
        class_names = tuple(json.loads(data.attrs["class_names"]))
        if class_names != suite.class_names:
            raise SchemaError(f"{path}: class table {list(class_names)} != {list(suite.class_names)}")
        action_dim = int(data.attrs["action_dim"])
        if action_dim != suite.action_dim:
            raise SchemaError(f"{path}: action_dim {action_dim}, expected {suite.action_dim}")
        res = tuple(json.loads(data.attrs["resolution"]))
        episodes = episode_names(data)
        if not episodes:
            raise SchemaError(f"{path} holds no episodes")
        expected = obs_keys(cameras, suite)
        required = suite.state_keys + tuple(f"{c}_rgb" for c in cameras)
        lengths = []
        present = None  # keys present in every episode
        for name in episodes:
            g = data[name]
            miss = [a for a in EPISODE_ATTRS if a not in g.attrs]
            if miss:
                raise SchemaError(f"{path}: {name} is missing attributes {miss}")
            if "actions" not in g or "obs" not in g or "dones" not in g:
                raise SchemaError(f"{path}: {name} lacks actions, dones or obs")
            T = int(g.attrs["num_samples"])
            if g["actions"].shape != (T, action_dim):
                raise SchemaError(
                    f"{path}: {name}/actions has shape {g['actions'].shape}, expected {(T, action_dim)}"
                )
            obs = g["obs"]
            here = set()
            for key, dtype in expected.items():
                if key not in obs:
                    continue
                ds = obs[key]
                if ds.shape[0] != T or ds.dtype != np.dtype(dtype):
                    raise SchemaError(
                        f"{path}: {name}/obs/{key} is {ds.dtype}{ds.shape}, expected {np.dtype(dtype)} with {T} steps"
                    )
                if key.endswith("_depth") and not (ds.ndim == 3 or (ds.ndim == 4 and ds.shape[-1] == 1)):
                    raise SchemaError(f"{path}: {name}/obs/{key} has shape {ds.shape}, expected (T, H, W, 1)")
                here.add(key)
            for key in required:
                if key not in here:
                    raise SchemaError(f"{path}: {name} lacks the observation {key!r}")
            present = here if present is None else present & here
            lengths.append(T)
        has_depth = all(f"{c}_depth" in present for c in cameras)
        has_seg = all(f"{c}_seg" in present for c in cameras)
        has_instance = all(f"{c}_instance" in present for c in cameras)
        for need in require:
            ok = {"depth": has_depth, "seg": has_seg, "instance": has_instance, "rgb": True}.get(need)
            if ok is None:
                raise ValueError(f"unknown modality {need!r}; expected one of depth, seg, instance, rgb")
            if not ok:
                raise SchemaError(f"{path} has no {need} observations for every camera, which this run needs")
        return DatasetInfo(
            path=path,
            schema_version=version,
            cameras=cameras,
            resolution=res,
            intrinsics=json.loads(data.attrs["intrinsics"]),
            class_names=class_names,
            control_hz=float(data.attrs["control_hz"]),
            action_dim=action_dim,
            episodes=tuple(episodes),
            lengths=tuple(lengths),
            has_depth=has_depth,
            has_seg=has_seg,
            suite=suite.name,
        )


def check_compatible(infos: list[DatasetInfo]) -> None:
    """Several files feed one run only if cameras, resolution and control rate agree."""
    first = infos[0]
    for other in infos[1:]:
        for field in ("suite", "cameras", "resolution", "control_hz", "class_names"):
            a, b = getattr(first, field), getattr(other, field)
            if a != b:
                raise SchemaError(f"{other.path} has {field} {b}, but {first.path} has {a}")
