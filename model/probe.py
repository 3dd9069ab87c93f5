"""Frozen-backbone probing: does a checkpoint's video expert encode depth and object classes?

The paper's representation analysis (Fig. 3 and the paragraph after Table 2) freezes the
backbone, reads the tokens of an intermediate video block, trains "a simple depth probe" on them
and shows that the tokens cluster by semantic class. This module makes both measurable and
comparable across checkpoints:

    dataset ─ select_samples ─> SampleSet (train / held-out *episodes*, seeded)
            └ load_targets ───> RGB, depth and segmentation mosaics of those samples
    checkpoint ─ TokenExtractor (cached by FeatureCache) ─> {layer: (S, N, D)} current-frame
                 tokens, computed as the deployed policy computes them (no future frame, no noise)
    tokens + depth ─ fit_depth_probe / evaluate_depth_probe ─> AbsRel, RMSE, delta < 1.25^k
    tokens + seg   ─ clustering.token_labels / cluster_metrics ─> silhouette, kNN, linear acc
    run_probe: every checkpoint on the identical samples with the identical probe recipe,
               figures and probe.json.

Only training-episode samples ever fit anything (feature standardization, probe weights, kNN
reference set, logistic regression); held-out-episode samples are only predicted.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from geosem_common import schema
from model.clustering import ClusterConfig, balanced_pick, cluster_metrics, embed_2d, plot_embeddings, token_labels

PROBES = ("linear", "conv")
DEPTH_METRICS = ("abs_rel", "rmse", "delta1", "delta2", "delta3")
CLUSTER_METRICS = ("silhouette", "knn_acc", "knn_bal_acc", "linear_acc", "linear_bal_acc", "chance_acc")
# Bumped whenever the extraction path changes what a cached token means.
EXTRACTION_VERSION = 1


class ProbeInputError(ValueError):
    """Input the user can fix (layer out of range, dataset without depth or seg, ...); one sentence."""


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass
class DepthProbeConfig:
    kind: str = "linear"  # "linear": per-token linear map to a depth patch + bilinear upsampling
    steps: int = 600
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    # Ground truth and predictions live at this mosaic height; the width keeps the mosaic's
    # aspect ratio (two 96x96 cameras side by side -> 48 x 96). Half the dataset resolution keeps
    # object edges while staying cheap for a probe trained on a CPU.
    height: int = 48
    subpixel: int = 4  # the linear probe predicts a (subpixel x subpixel) depth patch per token
    conv_channels: int = 64
    seed: int = 0

    def __post_init__(self):
        if self.kind not in PROBES:
            raise ValueError(f"probe kind ({self.kind!r}) must be one of {PROBES}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps ({self.steps}) and batch_size ({self.batch_size}) must be >= 1")
        if not self.lr > 0 or self.weight_decay < 0:
            raise ValueError(f"lr ({self.lr}) must be > 0 and weight_decay ({self.weight_decay}) >= 0")
        if self.height < 4:
            raise ValueError(f"height ({self.height}) must be >= 4 pixels")
        if self.subpixel < 1 or self.conv_channels < 1:
            raise ValueError(f"subpixel ({self.subpixel}) and conv_channels ({self.conv_channels}) must be >= 1")


@dataclass
class ProbeConfig:
    samples: int = 256  # current frames drawn from the dataset (train + held-out)
    heldout_fraction: float = 0.25  # of the episodes; their frames are only ever predicted
    seed: int = 0
    layer: int | str = "middle"  # a block index, "middle" or "all"
    depth: DepthProbeConfig = field(default_factory=DepthProbeConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    figure_rows: int = 4
    extract_batch: int = 16
    device: str = "cpu"

    def __post_init__(self):
        if self.samples < 2:
            raise ValueError(f"samples ({self.samples}) must be >= 2 (some to fit, some to evaluate)")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction ({self.heldout_fraction}) must be in (0, 1)")
        if isinstance(self.layer, str) and self.layer not in ("middle", "all"):
            raise ValueError(f"layer ({self.layer!r}) must be a block index, 'middle' or 'all'")
        if isinstance(self.layer, int) and self.layer < 0:
            raise ValueError(f"layer ({self.layer}) must be >= 0")
        if self.figure_rows < 1 or self.extract_batch < 1:
            raise ValueError(
                f"figure_rows ({self.figure_rows}) and extract_batch ({self.extract_batch}) must be >= 1"
            )


def parse_layer(text: str) -> int | str:
    """CLI value -> block index, "middle" or "all"."""
    text = text.strip().lower()
    if text in ("middle", "all"):
        return text
    try:
        return int(text)
    except ValueError:
        raise ProbeInputError(f"--layer must be a block index, 'middle' or 'all', got {text!r}") from None


def resolve_layers(layer: int | str, num_layers: int, name: str = "the checkpoint") -> list[int]:
    """Block indices to probe for a backbone with `num_layers` video blocks."""
    if layer == "all":
        return list(range(num_layers))
    if layer == "middle":
        # The paper probes "the intermediate layers"; for an even count this is the upper middle.
        return [num_layers // 2]
    if not 0 <= int(layer) < num_layers:
        raise ProbeInputError(
            f"layer {layer} is out of range for {name}: it has {num_layers} video blocks, "
            f"so the layer must be in 0..{num_layers - 1} (or 'middle', 'all')"
        )
    return [int(layer)]


# --------------------------------------------------------------------------------------------
# Samples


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
    from model.data import split_episodes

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
    import h5py

    keys = [f"{c}_rgb" for c in cameras] + list(schema.STATE_KEYS)
    out: list[dict | None] = [None] * len(samples)
    with h5py.File(path, "r") as f:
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
    """Per-sample mosaics (CAMERAS side by side, model.preprocess layout).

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
    import h5py

    from model.preprocess import mosaic_images, mosaic_maps

    cams = info.cameras
    rgb, depth, seg = [None] * len(samples), [None] * len(samples), [None] * len(samples)
    with h5py.File(info.path, "r") as f:
        for ep, idx in _by_episode(samples).items():
            obs = f["data"][ep]["obs"]
            steps = [samples.steps[i] for i in idx]
            # model.preprocess returns a float (k, 3, Hm, Wm) mosaic in [0, 1]; back to uint8 HWC
            m_rgb = mosaic_images([obs[f"{c}_rgb"][steps] for c in cams], cameras=cams)
            m_rgb = (m_rgb * 255.0).round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()  # (k, Hm, Wm, 3)
            m_depth = m_seg = None
            if info.has_depth:
                m_depth = mosaic_maps([obs[f"{c}_depth"][steps] for c in cams], kind="depth", cameras=cams).numpy()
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
    import torch
    import torch.nn.functional as F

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


