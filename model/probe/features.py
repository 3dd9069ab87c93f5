"""Current-frame tokens of frozen checkpoints and their cache: fingerprints of what decides a
token, one .npz per (checkpoint, sample set, layer), extraction through the deployed policy."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from geosem_common.lifetime import partial_path
from geosem_common.outputs import disk_writes
from model.training import checkpoint as ck
from model.policy.policy import WAMPolicy
from model.probe.samples import SampleSet

# Bumped whenever the extraction path changes what a cached token means.
EXTRACTION_VERSION = 1


@dataclass
class TokenFeatures:
    """Current-frame video tokens of one checkpoint on a SampleSet.

    tokens: {layer: (S, N, D) float32}; grid (h, w): the N = h*w tokens tile the image mosaic
    row-major (model.network.preprocess layout); num_layers: video blocks of the backbone.
    """

    tokens: dict[int, np.ndarray]
    grid: tuple[int, int]
    num_layers: int


def checkpoint_fingerprint(folder: Path) -> str:
    """Hash of what decides the tokens: config, backbone and autoencoder weights, statistics."""
    parts = [f"v{EXTRACTION_VERSION}"]
    for name in (ck.CONFIG, ck.MODEL, ck.AUTOENCODER, ck.STATS):
        p = Path(folder) / name
        parts.append(f"{name}={ck.file_fingerprint(p) if p.is_file() else 'missing'}")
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
        tmp = partial_path(p)  # np.savez is given a file: to a name it would add ".npz"
        with disk_writes(p, needed=np.asarray(tokens).nbytes, kept="nothing was written to the feature cache "
                         "(free some space there, or pass --no-cache)", partial=tmp):
            with open(tmp, "wb") as f:
                np.savez(f, tokens=tokens, grid=np.asarray(grid), num_layers=np.asarray(num_layers))
            tmp.replace(p)


def default_cache_dir() -> Path:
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
        self.folder = ck.resolve(Path(path))
        ck.verify_checksums(self.folder, (ck.MODEL, ck.AUTOENCODER))  # a damaged file fails before any sample is read
        self.name = str(path)
        self.device = device
        self.fingerprint = checkpoint_fingerprint(self.folder)
        # the config alone (no weights) says how many blocks there are, so a bad --layer fails fast
        config = ck.read_config(self.folder)
        self.model_config = ck.model_config(config, self.folder)
        # the camera resolution it was trained on (its data's), which the probed data must have
        self.resolution = int(config.get("layout", {}).get("resolution", self.model_config.image_size)[0])
        self.num_layers = int(self.model_config.depth)
        self._policy = None

    def _load(self):
        if self._policy is None:
            self._policy = WAMPolicy(self.folder, device=self.device)
        return self._policy

    def extract(self, observations: list[dict], layers: list[int], batch: int, progress=None):
        """-> ({layer: (S, N, D) float32}, grid (h, w))."""
        policy = self._load()
        chunks: dict[int, list[np.ndarray]] = {layer: [] for layer in layers}
        with torch.no_grad():
            for i in range(0, len(observations), batch):
                obs = observations[i : i + batch]
                inputs = [policy.encode_observation(o) for o in obs]
                latent0 = torch.cat([x["latent0"] for x in inputs])  # (B, C, h, w)
                state = torch.cat([x["state"] for x in inputs])  # (B, S)
                text, mask = _pad_text([x["text"] for x in inputs], [x["text_mask"] for x in inputs])
                pixels = torch.cat([x["pixels"] for x in inputs]) if inputs[0]["pixels"] is not None else None
                out = policy.model.video_tokens(latent0, state, text, mask, layers, pixels)  # {layer: (B, N, D)}
                for layer in layers:
                    chunks[layer].append(out[layer].float().cpu().numpy())
                if progress is not None:
                    progress.update(len(obs))
        return {layer: np.concatenate(chunks[layer]) for layer in layers}, tuple(policy.model.token_grid)


def _pad_text(states: list, masks: list):
    """Per-sample (1, L_i, Dt) states and (1, L_i) masks -> (B, L, Dt), (B, L) padded with False,
    so samples with instructions of different lengths share one forward."""
    L = max(s.shape[1] for s in states)
    out_s = torch.zeros(len(states), L, states[0].shape[-1], dtype=states[0].dtype, device=states[0].device)
    out_m = torch.zeros(len(states), L, dtype=torch.bool, device=states[0].device)
    for i, (s, m) in enumerate(zip(states, masks)):
        out_s[i, : s.shape[1]] = s[0]
        out_m[i, : m.shape[1]] = m[0].bool()
    return out_s, out_m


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
