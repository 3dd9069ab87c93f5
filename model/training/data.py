"""Training data: datasets in memory, the train/validation split, normalization and windows.

Everything a run reads is loaded once into flat numpy arrays indexed by a global frame number
(episodes concatenated in file order), so a batch is a handful of fancy-indexing operations and
never touches HDF5 inside the training loop. The per-step cost of data is then negligible next to
the network (measured in bench/train_throughput.py).

A training window starting at frame t of an episode of length T holds (the layout of the reference
design (Fast-WAM / Wan2.2-TI2V-5B): 32 actions and video frames 0, 4, ..., 32)::

    current frame      t
    K future frames    t + s, t + 2s, ..., t + K s       s = frame_stride (H / K in the presets: the action rate)
    action chunk       t, t + 1, ..., t + H - 1
    state              t

An index past T - 1 is clamped to the last valid step (the last frame or action repeated) and
masked out, so every start t in 0..T-1 is a valid window and episode ends are learned from
(diffusion_policy pads the same way).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from geosem_common import schema
from geosem_common.lifetime import partial_path
from geosem_common.outputs import disk_writes, write_atomic
from model.network.preprocess import aux_map_size, depth_input, mosaic_images, mosaic_maps
from model.training.recolor import object_index, object_table
from model.training.sampling import EpochSampler  # noqa: F401  (re-exported: D.EpochSampler)

# A dimension whose range over the training data is below this is treated as constant: it
# normalizes to 0 and unnormalizes back to its value (a fixed rot6d entry of top-down grasps).
CONSTANT_SPAN = 1e-6


# --------------------------------------------------------------------------------------------
# Loading


@dataclass
class FrameStore:
    """All frames of the run's datasets, episodes concatenated: N frames, E episodes.

    rgb:     (N, Hm, Wm, 3) uint8   camera mosaic at the dataset resolution
    depth:   (N, Ho, Wo) float32    depth mosaic (m) at the auxiliary resolution, or None
    seg:     (N, Ho, Wo) uint8      semantic class mosaic at the auxiliary resolution, or None
    objects: (N, Hm, Wm) bool       pixels of the manipulated objects (schema.OBJECT_CLASSES) at the
                                    mosaic's resolution, or None (only stage 1 may read it)
    background: (N, Hm, Wm) bool    pixels of the scene behind the task (schema.BACKGROUND_CLASSES:
                                    empty background, table, mat) at the mosaic's resolution, or
                                    None (only the background augmentation reads it)
    object_index: (N, Hm, Wm) int8  the layout's object at each pixel (-1 none), and episode_objects
                                    each episode's object table, or None (recolor.py reads them)
    state:   (N, S) float32         schema.state_vector order
    actions: (N, A) float32         schema action convention
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    seg: np.ndarray | None
    state: np.ndarray
    actions: np.ndarray
    episode_start: np.ndarray  # (E,) int64, first global frame of each episode
    episode_length: np.ndarray  # (E,) int64
    episode_instruction: np.ndarray  # (E,) int64, index into `instructions`
    instructions: list[str]
    episode_names: list[str]  # "<file>:<demo_i>", for messages and split records
    cameras: tuple[str, ...]
    control_hz: float
    objects: np.ndarray | None = None
    background: np.ndarray | None = None
    object_index: np.ndarray | None = None
    episode_objects: list[list[dict]] | None = None
    pixel_depth: np.ndarray | None = None  # (N, Hm, Wm) float32 preprocess.depth_input at the mosaic's resolution

    @property
    def num_episodes(self) -> int:
        return len(self.episode_start)

    @property
    def num_frames(self) -> int:
        return len(self.state)

    def pathway_pixels(self, frames) -> np.ndarray:
        """(B, 3, H, nW) float32 in [0, 1], these frames' mosaic as the pixel pathway reads it; with the
        depth loaded (pixel_depth), (B, 4, H, nW): its channel last, which the augmentations leave alone."""
        rgb = self.rgb[frames].transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
        return rgb if self.pixel_depth is None else np.concatenate([rgb, self.pixel_depth[frames][:, None]], axis=1)

    def episode_of(self, frames) -> np.ndarray:
        """(B,) int64 the episode of each global frame (episodes are contiguous, sorted by start)."""
        return np.searchsorted(self.episode_start, np.asarray(frames, np.int64), side="right") - 1

    def frames_of(self, episode_ids) -> np.ndarray:
        """Global frame indices of the given episodes, in order."""
        ids = np.asarray(episode_ids, np.int64)
        if len(ids) == 0:
            return np.zeros(0, np.int64)
        return np.concatenate(
            [np.arange(self.episode_start[e], self.episode_start[e] + self.episode_length[e]) for e in ids]
        )


