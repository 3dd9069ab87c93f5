"""Recording episodes and writing them to a dataset file in the schema of geosem_common/schema.py.

The writer fills a temporary file next to the output and renames it into place only when every
episode and the dataset attributes are written, so an interrupted collection never leaves a file
that looks complete. Images are chunked one frame per chunk and LZF-compressed: a training loader
reading a random window decompresses only the frames it needs.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geosem_common import schema
from geosem_common.lifetime import interrupts_deferred, partial_path, remove_stale_partials
from geosem_common.outputs import DiskFull, OutputLock, disk_writes, full_disk_errno
from geosem_common.policy import EXPERT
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
    detour = getattr(env.config, "expert_detour", 0.0)
    if detour:  # the expert's approach detour (sim/experts.py); absent: the straight approach
        attrs["expert_detour"] = float(detour)
    objects = getattr(env, "object_table", None)  # our scenes' layouts (not Meta-World's)
    if objects is not None:
        attrs["objects"] = json.dumps(objects())
    intr = {c: env.intrinsics[c].tolist() for c in env.config.cameras}
    return EpisodeRecord(stacked, np.stack(demo.actions).astype(np.float32), attrs, intr)


def _chunks(shape: tuple[int, ...], image: bool) -> tuple[int, ...]:
    if image:
        return (1,) + tuple(shape[1:])  # one frame per chunk
    return tuple(shape)  # state and actions: one chunk per episode (a few KB)


class _SpaceGuard:
    """The file object h5py writes a dataset through: at the first write that finds the disk full
    (ENOSPC, EDQUOT) it stops passing writes to the disk and keeps them, and the rest, in memory,
    so the HDF5 library never sees a failed write.

    HDF5 reports a failed write from inside its caches' evictions, where h5py can only print it
    (one traceback per object closed), carries on, and crashes in the next flush (measured: exit
    139 on a full tmpfs). Here it sees a file that takes every write and reads back what it
    wrote; the writer looks at `error` after each episode and gives up with DiskFull.
    """

    def __init__(self, path: Path, create: bool):
        flags = os.O_RDWR | (os.O_CREAT | os.O_TRUNC if create else 0)
        self.fd = os.open(path, flags, 0o666)
        self.pos = 0
        self.size = os.fstat(self.fd).st_size  # as HDF5 sees it, the writes kept in memory included
        self.error: OSError | None = None
        self.held: list[tuple[int, bytes]] = []  # (offset, bytes) of the writes since the disk filled

    def seek(self, pos: int, whence: int = 0) -> int:
        self.pos = pos if whence == 0 else self.pos + pos if whence == 1 else self.size + pos
        return self.pos

    def tell(self) -> int:
        return self.pos

    def readinto(self, buf) -> int:
        view = memoryview(buf).cast("B")
        n = max(0, min(len(view), self.size - self.pos))
        got = 0
        while got < n:
            k = os.preadv(self.fd, [view[got:n]], self.pos + got)
            if k == 0:
                break
            got += k
        view[got:n] = bytes(n - got)  # beyond the disk's end: only what is held below
        for offset, data in self.held:
            lo, hi = max(offset, self.pos), min(offset + len(data), self.pos + n)
            if lo < hi:
                view[lo - self.pos:hi - self.pos] = data[lo - offset:hi - offset]
        self.pos += n
        return n

    def read(self, n: int = -1) -> bytes:
        buf = bytearray(max(0, self.size - self.pos if n < 0 else n))
        return bytes(buf[:self.readinto(buf)])

    def write(self, data) -> int:
        data = bytes(data)
        done = 0
        while self.error is None and done < len(data):
            try:
                done += os.pwrite(self.fd, data[done:], self.pos + done)
            except OSError as e:
                if full_disk_errno(e) is None:
                    raise
                self.error = e
        if done < len(data):
            self.held.append((self.pos + done, data[done:]))
        self.pos += len(data)
        self.size = max(self.size, self.pos)
        return len(data)

    def truncate(self, size: int | None = None) -> int:
        size = self.pos if size is None else size
        if self.error is None:
            os.ftruncate(self.fd, size)
        self.size = size
        return size

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class DatasetWriter:
    """Writes episodes to PATH via a temporary file; `close()` renames it into place.

    mode "w" starts a new file (an existing PATH is replaced at close), mode "a" copies PATH and
    appends after its episodes. Use as a context manager: an exception removes the temporary file.
    PATH is locked while the writer is open (a second writer is refused with OutputBusy); a full
    disk raises DiskFull, with the temporary file removed and PATH as it was.
    """

    # Every method that calls into h5py runs with Ctrl-C and SIGTERM deferred to its return, the
    # objects it made freed included: a KeyboardInterrupt raised inside _SpaceGuard's callbacks is
    # a failed write to the HDF5 library, and the file's close then crashes (measured: exit -11 in
    # 2 of 40 collections sent SIGTERM). The deferred interrupt is raised as the method returns.
    @interrupts_deferred()
    def __init__(self, path: str | Path, resolution: int, cameras: tuple[str, ...], mode: str = "w",
                 suite: schema.Suite = schema.GEOSEM):
        if mode not in ("w", "a"):
            raise ValueError(f"mode must be 'w' or 'a', got {mode!r}")
        self.path = Path(path)
        self.mode = mode
        self.suite = suite
        self.lock = OutputLock(self.path, "geosem collect").acquire()
        self.guard = self.file = None
        try:
            remove_stale_partials(self.path)  # what killed collections into this path left behind
            self.tmp = partial_path(self.path)
            self._open(int(resolution), tuple(cameras))
        except BaseException:
            self.abort()
            raise

    def _open(self, resolution: int, cameras: tuple[str, ...]) -> None:
        import h5py  # heavy, loaded where used (as geosem_common.schema does) so the CLI starts fast

        self.resolution = (resolution, resolution)
        self.cameras = cameras
        if self.mode == "a":
            info = schema.validate(self.path)
            if info.schema_version != schema.SCHEMA_VERSION:
                raise schema.SchemaError(
                    f"{self.path} has schema version {info.schema_version} (depth without a channel axis, no "
                    f"rewards); appending needs version {schema.SCHEMA_VERSION}: collect into a new file")
            if info.suite != self.suite.name:
                raise schema.SchemaError(f"{self.path} holds {info.suite} episodes; this collection records "
                                         f"{self.suite.name} ones: collect into a new file")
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
            size = self.path.stat().st_size
            with disk_writes(self.path, needed=size, what="a copy to append to", kept=self._kept(),
                             partial=self.tmp):
                shutil.copyfile(self.path, self.tmp)
            self.guard = _SpaceGuard(self.tmp, create=False)
            self.file = h5py.File(self.guard, "a")
            self.count = len(info.episodes)
            self.total_steps = int(sum(info.lengths))
            self._intrinsics = info.intrinsics
        else:
            self.guard = _SpaceGuard(self.tmp, create=True)
            self.file = h5py.File(self.guard, "w")
            self.file.create_group("data")
            self.count = 0
            self.total_steps = 0
            self._intrinsics = None
        self.start_size, self.start_count = self.guard.size, self.count
        self.data = self.file["data"]
        # total_steps is the last attribute written: a file without it reads as incomplete.
        if "total_steps" in self.data.attrs:
            del self.data.attrs["total_steps"]

    def _kept(self) -> str:
        if self.mode == "a":
            return f"{self.path} is unchanged (free some space and run it again)"
        return "nothing was written (free some space, or collect to another disk)"

    def check_space(self) -> None:
        """Raise DiskFull if a write so far found the disk full."""
        if self.guard is not None and self.guard.error is not None:
            raise DiskFull(self.path, kept=self._kept(), quota=self.guard.error.errno == errno.EDQUOT)

    def bytes_per_episode(self) -> float | None:
        """What an episode of this collection took in the file so far (None before the first)."""
        added = self.count - self.start_count
        return (self.guard.size - self.start_size) / added if added > 0 else None

    @interrupts_deferred()
    def existing_indices(self, task: str, scene: str, base_seed: int) -> list[int]:
        """Episode indices already in the file for this task, scene and base seed."""
        out = []
        for name in self.data:
            a = self.data[name].attrs
            if (a.get("task") == task and a.get("variant") == scene
                    and int(a.get("base_seed", -1)) == base_seed):
                out.append(int(a.get("episode_index", -1)))
        return out

    @interrupts_deferred()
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
        expected = schema.obs_keys(self.cameras, self.suite)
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
        self.check_space()

    @interrupts_deferred()
    def close(self) -> Path:
        """Write the dataset attributes, flush, and move the file into place."""
        a = self.data.attrs
        a["schema_version"] = schema.SCHEMA_VERSION
        a["cameras"] = json.dumps(list(self.cameras))
        a["intrinsics"] = json.dumps(self._intrinsics or {})
        a["resolution"] = json.dumps(list(self.resolution))
        suite = self.suite
        if suite is not schema.GEOSEM:  # a file without the attribute is ours (older files included)
            a["suite"] = suite.name
        a["class_names"] = json.dumps(list(suite.class_names))
        a["control_hz"] = float(suite.control_hz)
        a["action_convention"] = suite.action_convention
        a["action_dim"] = suite.action_dim
        a["state_keys"] = json.dumps(list(suite.state_keys))
        episodes = [self.data[f"demo_{i}"].attrs for i in range(self.count)]
        a["env_args"] = schema.env_args([e["task"] for e in episodes], [e["variant"] for e in episodes],
                                        suite.control_hz, self.cameras, self.resolution)
        a["total"] = int(self.total_steps)
        self._write_masks()
        a["total_steps"] = int(self.total_steps)
        self.file.close()
        self.file = None
        self.check_space()
        self.guard.close()
        os.replace(self.tmp, self.path)
        self.lock.release()
        return self.path

    def _write_masks(self) -> None:
        if "mask" in self.file:
            del self.file["mask"]  # an appended file gets the split of all its demos
        mask = self.file.create_group("mask")
        for name, demos in schema.split_masks(self.count).items():
            mask.create_dataset(name, data=np.array(demos, dtype="S"))

    @interrupts_deferred()
    def abort(self) -> None:
        """Remove the temporary file (PATH stays as it was) and release PATH."""
        try:
            if self.file is not None:
                self.file.close()
        except Exception:  # noqa: BLE001 - the file may be half-written; removing it is the point
            pass
        self.file = None
        if self.guard is not None:
            self.guard.close()
        if getattr(self, "tmp", None) is not None:
            self.tmp.unlink(missing_ok=True)
        self.lock.release()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
