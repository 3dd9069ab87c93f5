"""Recording episodes and writing them to a dataset file in the schema of geosem_common/schema.py.

The writer fills a temporary file next to the output and renames it into place only when every
episode and the dataset attributes are written, so an interrupted collection never leaves a file
that looks complete. Images are chunked one frame per chunk and LZF-compressed: a training loader
reading a random window decompresses only the frames it needs.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geosem_common import schema
from geosem_common.lifetime import partial_path, remove_stale_partials
from geosem_common.policy import EXPERT
from sim.env import CONTROL_HZ
from sim.loop import LoopHooks, run_loop

IMAGE_KEYS = ("rgb", "depth", "seg", "instance")


@dataclass
class EpisodeRecord:
    """One expert episode: observations stacked over time, actions, and its attributes."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray  # (T, ACTION_DIM) float32
    attrs: dict
    intrinsics: dict[str, list] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return bool(self.attrs["success"])

    @property
    def num_samples(self) -> int:
        return int(self.actions.shape[0])


class _Demonstration(LoopHooks):
    """Keeps every observation and the action applied to it."""

    def __init__(self):
        self.frames: list[dict] = []
        self.actions: list[np.ndarray] = []

    def applying(self, step: int, obs: dict, action: np.ndarray) -> None:
        self.frames.append(obs)
        self.actions.append(np.asarray(action, np.float32))


def record_episode(env, seed: int, index: int = 0, base_seed: int = 0) -> EpisodeRecord:
    """Run the scripted expert for one episode and keep every observation and action.

    Step t holds the observation before action t; the episode ends at success or the step limit
    (the schema's convention). A diverged simulation yields a failed record, not an exception.
    """
    demo = _Demonstration()
    result = run_loop(env, seed, EXPERT, hooks=demo)
    frames = demo.frames
    keys = [k for k in frames[0] if k != "instruction"]
    stacked = {k: np.stack([f[k] for f in frames]) for k in keys}
    attrs = {
        "instruction": env.instruction,
        "seed": int(seed),
        "task": env.config.task,
        "variant": env.config.scene,  # the file format's name for the scene
        "num_samples": len(demo.actions),
        "success": result.success,
        "episode_index": int(index),
        "base_seed": int(base_seed),
    }
    intr = {c: env.intrinsics[c].tolist() for c in env.config.cameras}
    return EpisodeRecord(stacked, np.stack(demo.actions).astype(np.float32), attrs, intr)


def _chunks(shape: tuple[int, ...], image: bool) -> tuple[int, ...]:
    if image:
        return (1,) + tuple(shape[1:])  # one frame per chunk
    return tuple(shape)  # state and actions: one chunk per episode (a few KB)


