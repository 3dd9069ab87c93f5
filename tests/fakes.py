"""Small real files made without the simulator or training: a dataset written by the project's
own writer from synthetic episodes, and an untrained checkpoint in the real checkpoint layout.
Both take a fraction of a second, for tests of what reads them (the CLI's refusals above all)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from geosem_common import schema

# A network a few hundred times smaller than `tiny`: 32 px cameras, 8 tokens per frame (the
# tests' one tiny model).
TINY_MODEL = {
    "image_size": [32, 32], "aux_size": [16, 32], "depth": 2, "video_dim": 32, "video_ffn": 64,
    "action_dim_model": 32, "action_ffn": 64, "heads": 2, "head_dim": 16, "chunk_size": 8,
    "future_frames": 2, "frame_stride": 4,
    "autoencoder": {"latent_channels": 4, "downsample": 8, "widths": [8, 8, 8]},
    "dense": {"features": 8, "reassemble_channels": [4, 4]},
}


def synthetic_episode(index: int, length: int, res: int, rng):
    from sim.recording import EpisodeRecord

    obs = {}
    for cam in schema.CAMERAS:
        obs[f"{cam}_rgb"] = rng.integers(0, 255, (length, res, res, 3), dtype=np.uint8)
        obs[f"{cam}_depth"] = rng.uniform(0.3, 2.0, (length, res, res)).astype(np.float32)
        obs[f"{cam}_seg"] = rng.integers(0, len(schema.CLASS_NAMES), (length, res, res), dtype=np.uint8)
        obs[f"{cam}_instance"] = np.full((length, res, res), -1, np.int16)
        obs[f"{cam}_extrinsics"] = np.tile(np.eye(4, dtype=np.float32), (length, 1, 1))
    for key, dim in schema.STATE_DIMS.items():
        obs[key] = rng.uniform(-0.5, 0.5, (length, dim)).astype(np.float32)
    actions = rng.uniform(-0.5, 0.5, (length, schema.ACTION_DIM)).astype(np.float32)
    attrs = {"instruction": "put the red cube in the bowl", "seed": index, "task": "easy-pick", "variant": "base",
             "num_samples": length, "success": True, "episode_index": index, "base_seed": 0}
    k = [[res, 0.0, res / 2], [0.0, res, res / 2], [0.0, 0.0, 1.0]]
    return EpisodeRecord(obs, actions, attrs, {c: k for c in schema.CAMERAS})


def write_dataset(path: Path, episodes: int = 3, length: int = 6, res: int = 16, seed: int = 0) -> Path:
    """A complete dataset file in the current schema, written by sim.recording.DatasetWriter."""
    from sim.recording import DatasetWriter

    rng = np.random.default_rng(seed)
    with DatasetWriter(path, res, schema.CAMERAS) as w:
        for i in range(episodes):
            w.add(synthetic_episode(i, length, res, rng))
        w.close()
    return Path(path)


def flip_a_chunk(src: Path, dst: Path, key: str = "data/demo_1/obs/third_rgb", chunk: int = 2) -> Path:
    """A copy of src with one byte flipped inside one stored chunk of `key`."""
    import h5py

    with h5py.File(src, "r") as f:
        info = f[key].id.get_chunk_info(chunk)
    raw = bytearray(Path(src).read_bytes())
    raw[info.byte_offset + info.size // 2] ^= 0xFF
    Path(dst).write_bytes(bytes(raw))
    return Path(dst)


def write_checkpoint(run_dir: Path, data: Path, step: int = 1, seed: int = 0) -> Path:
    """A run folder with one step folder and `last`: the network untrained (seeded init)."""
    import torch

    from model.training import checkpoint as ckpt
    from model.network.autoencoder import ImageAutoencoder
    from model.training.runconfig import add_layout, resolve_run_config
    from model.network.wam import GeoSemWAM

    cfg = add_layout(resolve_run_config([data], "geosem", "tiny", None,
                                        {f"model.{k}": v for k, v in TINY_MODEL.items()}))
    torch.manual_seed(seed)
    wam, ae = GeoSemWAM(cfg.model), ImageAutoencoder(cfg.model.autoencoder)
    channels = cfg.model.autoencoder.latent_channels
    stats = {"action_min": [-1.0] * schema.ACTION_DIM, "action_max": [1.0] * schema.ACTION_DIM,
             "state_min": [-1.0] * schema.STATE_DIM, "state_max": [1.0] * schema.STATE_DIM,
             "latent_mean": [0.0] * channels, "latent_std": [1.0] * channels}
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    ckpt.save_step(run_dir, step, cfg.to_dict(), wam.state_dict(), ae.state_dict(), stats, {"step": step})
    return run_dir
