"""Logging observations to a rerun recording: camera images, depth, segmentation, state and actions.

Shared by `geosem dataset view` (a recorded episode) and the deploy loop (a live one):

    rec = rr.RecordingStream("geosem")
    log_class_table(rec)                            # once: class names and colours
    rec.set_time("step", sequence=t)
    log_observation(rec, obs, prefix="obs", intrinsics=intrinsics)
    log_action(rec, action, prefix="action")
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geosem_common.lifetime import remove_stale_partials
from geosem_common.outputs import write_atomic
from geosem_common.schema import CAMERAS, CLASS_NAMES, STATE_KEYS, DatasetInfo, SchemaError, depth_frames

# rerun (about a second to import) and h5py load inside the functions that use them: importing
# this module must not slow down the commands that never record.

# One colour per class, background black (ids index into CLASS_NAMES).
CLASS_COLORS = (
    (0, 0, 0),  # background
    (150, 105, 70),  # table
    (90, 125, 100),  # mat
    (200, 200, 205),  # robot
    (230, 60, 50),  # cube
    (60, 180, 75),  # cylinder
    (245, 200, 40),  # ball
    (70, 110, 230),  # bowl
    (200, 80, 200),  # cup
)
assert len(CLASS_COLORS) == len(CLASS_NAMES)

ACTION_LABELS = ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper")
METAWORLD_ACTION_LABELS = ("dx", "dy", "dz", "gripper_effort")  # schema.METAWORLD


def log_class_table(rec, path: str = "/", names: tuple[str, ...] = CLASS_NAMES) -> None:
    """Class names (a suite's table; ours by default) and colours for every segmentation image
    logged below `path` (static)."""
    import rerun as rr

    infos = [rr.AnnotationInfo(id=i, label=name, color=CLASS_COLORS[i]) for i, name in enumerate(names)]
    rec.log(path, rr.AnnotationContext(infos), static=True)


def log_cameras(rec, intrinsics: dict, resolution: tuple[int, int], prefix: str = "obs") -> None:
    """Static pinhole models so rerun can place each camera's images in 3D (OpenCV axes: RDF)."""
    import rerun as rr

    h, w = resolution
    for cam, k in intrinsics.items():
        rec.log(f"{prefix}/{cam}", rr.Pinhole(image_from_camera=np.asarray(k), resolution=[w, h],
                                              camera_xyz=rr.ViewCoordinates.RDF), static=True)


def log_observation(rec, obs: dict, prefix: str = "obs", cameras=CAMERAS) -> None:
    """Log whatever of one step's observation is present: images per camera, pose, state curves."""
    import rerun as rr

    for cam in cameras:
        base = f"{prefix}/{cam}"
        if f"{cam}_extrinsics" in obs:
            t = np.asarray(obs[f"{cam}_extrinsics"], np.float64)
            rec.log(base, rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]))
        if f"{cam}_rgb" in obs:
            rec.log(f"{base}/rgb", rr.Image(np.asarray(obs[f"{cam}_rgb"])))
        if f"{cam}_depth" in obs:
            rec.log(f"{base}/depth", rr.DepthImage(np.asarray(obs[f"{cam}_depth"], np.float32), meter=1.0))
        if f"{cam}_seg" in obs:
            rec.log(f"{base}/seg", rr.SegmentationImage(np.asarray(obs[f"{cam}_seg"], np.uint8)))
    for key in STATE_KEYS:
        if key in obs:
            values = np.asarray(obs[key], np.float64).reshape(-1)
            for i, v in enumerate(values):
                rec.log(f"state/{key}/{i}", rr.Scalars(v))
    if "ee_pos" in obs:
        rec.log(f"{prefix}/tcp", rr.Points3D([np.asarray(obs["ee_pos"], np.float64)], radii=0.01))


def log_action(rec, action: np.ndarray, prefix: str = "action") -> None:
    """One action in the schema convention, one scalar curve per component."""
    import rerun as rr

    action = np.asarray(action, np.float64).reshape(-1)
    labels = METAWORLD_ACTION_LABELS if len(action) == len(METAWORLD_ACTION_LABELS) else ACTION_LABELS
    for label, v in zip(labels, action):
        rec.log(f"{prefix}/{label}", rr.Scalars(v))


def log_episode(rec, demo, intrinsics: dict, resolution: tuple[int, int], cameras=CAMERAS,
                class_names: tuple[str, ...] = CLASS_NAMES) -> int:
    """Log a dataset episode (an h5py group demo_<i>) step by step; returns the number of steps."""
    log_class_table(rec, names=class_names)
    log_cameras(rec, intrinsics, resolution)
    obs_group = demo["obs"]
    actions = demo["actions"][()]
    keys = list(obs_group.keys())
    arrays = {k: obs_group[k][()] for k in keys}
    for k in keys:
        if k.endswith("_depth"):
            arrays[k] = depth_frames(arrays[k])  # (T, H, W): version 1 files have no channel axis
    instruction = str(demo.attrs.get("instruction", ""))
    import rerun as rr

    rec.log("instruction", rr.TextDocument(instruction), static=True)
    for t in range(actions.shape[0]):
        rec.set_time("step", sequence=t)
        log_observation(rec, {k: v[t] for k, v in arrays.items()}, cameras=cameras)
        log_action(rec, actions[t])
    return int(actions.shape[0])


def write_dataset_episode(info: DatasetInfo, index: int, rrd: str | Path) -> int:
    """Write episode `index` of a validated dataset file to the rerun recording `rrd`; its steps."""
    import h5py
    import rerun as rr

    rrd = Path(rrd)
    remove_stale_partials(rrd)  # what killed writers of this recording (earlier versions) left behind
    rec = rr.RecordingStream("geosem-dataset")
    # held in memory, then written whole or not at all: a failed, killed or full-disk run leaves
    # no .rrd (rerun's own file sink only logs a full disk, and its flush then waits forever)
    stream = rec.binary_stream()
    name = info.episodes[index]
    try:
        with h5py.File(info.path, "r") as f:
            steps = log_episode(rec, f["data"][name], info.intrinsics, info.resolution, info.cameras, info.class_names)
        rec.flush()
        data = stream.read(flush=True)
    except OSError as e:  # h5py's error for a chunk that fails to decompress or its checksum
        raise SchemaError(f"{info.path}: {name} cannot be read ({e}); `geosem dataset check {info.path}` "
                          "lists the damaged chunks") from None
    finally:
        rec.disconnect()
    write_atomic(rrd, data or b"", kept="nothing was written (free some space and run it again)")
    return steps