class DatasetWriter:
    """Writes episodes to PATH via a temporary file; `close()` renames it into place.

    mode "w" starts a new file (an existing PATH is replaced at close), mode "a" copies PATH and
    appends after its episodes. Use as a context manager: an exception removes the temporary file.
    """

    def __init__(self, path: str | Path, resolution: int, cameras: tuple[str, ...], mode: str = "w"):
        import h5py  # heavy, loaded where used (as geosem_common.schema does) so the CLI starts fast

        if mode not in ("w", "a"):
            raise ValueError(f"mode must be 'w' or 'a', got {mode!r}")
        self.path = Path(path)
        remove_stale_partials(self.path)  # what killed collections into this path left behind
        self.tmp = partial_path(self.path)
        self.resolution = (int(resolution), int(resolution))
        self.cameras = tuple(cameras)
        if mode == "a":
            info = schema.validate(self.path)
            if info.schema_version != schema.SCHEMA_VERSION:
                raise schema.SchemaError(
                    f"{self.path} has schema version {info.schema_version} (depth without a channel axis, no "
                    f"rewards); appending needs version {schema.SCHEMA_VERSION}: collect into a new file")
            if info.resolution != self.resolution or info.cameras != self.cameras:
                raise schema.SchemaError(
                    f"{self.path} has resolution {list(info.resolution)} and cameras {list(info.cameras)}, "
                    f"but this collection records {list(self.resolution)} and {list(self.cameras)}")
            # new episodes are numbered on from the count (demo_<count>), and /mask is rewritten for
            # demo_0 .. demo_<count - 1>: both need the names without a gap
            gaps = sorted(set(f"demo_{i}" for i in range(len(info.episodes))) - set(info.episodes),
                          key=lambda n: int(n.split("_")[1]))
            if gaps:
                raise schema.SchemaError(
                    f"{self.path} lacks {', '.join(gaps[:3])}{' and more' if len(gaps) > 3 else ''} among its "
                    f"episodes (removed after collection?), and appended episodes are numbered on from the count; "
                    "collect into a new file")
            shutil.copyfile(self.path, self.tmp)
            self.file = h5py.File(self.tmp, "a")
            self.count = len(info.episodes)
            self.total_steps = int(sum(info.lengths))
            self._intrinsics = info.intrinsics
        else:
            self.file = h5py.File(self.tmp, "w")
            self.file.create_group("data")
            self.count = 0
            self.total_steps = 0
            self._intrinsics = None
        self.data = self.file["data"]
        # total_steps is the last attribute written: a file without it reads as incomplete.
        if "total_steps" in self.data.attrs:
            del self.data.attrs["total_steps"]

    def existing_indices(self, task: str, scene: str, base_seed: int) -> list[int]:
        """Episode indices already in the file for this task, scene and base seed."""
        out = []
        for name in self.data:
            a = self.data[name].attrs
            if (a.get("task") == task and a.get("variant") == scene
                    and int(a.get("base_seed", -1)) == base_seed):
                out.append(int(a.get("episode_index", -1)))
        return out

    def add(self, rec: EpisodeRecord) -> None:
        if self._intrinsics is None:
            self._intrinsics = rec.intrinsics
        g = self.data.create_group(f"demo_{self.count}")
        for k, v in rec.attrs.items():
            g.attrs[k] = v
        T = rec.num_samples
        g.create_dataset("actions", data=rec.actions, chunks=_chunks(rec.actions.shape, False), compression="lzf",
                         fletcher32=True)
        dones = np.zeros(T, np.uint8)
        dones[-1] = 1
        g.create_dataset("dones", data=dones)
        # robomimic's sparse reward: 1 for the action after which the task is done
        rewards = np.zeros(T, np.float32)
        rewards[-1] = float(rec.success)
        g.create_dataset("rewards", data=rewards)
        obs = g.create_group("obs")
        expected = schema.obs_keys(self.cameras)
        for key, dtype in expected.items():
            if key not in rec.obs:
                continue
            arr = np.asarray(rec.obs[key], dtype)
            if key.endswith("_depth") and arr.ndim == 3:
                arr = arr[..., None]  # (T, H, W, 1): the channel axis robomimic's depth modality expects
            image = any(key.endswith(f"_{m}") for m in IMAGE_KEYS)
            # Byte shuffling before LZF more than halves the wrist camera's float depth (measured
            # 1.65 -> 0.66 MB per episode at 96x96) and barely changes the other arrays.
            # A Fletcher-32 checksum per chunk: LZF alone decodes many damaged chunks into wrong
            # values without an error (`geosem dataset check` reads every chunk against it).
            obs.create_dataset(key, data=arr, chunks=_chunks(arr.shape, image), compression="lzf",
                               shuffle=key.endswith("_depth"), fletcher32=True)
        self.count += 1
        self.total_steps += T

    def close(self) -> Path:
        """Write the dataset attributes, flush, and move the file into place."""
        a = self.data.attrs
        a["schema_version"] = schema.SCHEMA_VERSION
        a["cameras"] = json.dumps(list(self.cameras))
        a["intrinsics"] = json.dumps(self._intrinsics or {})
        a["resolution"] = json.dumps(list(self.resolution))
        a["class_names"] = json.dumps(list(schema.CLASS_NAMES))
        a["control_hz"] = float(CONTROL_HZ)
        a["action_convention"] = schema.ACTION_CONVENTION
        a["action_dim"] = schema.ACTION_DIM
        a["state_keys"] = json.dumps(list(schema.STATE_KEYS))
        episodes = [self.data[f"demo_{i}"].attrs for i in range(self.count)]
        a["env_args"] = schema.env_args([e["task"] for e in episodes], [e["variant"] for e in episodes],
                                        CONTROL_HZ, self.cameras, self.resolution)
        a["total"] = int(self.total_steps)
        self._write_masks()
        a["total_steps"] = int(self.total_steps)
        self.file.close()
        os.replace(self.tmp, self.path)
        return self.path

    def _write_masks(self) -> None:
        if "mask" in self.file:
            del self.file["mask"]  # an appended file gets the split of all its demos
        mask = self.file.create_group("mask")
        for name, demos in schema.split_masks(self.count).items():
            mask.create_dataset(name, data=np.array(demos, dtype="S"))

    def abort(self) -> None:
        try:
            self.file.close()
        except Exception:  # noqa: BLE001 - the file may be half-written; removing it is the point
            pass
        self.tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