def required_modalities(variant_needs_depth: bool, variant_needs_seg: bool) -> tuple[str, ...]:
    need = ("rgb",)
    if variant_needs_depth:
        need += ("depth",)
    if variant_needs_seg:
        need += ("seg",)
    return need


def variant_needs(model_cfg) -> tuple[bool, bool]:
    """(needs depth, needs segmentation) of a model config: a head is trained iff its weight > 0."""
    return model_cfg.loss.geo > 0, model_cfg.loss.sem > 0


def validate_datasets(paths, require: tuple[str, ...] = ()) -> list[schema.DatasetInfo]:
    """schema.validate every file and check they can feed one run; raises SchemaError."""
    if not paths:
        raise schema.SchemaError("no dataset given: pass at least one file written by `geosem collect`")
    infos = [schema.validate(p, require=require) for p in paths]
    schema.check_compatible(infos)
    return infos


def load_frames(
    paths,
    require: tuple[str, ...] = (),
    image_size: tuple[int, int] | None = None,
    aux_size: tuple[int, int] | None = None,
    load_depth: bool = True,
    load_seg: bool = True,
    load_objects: bool = False,
    load_background: bool = False,
    load_instances: bool = False,
    load_pixel_depth: bool = False,
) -> FrameStore:
    """Read every episode of every file into one FrameStore.

    image_size: per-camera (H, W) the autoencoder sees, None keeps the dataset resolution;
    aux_size: (Ho, Wo) of the whole depth/seg mosaic the auxiliary heads predict. Depth and
    segmentation are only read when the caller asks (a variant without heads never pays for them);
    load_objects adds the object masks at the mosaic's resolution, for stage 1's object weighting;
    load_background the background masks there, for the background augmentation (model/training/augment.py);
    load_instances the object per pixel there and the episodes' object tables (model/training/recolor.py);
    load_pixel_depth the depth there as the pixel pathway reads it (pixel_depth; preprocess.depth_input).
    Mosaics come from model.network.preprocess, the same code the policy runs on live observations.
    """
    infos = validate_datasets([Path(p) for p in paths],
                              require=tuple(require) + (("seg",) if load_objects or load_background else ())
                              + (("instance",) if load_instances else ()) + (("depth",) if load_pixel_depth else ()))
    cameras = infos[0].cameras
    with_depth = load_depth and all(i.has_depth for i in infos)
    with_seg = load_seg and all(i.has_seg for i in infos)
    map_size = aux_map_size(aux_size, len(cameras)) if aux_size is not None else None
    rgb, depth, seg, state, actions, objects, background, index, tables, pdepth = [], [], [], [], [], [], [], [], [], []
    suite = schema.SUITES[infos[0].suite]
    object_ids = [suite.class_names.index(c) for c in suite.object_classes]
    background_ids = [suite.class_names.index(c) for c in suite.background_classes]
    starts, lengths, instr_ids, names = [], [], [], []
    instructions: list[str] = []
    offset = 0
    with torch.no_grad():
        for info in infos:
            with h5py.File(info.path, "r") as f:
                for name, T in zip(info.episodes, info.lengths):
                    g = f["data"][name]
                    try:  # h5py's error for a chunk that fails to decompress or its checksum
                        obs = g["obs"]
                        views = [obs[f"{c}_rgb"][()] for c in cameras]
                        m = mosaic_images(views, size=image_size, cameras=cameras)  # (T, 3, H, n*W) in [0, 1]
                        # kept as uint8 HWC: exact when the dataset is already at image_size
                        rgb.append((m * 255).round_().to(torch.uint8).permute(0, 2, 3, 1).numpy())  # (T, H, n*W, 3)
                        if with_depth or load_pixel_depth:  # read once, for the heads' targets and the pathway's input
                            dviews = [schema.depth_frames(obs[f"{c}_depth"][()]) for c in cameras]
                        if with_depth:
                            depth.append(mosaic_maps(dviews, map_size, "depth", cameras).numpy().astype(np.float32))  # (T, Ho, Wo) m
                        if with_seg:
                            s = mosaic_maps([obs[f"{c}_seg"][()] for c in cameras], map_size, "seg", cameras)
                            seg.append(s.numpy().astype(np.uint8))  # (T, Ho, Wo) class ids
                        size = (m.shape[-2], m.shape[-1] // len(cameras))  # per camera, as the images
                        if load_objects or load_background:
                            s = mosaic_maps([obs[f"{c}_seg"][()] for c in cameras], size, "seg", cameras).numpy()
                            if load_objects:
                                objects.append(np.isin(s, object_ids))  # (T, H, n*W)
                            if load_background:
                                background.append(np.isin(s, background_ids))  # (T, H, n*W)
                        if load_pixel_depth:
                            pdepth.append(depth_input(mosaic_maps(dviews, size, "depth", cameras)).numpy())  # (T, H, n*W)
                        if load_instances:
                            tables.append(object_table(g.attrs, f"{info.path}: {name}"))
                            ids = mosaic_maps([obs[f"{c}_instance"][()] for c in cameras], size, "seg", cameras)
                            index.append(object_index(ids.numpy(), tables[-1]))  # (T, H, n*W)
                        state.append(schema.state_vector({k: obs[k][()] for k in suite.state_keys}, suite.state_keys))
                        actions.append(np.asarray(g["actions"][()], np.float32))
                    except OSError as e:
                        raise schema.SchemaError(f"{info.path}: {name} cannot be read ({e}); `geosem dataset check "
                                                 f"{info.path}` lists the damaged chunks") from None
                    text = str(g.attrs["instruction"])
                    if text not in instructions:
                        instructions.append(text)
                    instr_ids.append(instructions.index(text))
                    starts.append(offset)
                    lengths.append(T)
                    names.append(f"{info.path.name}:{name}")
                    offset += T
    return FrameStore(
        rgb=np.concatenate(rgb),
        depth=np.concatenate(depth) if with_depth else None,
        seg=np.concatenate(seg) if with_seg else None,
        state=np.concatenate(state).astype(np.float32),
        actions=np.concatenate(actions).astype(np.float32),
        episode_start=np.asarray(starts, np.int64),
        episode_length=np.asarray(lengths, np.int64),
        episode_instruction=np.asarray(instr_ids, np.int64),
        instructions=instructions,
        episode_names=names,
        cameras=tuple(cameras),
        control_hz=infos[0].control_hz,
        objects=np.concatenate(objects) if load_objects else None,
        background=np.concatenate(background) if load_background else None,
        object_index=np.concatenate(index) if load_instances else None,
        episode_objects=tables if load_instances else None,
        pixel_depth=np.concatenate(pdepth) if load_pixel_depth else None,
    )


# --------------------------------------------------------------------------------------------
# Split


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic train / held-out split of episode ids from the run seed.

    At least one validation episode whenever val_fraction > 0 and there are two or more
    episodes; the training set is never empty.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction ({val_fraction}) must be in [0, 1)")
    order = np.random.default_rng([int(seed), 0x5B11]).permutation(num_episodes)
    n_val = int(round(val_fraction * num_episodes))
    if val_fraction > 0 and num_episodes >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, num_episodes - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


# --------------------------------------------------------------------------------------------
# Normalization


@dataclass
class NormStats:
    """Min/max normalization to [-1, 1] (the reference normalizes actions by min/max)."""

    action_min: np.ndarray
    action_max: np.ndarray
    state_min: np.ndarray
    state_max: np.ndarray

    @staticmethod
    def _center_half(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        half = (hi - lo) / 2
        # constant dims: unit half-range, so they map to 0 and back to their value exactly
        half = np.where(half < CONSTANT_SPAN / 2, 1.0, half).astype(np.float32)
        return ((hi + lo) / 2).astype(np.float32), half

    def action_center_half(self) -> tuple[np.ndarray, np.ndarray]:
        """(A,) centre and half-range of the action normalization."""
        return self._center_half(self.action_min, self.action_max)

    def normalize_actions(self, a):
        c, h = self.action_center_half()
        return ((a - c) / h).astype(np.float32)

    def unnormalize_actions(self, a):
        c, h = self.action_center_half()
        return (a * h + c).astype(np.float32)

    def state_center_half(self) -> tuple[np.ndarray, np.ndarray]:
        """(S,) centre and half-range of the state normalization."""
        return self._center_half(self.state_min, self.state_max)

    def normalize_state(self, s):
        c, h = self.state_center_half()
        return ((s - c) / h).astype(np.float32)

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> "NormStats":
        return cls(**{k: np.asarray(d[k], np.float32) for k in cls.__dataclass_fields__})


def compute_stats(store: FrameStore, episode_ids) -> NormStats:
    """Per-dimension min/max of actions and state over the given (training) episodes."""
    frames = store.frames_of(episode_ids)
    a, s = store.actions[frames], store.state[frames]
    return NormStats(a.min(0), a.max(0), s.min(0), s.max(0))


# --------------------------------------------------------------------------------------------
# Windows


@dataclass(frozen=True)
class WindowSpec:
    """H-step action chunk and K future frames `stride` steps apart (ModelConfig's chunk_size,
    future_frames, frame_stride; stride = H / K puts the last future frame at t + H)."""

    chunk: int
    n_future: int
    stride: int

    def __post_init__(self):
        if min(self.chunk, self.n_future, self.stride) < 1:
            raise ValueError(
                f"chunk ({self.chunk}), n_future ({self.n_future}) and stride ({self.stride}) must be >= 1"
            )

    @property
    def frame_offsets(self) -> np.ndarray:
        """(K,) offsets of the future frames from t: s, 2s, ..., K s."""
        return self.stride * np.arange(1, self.n_future + 1, dtype=np.int64)


def window_index(store: FrameStore, starts: np.ndarray, spec: WindowSpec) -> dict:
    """Global indices and masks of windows starting at the given global frames.

    Returns frames (B, K), frame_mask (B, K), act (B, H), action_mask (B, H), episode (B,).
    """
    starts = np.asarray(starts, np.int64)
    ep = store.episode_of(starts)
    last = store.episode_start[ep] + store.episode_length[ep] - 1  # (B,)
    fut = starts[:, None] + spec.frame_offsets[None, :]  # (B, K)
    act = starts[:, None] + np.arange(spec.chunk)[None, :]  # (B, H)
    return {
        "frames": np.minimum(fut, last[:, None]),
        "frame_mask": fut <= last[:, None],
        "act": np.minimum(act, last[:, None]),
        "action_mask": act <= last[:, None],
        "episode": ep,
    }


@dataclass
class LatentCache:
    """Normalized latents of every frame's mosaic, from the frozen autoencoder.

    latents: (N, C, h, w) float32, already (z - mean) / std with the AE's per-channel stats.
    """

    latents: np.ndarray

    def save(self, path: Path) -> None:
        path = Path(path)
        tmp = partial_path(path)  # np.save is given a file: to a name it would add ".npy"
        with disk_writes(path, needed=self.latents.nbytes, partial=tmp):
            with open(tmp, "wb") as f:
                np.save(f, self.latents)
            tmp.replace(path)

    @classmethod
    def load(cls, path: Path, num_frames: int) -> "LatentCache | None":
        """The cached latents, or None when absent or for another number of frames."""
        path = Path(path)
        if not path.is_file():
            return None
        z = np.load(path, mmap_mode=None)
        return cls(z) if len(z) == num_frames else None


@dataclass
class TextTable:
    """Frozen text-encoder token states, one row per distinct instruction.

    tokens (I, L, Dt) float32, mask (I, L) bool.
    """

    tokens: np.ndarray
    mask: np.ndarray


def assemble_batch(
    store: FrameStore,
    starts: np.ndarray,
    spec: WindowSpec,
    stats: NormStats,
    latents: LatentCache,
    text: TextTable,
    with_depth: bool,
    with_seg: bool,
    with_pixels: bool = False,
    waypoints: tuple[np.ndarray, np.ndarray] | None = None,
    with_background: bool = False,
    with_pixel_seg: bool = False,
    with_objects: bool = False,
) -> dict[str, np.ndarray]:
    """The batch of docs/architecture.md for windows starting at `starts`, as numpy arrays;
    with_pixels adds the current frame's mosaic (the pixel pathway's input), `waypoints` (the
    per-frame positions (N, 6) and whether each is ahead (N, 2), model/network/waypoints.py) the current
    frame's rows, with_background the current frame's background mask (B, H, nW) bool,
    with_pixel_seg its classes for the pathway's segmentation loss (B, H, nW) int64: 0 the
    background, 1 an object, 2 the robot (model/network/pixel_encoder.py), with_objects its task
    objects' mask (B, H, nW) bool."""
    w = window_index(store, starts, spec)
    cur = np.asarray(starts, np.int64)[:, None]  # (B, 1)
    frames = np.concatenate([cur, w["frames"]], axis=1)  # (B, 1+K)
    instr = store.episode_instruction[w["episode"]]  # (B,)
    batch = {
        "latents": latents.latents[frames],  # (B, 1+K, C, h, w)
        "frame_mask": w["frame_mask"],  # (B, K)
        "actions": stats.normalize_actions(store.actions[w["act"]]),  # (B, H, A)
        "action_mask": w["action_mask"],  # (B, H)
        "state": stats.normalize_state(store.state[cur[:, 0]]),  # (B, S)
        "text": text.tokens[instr],  # (B, L, Dt)
        "text_mask": text.mask[instr],  # (B, L)
    }
    if with_depth:
        batch["depth"] = store.depth[w["frames"]]  # (B, K, Ho, Wo)
    if with_seg:
        batch["seg"] = store.seg[w["frames"]].astype(np.int64)  # (B, K, Ho, Wo)
    if with_pixels:  # (B, 3, H, nW) float in [0, 1], as the autoencoder's input (+ the depth channel)
        batch["pixels"] = store.pathway_pixels(cur[:, 0])
    if with_background:
        batch["background"] = store.background[cur[:, 0]]  # (B, H, nW) bool
    if with_objects:
        batch["objects"] = store.objects[cur[:, 0]]  # (B, H, nW) bool
    if with_pixel_seg:
        back, obj = store.background[cur[:, 0]], store.objects[cur[:, 0]]
        batch["pixel_seg"] = np.where(back, 0, np.where(obj, 1, 2)).astype(np.int64)  # (B, H, nW)
    if waypoints is not None:
        batch["waypoints"], batch["waypoints_ahead"] = waypoints[0][cur[:, 0]], waypoints[1][cur[:, 0]]  # (B, 6), (B, 2)
    return batch


def save_json_atomic(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2))