# --------------------------------------------------------------------------------------------
# Depth metrics


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """The standard monocular-depth metrics (Eigen et al. 2014) over valid pixels.

    AbsRel = mean |d - d*| / d*, RMSE = sqrt(mean (d - d*)^2) in metres, and delta_k = share of
    pixels with max(d / d*, d* / d) < 1.25^k. Pooled over all pixels of all samples.
    """
    if mask is None:
        mask = valid_depth(gt)
    d, g = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    if d.size == 0:
        return {k: float("nan") for k in DEPTH_METRICS} | {"pixels": 0}
    d = np.clip(d, *schema.DEPTH_RANGE)
    ratio = np.maximum(d / g, g / d)
    return {
        "abs_rel": float(np.mean(np.abs(d - g) / g)),
        "rmse": float(np.sqrt(np.mean((d - g) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
        "pixels": int(d.size),
    }


def camera_metrics(pred: np.ndarray, gt: np.ndarray, cameras) -> dict[str, dict]:
    """depth_metrics per camera: the mosaic's width splits evenly among `cameras`, in order.

    The wrist camera sees the fingers a few centimetres away, where a small error is a large
    relative one, so its AbsRel is usually far above the third-person camera's.
    """
    W, n = gt.shape[-1], len(cameras)
    return {c: depth_metrics(pred[..., i * W // n : (i + 1) * W // n], gt[..., i * W // n : (i + 1) * W // n])
            for i, c in enumerate(cameras)}


def depth_prior(train_depth: np.ndarray) -> np.ndarray:
    """The token-free baseline: per-pixel geometric mean of the training depth maps (Ho, Wo).

    It already knows the fixed scene layout and where the wrist camera sees its fingers; a probe
    only shows that tokens encode depth when it beats this prior on held-out frames.
    """
    valid = valid_depth(train_depth)
    logd = np.log(np.clip(train_depth, *schema.DEPTH_RANGE))
    count = valid.sum(0)
    overall = float(logd[valid].mean()) if valid.any() else 0.0
    mean = np.where(count > 0, (logd * valid).sum(0) / np.maximum(count, 1), overall)
    return np.exp(mean).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Depth probes


def _probe_modules():
    """The probe networks, built lazily so that importing this module does not import torch."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    class LinearDepthProbe(nn.Module):
        """Per-token linear map to an (r x r) log-depth patch, then bilinear to the output size.

        A linear read-out is the usual frozen-feature probe (DINOv2's linear depth evaluation reads
        depth from patch tokens with one linear layer and upsamples); predicting a sub-token patch
        lets even a linear probe place an edge inside a token.
        """

        def __init__(self, dim: int, grid: tuple[int, int], out_size: tuple[int, int], r: int):
            super().__init__()
            self.grid, self.out_size, self.r = grid, out_size, r
            self.proj = nn.Linear(dim, r * r)
            self.prior = nn.Parameter(torch.zeros(out_size))  # (Ho, Wo) log-depth map, set by the fit

        def forward(self, tokens):  # tokens (B, N, D) -> (B, Ho, Wo) log depth
            B = tokens.shape[0]
            h, w = self.grid
            r = self.r
            x = self.proj(tokens)  # (B, h*w, r*r)
            x = x.view(B, h, w, r, r).permute(0, 1, 3, 2, 4).reshape(B, 1, h * r, w * r)  # (B, 1, h*r, w*r)
            return F.interpolate(x, size=self.out_size, mode="bilinear", align_corners=False)[:, 0] + self.prior

    class ConvDepthProbe(nn.Module):
        """A small decoder: 1x1 projection, then (2x upsample, 3x3 conv, GELU) blocks up to about
        half the output size, a 3x3 output conv and bilinear resizing to the output size."""

        def __init__(self, dim: int, grid: tuple[int, int], out_size: tuple[int, int], channels: int):
            super().__init__()
            self.grid, self.out_size = grid, out_size
            self.inp = nn.Sequential(nn.Conv2d(dim, channels, 1), nn.GELU())
            ups = max(0, math.ceil(math.log2(max(out_size[0] / grid[0], 1.0))) - 1)
            self.blocks = nn.ModuleList(
                nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                              nn.Conv2d(channels, channels, 3, padding=1), nn.GELU())
                for _ in range(ups)
            )
            self.out = nn.Conv2d(channels, 1, 3, padding=1)
            self.prior = nn.Parameter(torch.zeros(out_size))  # (Ho, Wo) log-depth map, set by the fit

        def forward(self, tokens):  # tokens (B, N, D) -> (B, Ho, Wo) log depth
            B, N, D = tokens.shape
            h, w = self.grid
            x = tokens.transpose(1, 2).reshape(B, D, h, w)  # (B, D, h, w)
            x = self.inp(x)  # (B, C, h, w)
            for block in self.blocks:
                x = block(x)  # (B, C, 2h, 2w) each
            x = self.out(x)  # (B, 1, h', w')
            return F.interpolate(x, size=self.out_size, mode="bilinear", align_corners=False)[:, 0] + self.prior

    return torch, LinearDepthProbe, ConvDepthProbe


@dataclass
class FittedDepthProbe:
    module: object  # the torch module
    mean: np.ndarray  # (D,) feature standardization from training samples
    std: np.ndarray
    losses: list[float]

    def predict(self, tokens: np.ndarray, batch: int = 64) -> np.ndarray:
        """(S, N, D) tokens -> (S, Ho, Wo) depth in metres."""
        import torch

        self.module.eval()
        out = []
        with torch.no_grad():
            for i in range(0, len(tokens), batch):
                x = torch.from_numpy(((tokens[i : i + batch] - self.mean) / self.std).astype(np.float32))
                out.append(torch.exp(self.module(x)).numpy())
        return np.clip(np.concatenate(out), *schema.DEPTH_RANGE).astype(np.float32)


def fit_depth_probe(
    tokens: np.ndarray, depth: np.ndarray, grid: tuple[int, int], cfg: DepthProbeConfig, progress=None
) -> FittedDepthProbe:
    """Train a probe on frozen tokens (S, N, D) to predict depth (S, Ho, Wo).

    prediction = per-pixel log-depth map (initialised at `depth_prior` of these training maps)
    + a read-out of the tokens (initialised at zero). Loss: L1 on log depth over valid pixels,
    relative like AbsRel. The same seed gives the same initialisation and the same batch order
    for every checkpoint.
    """
    torch, Linear, Conv = _probe_modules()
    S, N, D = tokens.shape
    if grid[0] * grid[1] != N:
        raise ValueError(f"token grid {grid} has {grid[0] * grid[1]} cells, but there are {N} tokens")
    out_size = tuple(depth.shape[1:])
    flat = tokens.reshape(-1, D)  # (S*N, D)
    mean = flat.mean(0).astype(np.float32)
    std = (flat.std(0) + 1e-6).astype(np.float32)
    x_all = torch.from_numpy(((tokens - mean) / std).astype(np.float32))  # (S, N, D)
    mask_all = torch.from_numpy(valid_depth(depth))  # (S, Ho, Wo)
    y_all = torch.from_numpy(np.log(np.clip(depth, *schema.DEPTH_RANGE)).astype(np.float32))

    torch.manual_seed(cfg.seed)
    if cfg.kind == "linear":
        module = Linear(D, grid, out_size, cfg.subpixel)
        last = module.proj
    else:
        module = Conv(D, grid, out_size, cfg.conv_channels)
        last = module.out
    # Start exactly as the token-free per-pixel prior of the training maps (zero-init read-out,
    # DiT-style, plus a trainable per-pixel log-depth map initialised at the prior). The scene
    # layout and the wrist camera's fingers are then not credited to the tokens: a shared
    # per-token map cannot know where in the mosaic a token sits (RoPE puts position into
    # attention, not into the token), and whatever the probe gains over the prior row of the
    # table is information the tokens carry. Random initial weights would also add a log-depth
    # error of std ~0.6 that a short probe run never fully removes.
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        module.prior.copy_(torch.from_numpy(np.log(depth_prior(depth))))
    opt = torch.optim.AdamW(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, 0xD3])
    losses = []
    module.train()
    for step in range(cfg.steps):
        idx = torch.from_numpy(rng.choice(S, min(cfg.batch_size, S), replace=False))
        pred = module(x_all[idx])  # (B, Ho, Wo)
        m = mask_all[idx]
        loss = (pred - y_all[idx]).abs()[m].mean() if m.any() else pred.sum() * 0.0
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if progress is not None:
            progress.update(1)
    return FittedDepthProbe(module, mean, std, losses)


def probe_depth(
    tokens: np.ndarray, grid, depth: np.ndarray, samples: SampleSet, cfg: DepthProbeConfig, progress=None,
    cameras=None,
) -> tuple[dict, np.ndarray]:
    """Fit on training-episode samples, score on held-out ones -> (metrics, held-out predictions)."""
    tr, te = samples.train_idx, samples.heldout_idx
    probe = fit_depth_probe(tokens[tr], depth[tr], grid, cfg, progress)
    pred = probe.predict(tokens[te])  # (S_held, Ho, Wo)
    metrics = depth_metrics(pred, depth[te])
    metrics["train_loss_last"] = float(np.mean(probe.losses[-20:]))
    if cameras:
        metrics["per_camera"] = camera_metrics(pred, depth[te], cameras)
    return metrics, pred


# --------------------------------------------------------------------------------------------
# Token clustering on one layer


def probe_clusters(tokens: np.ndarray, grid, seg: np.ndarray, samples: SampleSet, cfg: ClusterConfig):
    """-> (metrics, (xy, labels) of the embedding drawn in the figure)."""
    S, N, D = tokens.shape
    labels, _ = token_labels(seg, grid, len(schema.CLASS_NAMES), cfg.purity)  # (S, N), -1 = dropped
    tr, te = samples.train_idx, samples.heldout_idx
    fit_x, fit_y = tokens[tr].reshape(-1, D), labels[tr].reshape(-1)
    q_x, q_y = tokens[te].reshape(-1, D), labels[te].reshape(-1)
    fit_x, fit_y = fit_x[fit_y >= 0], fit_y[fit_y >= 0]
    q_x, q_y = q_x[q_y >= 0], q_y[q_y >= 0]
    metrics = cluster_metrics(fit_x, fit_y, q_x, q_y, cfg)
    metrics["tokens_total"] = int(S * N)
    metrics["tokens_kept"] = int((labels >= 0).sum())
    metrics["kept_fraction"] = float((labels >= 0).mean())
    # The figure shows held-out tokens only, a class-balanced seeded subset.
    pick = balanced_pick(q_y, cfg.embed_tokens_per_class, cfg.seed)
    xy = embed_2d(q_x[pick], cfg.embed, cfg.seed) if len(pick) else np.zeros((0, 2))
    return metrics, (xy, q_y[pick])


# --------------------------------------------------------------------------------------------
# Token extraction and its cache


@dataclass
class TokenFeatures:
    """Current-frame video tokens of one checkpoint on a SampleSet.

    tokens: {layer: (S, N, D) float32}; grid (h, w): the N = h*w tokens tile the image mosaic
    row-major (model.preprocess layout); num_layers: video blocks of the backbone.
    """

    tokens: dict[int, np.ndarray]
    grid: tuple[int, int]
    num_layers: int


def file_fingerprint(path: Path, full_hash_below: int = 512 << 20) -> str:
    """Content hash for files under 512 MiB (every CPU preset), size + mtime above (the 5B preset's
    weights would take a minute to hash on every probe)."""
    st = path.stat()
    if st.st_size <= full_hash_below:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        return h.hexdigest()
    return f"{st.st_size}:{st.st_mtime_ns}"


def checkpoint_fingerprint(folder: Path) -> str:
    """Hash of what decides the tokens: config, backbone and autoencoder weights, statistics."""
    from model import checkpoint as ck

    parts = [f"v{EXTRACTION_VERSION}"]
    for name in (ck.CONFIG, ck.MODEL, ck.AUTOENCODER, ck.STATS):
        p = Path(folder) / name
        parts.append(f"{name}={file_fingerprint(p) if p.is_file() else 'missing'}")
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:20]


def dataset_fingerprint(path: Path) -> str:
    st = Path(path).stat()
    return f"{Path(path).resolve()}:{st.st_size}:{st.st_mtime_ns}"


class FeatureCache:
    """One .npz per (checkpoint fingerprint, sample-set key, layer) under `root`."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def _path(self, ckpt: str, samples_key: str, layer: int) -> Path:
        return self.root / ckpt / f"{samples_key}_layer{layer:03d}.npz"

    def load(self, ckpt: str, samples_key: str, layer: int):
        """-> (tokens (S, N, D), grid, num_layers) or None."""
        p = self._path(ckpt, samples_key, layer)
        if not p.is_file():
            return None
        try:
            with np.load(p) as z:
                return z["tokens"], tuple(int(v) for v in z["grid"]), int(z["num_layers"])
        except (OSError, ValueError, KeyError):
            return None  # a damaged entry is re-extracted

    def save(self, ckpt: str, samples_key: str, layer: int, tokens, grid, num_layers) -> None:
        p = self._path(ckpt, samples_key, layer)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.stem + ".tmp.npz")
        np.savez(tmp, tokens=tokens, grid=np.asarray(grid), num_layers=np.asarray(num_layers))
        tmp.replace(p)


def default_cache_dir() -> Path:
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "geosem" / "probe"


class TokenExtractor:
    """Current-frame video tokens of a frozen checkpoint, exactly as its policy would compute them.

    Each observation goes through the deployed policy's own preprocessing
    (`WAMPolicy.encode_observation`: mosaic, autoencoder, latent and state normalization, cached
    instruction states); `GeoSemWAM.video_tokens` then runs the video expert on the clean current
    frame only, so no future frame and no noise enter (the reference design: current-frame
    tokens attend only to current-frame tokens).
    """

    def __init__(self, path: Path, device: str = "cpu"):
        from model import checkpoint as ck

        self.folder = ck.resolve(Path(path))
        self.name = str(path)
        self.device = device
        self.fingerprint = checkpoint_fingerprint(self.folder)
        try:
            config = json.loads((self.folder / ck.CONFIG).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ck.CheckpointError(f"checkpoint {self.folder} has no readable {ck.CONFIG} ({e})") from None
        self.model_config = _model_config(config, self.folder)
        self.num_layers = int(self.model_config.depth)
        self._policy = None

    def _load(self):
        if self._policy is None:
            from model.policy import WAMPolicy

            self._policy = WAMPolicy(self.folder, device=self.device)
        return self._policy

    def extract(self, observations: list[dict], layers: list[int], batch: int, progress=None):
        """-> ({layer: (S, N, D) float32}, grid (h, w))."""
        import torch

        policy = self._load()
        chunks: dict[int, list[np.ndarray]] = {layer: [] for layer in layers}
        with torch.no_grad():
            for i in range(0, len(observations), batch):
                obs = observations[i : i + batch]
                inputs = [policy.encode_observation(o) for o in obs]
                latent0 = torch.cat([x["latent0"] for x in inputs])  # (B, C, h, w)
                state = torch.cat([x["state"] for x in inputs])  # (B, S)
                text, mask = _pad_text([x["text"] for x in inputs], [x["text_mask"] for x in inputs])
                out = policy.model.video_tokens(latent0, state, text, mask, layers)  # {layer: (B, N, D)}
                for layer in layers:
                    chunks[layer].append(out[layer].float().cpu().numpy())
                if progress is not None:
                    progress.update(len(obs))
        return {layer: np.concatenate(chunks[layer]) for layer in layers}, tuple(policy.model.token_grid)


def _pad_text(states: list, masks: list):
    """Per-sample (1, L_i, Dt) states and (1, L_i) masks -> (B, L, Dt), (B, L) padded with False,
    so samples with instructions of different lengths share one forward."""
    import torch

    L = max(s.shape[1] for s in states)
    out_s = torch.zeros(len(states), L, states[0].shape[-1], dtype=states[0].dtype, device=states[0].device)
    out_m = torch.zeros(len(states), L, dtype=torch.bool, device=states[0].device)
    for i, (s, m) in enumerate(zip(states, masks)):
        out_s[i, : s.shape[1]] = s[0]
        out_m[i, : m.shape[1]] = m[0].bool()
    return out_s, out_m


def _model_config(config: dict, folder: Path):
    """The ModelConfig a checkpoint's run config (config.json, key "model") describes."""
    from model import checkpoint as ck
    from model.config import ModelConfig

    if "model" not in config:
        raise ck.CheckpointError(f"{folder / ck.CONFIG} has no model section: not a geosem checkpoint")
    try:
        return ModelConfig.from_dict(config["model"])
    except (TypeError, ValueError) as e:
        raise ck.CheckpointError(f"{folder / ck.CONFIG} holds a model config this version cannot read ({e})") from None


def features_for(
    extractor: TokenExtractor,
    layers: list[int],
    samples: SampleSet,
    samples_key: str,
    observations,
    cache: FeatureCache | None,
    batch: int,
    progress_factory=None,
) -> tuple[TokenFeatures, bool]:
    """Tokens of `layers` from the cache, extracting only the missing ones -> (features, extracted?)."""
    tokens: dict[int, np.ndarray] = {}
    grid = None
    missing = []
    for layer in layers:
        hit = cache.load(extractor.fingerprint, samples_key, layer) if cache else None
        if hit is not None and len(hit[0]) == len(samples):
            tokens[layer], grid, _ = hit
        else:
            missing.append(layer)
    if missing:
        obs = observations() if callable(observations) else observations
        bar = progress_factory(total=len(obs), desc=f"extract {Path(extractor.name).name}") if progress_factory else None
        new, grid = extractor.extract(obs, missing, batch, bar)
        if bar is not None:
            bar.close()
        for layer, t in new.items():
            tokens[layer] = t
            if cache:
                cache.save(extractor.fingerprint, samples_key, layer, t, grid, extractor.num_layers)
    return TokenFeatures(tokens, tuple(grid), extractor.num_layers), bool(missing)


# --------------------------------------------------------------------------------------------
# The whole probe


@dataclass
class CheckpointResult:
    name: str
    fingerprint: str
    num_layers: int
    grid: tuple[int, int]
    dim: int
    layers: dict[int, dict] = field(default_factory=dict)  # layer -> {"depth": {...}, "cluster": {...}}
    extracted: bool = True
    figure_layer: int | None = None
    seconds: dict = field(default_factory=dict)  # wall time of extraction, depth probe, clustering


def _label(name: str) -> str:
    """The checkpoint as the user named it: unique where the folder names are not
    (runA/export and runB/export)."""
    return str(name).rstrip("/") or str(name)


def run_probe(
    checkpoints: list[str | Path],
    data: str | Path,
    out: str | Path,
    cfg: ProbeConfig,
    cache_dir: Path | None = None,
    extractor_factory=TokenExtractor,
    progress: bool = True,
    log=print,
) -> dict:
    """Probe every checkpoint on identical samples with identical probe recipes; write the report.

    Returns the probe.json content. `extractor_factory(path, device)` builds a TokenExtractor
    (tests pass one with planted features).
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    info = schema.validate(data)
    if not (info.has_depth or info.has_seg):
        raise ProbeInputError(
            f"{info.path} has neither depth nor segmentation observations, so there is nothing to probe"
        )
    skipped = {}
    if not info.has_depth:
        skipped["depth"] = f"{info.path.name} has no depth observations"
        log(f"note: depth probe skipped: {skipped['depth']}")
    if not info.has_seg:
        skipped["cluster"] = f"{info.path.name} has no segmentation observations"
        log(f"note: token clustering skipped: {skipped['cluster']}")

    samples = select_samples(info, cfg.samples, cfg.heldout_fraction, cfg.seed)
    skey = samples.key(dataset_fingerprint(info.path))
    targets = load_targets(info, samples, cfg.depth.height)
    cache = FeatureCache(cache_dir) if cache_dir is not None else None
    observations = None

    def get_obs():
        nonlocal observations
        if observations is None:
            observations = read_observations(info.path, samples, info.cameras)
        return observations

    bar = (lambda **kw: tqdm(**kw, leave=False)) if progress else None
    extractors = [extractor_factory(Path(c), cfg.device) for c in checkpoints]
    # Check every layer request before any extraction, so a typo fails in seconds.
    plan = [resolve_layers(cfg.layer, ex.num_layers, _label(ex.name)) for ex in extractors]
    results: list[CheckpointResult] = []
    preds_for_figure, panels = [], []
    for ex, layers in zip(extractors, plan):
        t_ex = time.perf_counter()
        feats, extracted = features_for(ex, layers, samples, skey, get_obs, cache, cfg.extract_batch, bar)
        res = CheckpointResult(_label(ex.name), ex.fingerprint, feats.num_layers, feats.grid,
                               int(next(iter(feats.tokens.values())).shape[-1]), extracted=extracted)
        res.seconds = {"extract": time.perf_counter() - t_ex, "depth": 0.0, "cluster": 0.0}
        res.figure_layer = layers[len(layers) // 2] if cfg.layer == "all" else layers[0]
        for layer in layers:
            tok = feats.tokens[layer]
            entry = {}
            t_d = time.perf_counter()
            if targets.depth is not None:
                pb = bar(total=cfg.depth.steps, desc=f"depth probe {res.name} L{layer}") if bar else None
                entry["depth"], pred = probe_depth(tok, feats.grid, targets.depth, samples, cfg.depth, pb,
                                                   cameras=info.cameras)
                if pb is not None:
                    pb.close()
                if layer == res.figure_layer:
                    preds_for_figure.append(pred)
            t_c = time.perf_counter()
            res.seconds["depth"] += t_c - t_d
            if targets.seg is not None:
                entry["cluster"], panel = probe_clusters(tok, feats.grid, targets.seg, samples, cfg.cluster)
                if layer == res.figure_layer:
                    panels.append((f"{res.name} (layer {layer})", *panel))
            res.seconds["cluster"] += time.perf_counter() - t_c
            res.layers[layer] = entry
        results.append(res)

    figures = {}
    held = samples.heldout_idx
    if targets.depth is not None:
        rows = held[np.linspace(0, len(held) - 1, min(cfg.figure_rows, len(held))).round().astype(int)]
        pos = np.searchsorted(held, rows)
        figures["depth"] = "probe_depth.png"
        plot_depth(targets.rgb[rows], [p[pos] for p in preds_for_figure], targets.depth[rows],
                   [f"{r.name} L{r.figure_layer}" for r in results], out / figures["depth"])
    if targets.seg is not None:
        figures["clusters"] = "probe_clusters.png"
        plot_embeddings(panels, schema.CLASS_NAMES, out / figures["clusters"], cfg.cluster.embed)
    if any(len(r.layers) > 1 for r in results):
        figures["layers"] = "probe_layers.png"
        plot_layer_curves(results, out / figures["layers"])

    prior = None
    if targets.depth is not None:
        tr = samples.train_idx
        prior_pred = np.broadcast_to(depth_prior(targets.depth[tr]), targets.depth[held].shape)
        prior = depth_metrics(prior_pred, targets.depth[held])
        prior["per_camera"] = camera_metrics(prior_pred, targets.depth[held], info.cameras)
    report = {
        "dataset": str(info.path),
        "config": _config_dict(cfg),
        "samples": samples.to_dict() | {"num_train": int(len(samples.train_idx)), "num_heldout": int(len(held))},
        "depth_resolution": list(targets.depth.shape[1:]) if targets.depth is not None else None,
        "skipped": skipped,
        "depth_prior": prior,
        "checkpoints": [_result_dict(r) for r in results],
        "figures": figures,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    (out / "probe.json").write_text(json.dumps(_nan_to_none(report), indent=2, default=_json_default))
    return report


def _nan_to_none(o):
    """Undefined metrics (a single class, no valid pixel) become JSON null, not the non-standard NaN."""
    if isinstance(o, dict):
        return {k: _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _config_dict(cfg: ProbeConfig) -> dict:
    d = asdict(cfg)
    return d


def _result_dict(r: CheckpointResult) -> dict:
    return {
        "name": r.name,
        "fingerprint": r.fingerprint,
        "num_layers": r.num_layers,
        "token_grid": list(r.grid),
        "token_dim": r.dim,
        "extracted": r.extracted,
        "figure_layer": r.figure_layer,
        "layers": {str(k): v for k, v in r.layers.items()},
        "seconds": {k: round(v, 2) for k, v in r.seconds.items()},
    }


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


# --------------------------------------------------------------------------------------------
# Table and figures


def format_table(report: dict) -> str:
    """Rows: checkpoint (x layer); columns: depth metrics, then clustering metrics."""
    cols = [("AbsRel", "depth", "abs_rel", "{:.3f}"), ("RMSE", "depth", "rmse", "{:.3f}"),
            ("d<1.25", "depth", "delta1", "{:.3f}"), ("d<1.25^2", "depth", "delta2", "{:.3f}"),
            ("d<1.25^3", "depth", "delta3", "{:.3f}"), ("silh", "cluster", "silhouette", "{:.3f}"),
            ("kNN", "cluster", "knn_acc", "{:.3f}"), ("kNN-bal", "cluster", "knn_bal_acc", "{:.3f}"),
            ("lin", "cluster", "linear_acc", "{:.3f}"), ("lin-bal", "cluster", "linear_bal_acc", "{:.3f}"),
            ("chance", "cluster", "chance_acc", "{:.3f}"), ("bal-chance", "cluster", "chance_bal_acc", "{:.3f}"),
            ("kept", "cluster", "kept_fraction", "{:.2f}")]
    rows = []
    for ck in report["checkpoints"]:
        for layer, entry in ck["layers"].items():
            cells = [ck["name"], str(layer), f"{ck['token_grid'][0]}x{ck['token_grid'][1]}"]
            for _, part, key, fmt in cols:
                v = entry.get(part, {}).get(key)
                cells.append("-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v))
            rows.append(cells)
    if report.get("depth_prior"):
        prior = report["depth_prior"]
        cells = ["(per-pixel mean depth)", "-", "-"]
        for _, part, key, fmt in cols:
            v = prior.get(key) if part == "depth" else None
            cells.append("-" if v is None else fmt.format(v))
        rows.append(cells)
    header = ["checkpoint", "layer", "grid"] + [c[0] for c in cols]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def plot_depth(rgb: np.ndarray, preds: list[np.ndarray], gt: np.ndarray, names: list[str], path: Path):
    """Rows: held-out samples; columns: RGB | probe depth per checkpoint | ground truth (Fig. 3c).

    One colour scale per row, from the ground truth's valid pixels, so the columns compare.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, cols = len(gt), 2 + len(preds)
    aspect = gt.shape[2] / gt.shape[1]
    fig, axes = plt.subplots(n, cols, figsize=(cols * 1.6 * aspect, n * 1.6 + 0.4), squeeze=False)
    for i in range(n):
        valid = valid_depth(gt[i])
        lo, hi = (np.percentile(gt[i][valid], [1, 99]) if valid.any() else schema.DEPTH_RANGE)
        panels = [("RGB", rgb[i], None)] + [(nm, p[i], "d") for nm, p in zip(names, preds)] + [("ground truth", gt[i], "d")]
        for j, (title, img, kind) in enumerate(panels):
            ax = axes[i][j]
            if kind is None:
                ax.imshow(img)
            else:
                ax.imshow(img, cmap="magma_r", vmin=lo, vmax=hi, interpolation="nearest")
            if i == 0:
                ax.set_title(title, fontsize=7)
            ax.axis("off")
    fig.suptitle("depth probe on frozen video tokens, held-out episodes", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_layer_curves(results: list[CheckpointResult], path: Path):
    """Per-layer AbsRel and kNN accuracy, one line per checkpoint (`--layer all`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for r in results:
        layers = sorted(r.layers)
        for ax, part, key in ((axes[0], "depth", "abs_rel"), (axes[1], "cluster", "knn_acc")):
            ys = [r.layers[k].get(part, {}).get(key, float("nan")) for k in layers]
            ax.plot(layers, ys, marker="o", label=r.name)
    axes[0].set_title("depth probe AbsRel (lower is better)", fontsize=9)
    axes[1].set_title("kNN class accuracy (higher is better)", fontsize=9)
    for ax in axes:
        ax.set_xlabel("video block")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
