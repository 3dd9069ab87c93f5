"""Small real files made without the simulator or training: a dataset written by the project's
own writer from synthetic episodes, and an untrained checkpoint in the real checkpoint layout.
Both take a fraction of a second, for tests of what reads them (the CLI's refusals above all).

Also the tests' tiny model and training config, and stand-ins that make a test deterministic: a
clock that moves a known amount per reading, an environment that skips rendering for tests of
what reads the simulator state alone, and a policy that holds its episodes until told to go on.
"""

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

TINY_TRAIN = {"steps": 12, "ae_steps": 10, "batch_size": 8, "ae_batch_size": 8, "log_every": 1, "val_every": 1000,
              "ckpt_every": 6, "val_windows": 16, "lr": 1e-3, "ae_lr": 2e-3, "num_threads": 1}


def tiny_config(data, variant="geosem", **train):
    """The run config of TINY_MODEL trained on `data` with TINY_TRAIN, updated by `train`."""
    from model.training.runconfig import add_layout, resolve_run_config

    overrides = {f"model.{k}": v for k, v in TINY_MODEL.items()}
    overrides.update({f"train.{k}": v for k, v in {**TINY_TRAIN, **train}.items()})
    return add_layout(resolve_run_config([data], variant, "tiny", None, overrides))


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


class Ticks:
    """A stand-in for time.perf_counter: every reading moves it on by `tick` seconds, so a
    duration measured between two readings is a known multiple of the tick on any machine."""

    def __init__(self, tick: float = 0.25, start: float = 100.0):
        self.tick, self.now, self.readings = tick, start, 0

    def __call__(self) -> float:
        self.now += self.tick
        self.readings += 1
        return self.now

    def perf_counter(self) -> float:  # a module's `time` can be replaced by the clock itself
        return self()


def state_only_env(task: str, scene: str = "base", expert_detour: float = 0.0):
    """An environment at 16 px whose cameras return a black frame without rendering: for tests of
    what reads the simulator state alone (the experts, the failure classifier), where rendering
    was half the time of an episode."""
    from sim.env import make_env

    env = make_env(task, scene, 16, cameras=("third",), modalities=("rgb",), expert_detour=expert_detour)
    black = np.zeros((16, 16, 3), np.uint8)
    env.rig.render = lambda data, name, rgb=True, maps=True: {"rgb": black.copy()}
    return env


class GatedHold:
    """Keeps the TCP where it is and notes each episode it starts (a file per seed in `folder`):
    the episodes of `free` seeds run through, the others wait at their first action until
    `folder/open` exists. An evaluation of it stops in a known state on any machine: the free
    episodes finished, every worker inside a waiting one. Picklable (workers build it)."""

    def __init__(self, folder: str, free: tuple[int, ...] = ()):
        self.folder, self.free, self.seed = Path(folder), set(free), None

    def reset(self, seed=None):
        self.seed = seed
        (self.folder / f"started-{seed}").touch()

    def act(self, obs):
        import time

        while self.seed not in self.free and not (self.folder / "open").exists():
            time.sleep(0.05)
        return np.concatenate([obs["ee_pos"], obs["ee_rot6d"], [0.0]]).astype(np.float32)[None]


def started_seeds(folder: Path) -> set[int]:
    """The seeds of the episodes GatedHold started, from its notes in `folder`."""
    return {int(p.name.split("-", 1)[1]) for p in Path(folder).glob("started-*")}


def wait_until(predicate, bound_s: float, period_s: float = 0.05) -> bool:
    """Poll `predicate` until it holds; False after `bound_s` seconds, a bound for a state that
    should come, never a measure of how fast it comes."""
    import time

    end = time.monotonic() + bound_s
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(period_s)
    return True
