"""Which frames are probed and what is true about them: the seeded episode split, the policy
observations of the samples, and their RGB, depth and segmentation mosaics."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from geosem_common import schema
from model.training.data import split_episodes
from model.network.preprocess import mosaic_images, mosaic_maps
from model.probe.config import ProbeInputError


@dataclass(frozen=True)
class SampleSet:
    """Which current frames are probed: sample i is step `steps[i]` of episode `episodes[i]`."""

    episodes: tuple[str, ...]  # demo group names
    steps: tuple[int, ...]
    heldout: tuple[bool, ...]  # True: the episode is held out from every fit

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def train_idx(self) -> np.ndarray:
        return np.flatnonzero(~np.asarray(self.heldout, bool))

    @property
    def heldout_idx(self) -> np.ndarray:
        return np.flatnonzero(np.asarray(self.heldout, bool))

    def key(self, dataset_fingerprint: str) -> str:
        blob = json.dumps([dataset_fingerprint, self.episodes, self.steps], separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:20]

    def to_dict(self) -> dict:
        return {"episodes": list(self.episodes), "steps": list(self.steps), "heldout": list(self.heldout)}


def select_samples(info: schema.DatasetInfo, n: int, heldout_fraction: float, seed: int) -> SampleSet:
    """Split episodes into train / held-out, then draw frames uniformly within each group.

    The split is by episode (frames of one episode are strongly correlated, so a frame split would
    leak). About `heldout_fraction` of the `n` frames come from held-out episodes.
    """
    if len(info.episodes) < 2:
        raise ProbeInputError(
            f"{info.path} holds {len(info.episodes)} episode; probing needs at least 2 "
            "(some to fit the probe, some held out to evaluate it)"
        )
    train_eps, held_eps = split_episodes(len(info.episodes), heldout_fraction, seed)
    n_held = min(max(1, int(round(n * heldout_fraction))), n - 1)
    rng = np.random.default_rng([int(seed), 0x9B0E])
    picked: list[tuple[int, int, bool]] = []
    for eps, count, held in ((train_eps, n - n_held, False), (held_eps, n_held, True)):
        pool = np.array([(e, t) for e in eps for t in range(info.lengths[e])], np.int64)  # (F, 2)
        take = rng.choice(len(pool), min(count, len(pool)), replace=False)
        picked += [(int(e), int(t), held) for e, t in pool[np.sort(take)]]
    picked.sort()
    return SampleSet(
        episodes=tuple(info.episodes[e] for e, _, _ in picked),
        steps=tuple(t for _, t, _ in picked),
        heldout=tuple(h for _, _, h in picked),
    )


def _by_episode(samples: SampleSet) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for i, ep in enumerate(samples.episodes):
        groups.setdefault(ep, []).append(i)
    return groups


def read_observations(path: Path, samples: SampleSet, cameras) -> list[dict]:
    """The policy-protocol observation of every sample (RGB, state, instruction), in order."""
    out: list[dict | None] = [None] * len(samples)
    with h5py.File(path, "r") as f:
        keys = [f"{c}_rgb" for c in cameras] + list(schema.suite_of(f["data"].attrs).state_keys)
        for ep, idx in _by_episode(samples).items():
            g = f["data"][ep]
            steps = [samples.steps[i] for i in idx]  # increasing: h5py needs sorted indices
            arrays = {k: g["obs"][k][steps] for k in keys}
            instruction = str(g.attrs["instruction"])
            for j, i in enumerate(idx):
                obs = {k: v[j] for k, v in arrays.items()}
                obs["instruction"] = instruction
                out[i] = obs
    return out  # type: ignore[return-value]


@dataclass
class Targets:
    """Per-sample mosaics (CAMERAS side by side, model.network.preprocess layout).

    rgb:   (S, Hm, Wm, 3) uint8 at the dataset resolution (for the figures)
    depth: (S, Ho, Wo) float32 metres at the probe resolution, or None
    seg:   (S, Hm, Wm) uint8 class ids at the dataset resolution (token labelling), or None
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    seg: np.ndarray | None


def depth_size(mosaic_hw: tuple[int, int], height: int) -> tuple[int, int]:
    """Probe resolution: `height` rows, the mosaic's aspect ratio."""
    hm, wm = mosaic_hw
    return height, max(1, int(round(height * wm / hm)))


def load_targets(info: schema.DatasetInfo, samples: SampleSet, depth_height: int) -> Targets:
    cams = info.cameras
    rgb, depth, seg = [None] * len(samples), [None] * len(samples), [None] * len(samples)
    with h5py.File(info.path, "r") as f:
        for ep, idx in _by_episode(samples).items():
            obs = f["data"][ep]["obs"]
            steps = [samples.steps[i] for i in idx]
            # model.network.preprocess returns a float (k, 3, Hm, Wm) mosaic in [0, 1]; back to uint8 HWC
            m_rgb = mosaic_images([obs[f"{c}_rgb"][steps] for c in cams], cameras=cams)
            m_rgb = (m_rgb * 255.0).round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()  # (k, Hm, Wm, 3)
            m_depth = m_seg = None
            if info.has_depth:
                m_depth = mosaic_maps([schema.depth_frames(obs[f"{c}_depth"][steps]) for c in cams], kind="depth",
                                      cameras=cams).numpy()
            if info.has_seg:
                m_seg = mosaic_maps([obs[f"{c}_seg"][steps] for c in cams], kind="seg", cameras=cams).numpy()
            for j, i in enumerate(idx):
                rgb[i] = m_rgb[j]
                if m_depth is not None:
                    depth[i] = m_depth[j]
                if m_seg is not None:
                    seg[i] = m_seg[j]
    rgb_a = np.stack(rgb)
    depth_a = None
    if info.has_depth:
        size = depth_size(rgb_a.shape[1:3], depth_height)
        depth_a = resize_depth(np.stack(depth).astype(np.float32), size)
    seg_a = np.stack(seg).astype(np.uint8) if info.has_seg else None
    return Targets(rgb_a, depth_a, seg_a)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(S, H, W) -> (S, Ho, Wo) by nearest sampling.

    Nearest, not area: averaging across an object edge invents depths that no surface has, and a
    pixel averaged with the far-clip background would no longer be recognisable as invalid.
    """
    if tuple(depth.shape[1:]) == tuple(size):
        return depth
    x = torch.from_numpy(depth)[:, None]  # (S, 1, H, W)
    return F.interpolate(x, size=size, mode="nearest-exact")[:, 0].numpy()


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """Pixels with a real measurement: strictly inside the schema's clip range.

    A pixel at the far clip is empty background (schema.DEPTH_RANGE), at the near clip the camera
    is touching something; neither is a depth a probe should be scored on (the KITTI protocol
    likewise caps the evaluated range).
    """
    lo, hi = schema.DEPTH_RANGE
    return (depth > lo * 1.001) & (depth < hi * 0.999)
