"""What the WAM stage trains on, prepared once per run: frames, split, normalization, the frozen
autoencoder's latents of every frame (cached in RUN_DIR/cache) and the instruction states.

    data, ae, ae_psnr = prepare_data(run_config, run_config.data, run_dir, dist)   # stage 1 inside
    batch = to_torch(data.batch(starts), device)           # the GeoSemWAM.forward batch
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from geosem_common import schema
from model.training import data as D
from model.training.augment import generator
from model.network.autoencoder import ImageAutoencoder
from model.training.autoencoder_stage import mosaic_to_tensor, train_autoencoder
from model.training.distributed import Dist
from model.training.recolor import Recolorer
from model.training.rng import seed_everything
from model.training.runconfig import RunConfig
from model.training.runlog import MetricsLog
from model.network.cameras import calibration_from_dataset
from model.network.text import TextEncoder
from model.network.waypoints import grasp_phases, normalize_waypoints, waypoint_targets
from model.probe.depth import depth_prior

RECOLOR_DRAWS = 0x5EC0  # the recolouring's own stream of draws (augment.generator's tag)
PRIOR_WINDOWS = 1024  # training windows the mean-depth prior is taken over


@dataclass
class WAMData:
    """What the WAM stage reads: frames, split, stats, latents, text, windows."""

    store: D.FrameStore
    spec: D.WindowSpec
    stats: D.NormStats
    latents: D.LatentCache
    text: D.TextTable
    train_eps: np.ndarray
    val_eps: np.ndarray
    with_depth: bool
    with_seg: bool
    latent_mean: np.ndarray  # (C,)
    latent_std: np.ndarray  # (C,)
    with_pixels: bool = False  # the model has a pixel pathway: batches carry the current frame
    # ((N, 6) normalized grasp and place positions, (N, 2) whether each is ahead) per frame
    # (model/network/waypoints.py), or None
    waypoints: tuple[np.ndarray, np.ndarray] | None = None
    suite: schema.Suite = schema.GEOSEM  # the datasets' (their action and state)
    with_background: bool = False  # batches carry the current frame's background mask (augmentation)
    with_pixel_seg: bool = False  # and its classes for the pathway's segmentation loss (pixel_seg)
    with_objects: bool = False  # and its object mask (the background augmentation's camouflage)
    recolor: Recolorer | None = None  # training batches carry a recoloured copy (recolor.py)
    seed: int = 0  # the training seed: the recolouring's draws come from (seed, step)
    phases: np.ndarray | None = None  # (N,) the grasp phase per frame (pixel_film_phases; waypoints.grasp_phases)
    films: np.ndarray | None = None  # (I, P, Dt) each instruction's clause vectors (TextEncoder.clause_vectors)
    autoencoder: ImageAutoencoder | None = None  # the frozen stage 1 (encode_frames)

    def stats_dict(self) -> dict:
        """stats.json: normalization of actions, state and latents, and the split."""
        names = self.store.episode_names
        return {
            **self.stats.to_dict(),
            "latent_mean": self.latent_mean.astype(np.float64).tolist(),
            "latent_std": self.latent_std.astype(np.float64).tolist(),
            "action_convention": self.suite.action_convention,
            "state_keys": list(self.suite.state_keys),
            "split": {"train": [names[i] for i in self.train_eps], "val": [names[i] for i in self.val_eps]},
        }

    def batch(self, starts, step: int | None = None) -> dict[str, np.ndarray]:
        """The batch of windows at `starts`; a training step's (`step` given) also carries, with
        `recolor`, the recoloured copy of its frames and their permuted instructions
        ("pixels_recolored", "text_aug", "text_aug_mask"), the second stream's source."""
        batch = D.assemble_batch(self.store, starts, self.spec, self.stats, self.latents, self.text,
                                 self.with_depth, self.with_seg, self.with_pixels, self.waypoints, self.with_background,
                                 self.with_pixel_seg, self.with_objects)
        starts = np.asarray(starts, np.int64)
        phase = None
        episodes = self.store.episode_of(starts)
        if self.phases is not None:  # pixel_film_phases: each window's grasp phase and its clause's vector
            phase = np.minimum(self.phases[starts], self.films.shape[1] - 1)
            batch["phase"] = phase
            batch["film"] = self.films[self.store.episode_instruction[episodes], phase]
        if self.recolor is not None and step is not None:
            texts = [self.store.instructions[i] for i in self.store.episode_instruction[episodes]]
            batch["pixels_recolored"], batch["text_aug"], batch["text_aug_mask"], film = self.recolor(
                batch["pixels"], starts, episodes, texts, generator(self.seed, step, tag=RECOLOR_DRAWS), phase)
            if film is not None:
                batch["film_aug"] = film
        return batch

    @torch.no_grad()
    def encode_frames(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, nW) mosaics in [0, 1] -> (N, C, h, w) their stage-1 latents, normalized as
        the cached ones are (augment.augment_experts' re-encoding)."""
        return self.autoencoder.normalize(self.autoencoder.encode(pixels))

    def val_starts(self, n: int) -> np.ndarray:
        """A fixed, evenly spaced set of held-out window starts (the same at every validation)."""
        frames = self.store.frames_of(self.val_eps)
        if len(frames) == 0:
            return frames
        return frames[np.linspace(0, len(frames) - 1, min(n, len(frames))).astype(np.int64)]


def to_torch(batch: dict[str, np.ndarray], device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


def encode_text(instructions: list[str]) -> D.TextTable:
    """Token states of each distinct instruction, computed once (the encoder is frozen)."""
    with torch.no_grad():
        tokens, mask = TextEncoder()(list(instructions))  # (I, L, Dt), (I, L)
    return D.TextTable(tokens.float().cpu().numpy(), mask.bool().cpu().numpy())


@torch.no_grad()
def encode_all(ae, store: D.FrameStore, train_eps, device, batch: int = 256, mean=None, std=None):
    """Latents of every frame, normalized by per-channel mean/std over the training frames.

    Returns (LatentCache, mean (C,), std (C,)); given mean/std (from a checkpoint) are reused.
    """
    zs = []
    for i in range(0, store.num_frames, batch):
        zs.append(ae.encode(mosaic_to_tensor(store.rgb[i : i + batch], device)).float().cpu())
    z = torch.cat(zs)  # (N, C, h, w)
    if mean is None:
        ae.set_latent_stats(z[torch.from_numpy(store.frames_of(train_eps))].to(ae.latent_mean.device))
    else:
        ae.latent_mean.copy_(torch.as_tensor(mean))
        ae.latent_std.copy_(torch.as_tensor(std))
    zn = ae.normalize(z.to(ae.latent_mean.device)).cpu()  # (N, C, h, w)
    return D.LatentCache(zn.numpy().astype(np.float32)), ae.latent_mean.cpu().numpy(), ae.latent_std.cpu().numpy()


def _latents(ae, store, train_eps, device, run_dir: Path | None, stats: dict | None, dist: Dist):
    """The normalized latents of every frame: from RUN_DIR/cache on resume, else encoded (and cached)."""
    cache_path = run_dir / "cache" / "latents.npy" if run_dir is not None else None
    lat_mean = np.asarray(stats["latent_mean"], np.float32) if stats else None
    lat_std = np.asarray(stats["latent_std"], np.float32) if stats else None
    latents = D.LatentCache.load(cache_path, store.num_frames) if cache_path is not None and stats else None
    if latents is None:
        latents, lat_mean, lat_std = encode_all(ae, store, train_eps, device, mean=lat_mean, std=lat_std)
        _cache_latents(latents, run_dir, dist)
    return latents, lat_mean, lat_std


def _cache_latents(latents: D.LatentCache, run_dir: Path | None, dist: Dist) -> None:
    if run_dir is not None and dist.main:
        path = run_dir / "cache" / "latents.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        latents.save(path)


def prepare_data(run_config: RunConfig, data_paths, run_dir: Path | None, dist: Dist, stats: dict | None = None,
                 ae=None, progress: bool = True, log: MetricsLog | None = None, reuse_stats: bool = False):
    """Load frames, split, normalization, autoencoder (trained or reused), latents and text.

    Returns (WAMData, autoencoder, ae_psnr). `stats` from a checkpoint skips recomputing the
    normalization; `ae` given skips stage 1, and with `reuse_stats` its latent statistics are
    kept (the autoencoder of another run, `TrainConfig.autoencoder`) instead of measured here.
    """
    model_cfg, cfg = run_config.model, run_config.train
    log = log or MetricsLog(None)
    need_depth, need_seg = D.variant_needs(model_cfg)
    store = D.load_frames(
        data_paths,
        require=D.required_modalities(need_depth, need_seg),
        image_size=model_cfg.image_size,
        aux_size=model_cfg.aux_size,
        load_depth=need_depth,
        load_seg=need_seg,
        # stage 1 reads the object masks, and the pathway's segmentation loss them and the background's
        load_objects=((cfg.ae_weight == "objects" and ae is None) or model_cfg.pixel_seg > 0
                      or (cfg.augment.background_camouflage > 0 and bool(model_cfg.pixel_widths))),
        load_background=(cfg.augment.background > 0 and bool(model_cfg.pixel_widths)) or model_cfg.pixel_seg > 0,
        load_instances=cfg.augment.recolor > 0 and bool(model_cfg.pixel_widths),
        load_pixel_depth=model_cfg.pixel_depth,
    )
    train_eps, val_eps = D.split_episodes(store.num_episodes, cfg.val_fraction, cfg.seed)
    norm = D.NormStats.from_dict(stats) if stats else D.compute_stats(store, train_eps)
    device = torch.device(cfg.device)
    ae_psnr = None
    if ae is None:
        seed_everything(cfg.seed)
        ae = ImageAutoencoder(model_cfg.autoencoder).to(device)
        ae_psnr = train_autoencoder(ae, store, train_eps, val_eps, cfg, dist, log, progress)
    ae.eval().requires_grad_(False)
    if reuse_stats and stats is None:
        latents, lat_mean, lat_std = encode_all(ae, store, train_eps, device, mean=ae.latent_mean.cpu().numpy(),
                                                std=ae.latent_std.cpu().numpy())
        _cache_latents(latents, run_dir, dist)
    else:
        latents, lat_mean, lat_std = _latents(ae, store, train_eps, device, run_dir, stats, dist)
    text = encode_text(store.instructions)
    spec = D.WindowSpec(model_cfg.chunk_size, model_cfg.future_frames, model_cfg.frame_stride)
    waypoints = None
    if model_cfg.pixel_waypoints > 0:
        points, ahead = waypoint_targets(store.actions, store.episode_start, store.episode_length,
                                         rotation=model_cfg.pixel_waypoint_rot, yaw=model_cfg.pixel_waypoint_yaw)
        waypoints = (normalize_waypoints(points, *norm.action_center_half()), ahead)
    data = WAMData(store, spec, norm, latents, text, train_eps, val_eps, need_depth, need_seg,
                   lat_mean, lat_std, with_pixels=bool(model_cfg.pixel_widths), waypoints=waypoints,
                   with_background=cfg.augment.background > 0 and store.background is not None,
                   with_pixel_seg=model_cfg.pixel_seg > 0, suite=schema.SUITES[model_cfg.suite],
                   with_objects=cfg.augment.background_camouflage > 0 and store.objects is not None,
                   recolor=Recolorer(store, cfg.augment.recolor) if store.object_index is not None else None,
                   seed=cfg.seed, phases=phases_of(store, model_cfg) if model_cfg.pixel_film_phases else None,
                   films=clause_films(store, model_cfg) if model_cfg.pixel_film_phases else None, autoencoder=ae)
    return data, ae, ae_psnr


def phases_of(store: D.FrameStore, model_cfg) -> np.ndarray:
    """(N,) the grasp phase of every frame, from the recorded gripper opening (waypoints.grasp_phases)."""
    return grasp_phases(store.state[:, model_cfg.gripper_column], store.episode_start, store.episode_length)


def clause_films(store: D.FrameStore, model_cfg) -> np.ndarray:
    """(I, P, Dt) float32 the clause vectors of every instruction of the store (TextEncoder.clause_vectors)."""
    return TextEncoder().clause_vectors(store.instructions, model_cfg.pixel_film_phases).float().numpy()


def calibrate_from_data(wam, config: RunConfig, data: WAMData) -> None:
    """What a new run measures from its data before the first step (a resumed run loads it with
    the weights): with pixel_waypoint_rays, the rig calibrated from its first dataset; with
    dense.depth_prior_offset, the geometry head's offset at the training windows' mean depth."""
    if config.model.pixel_waypoint_rays:
        calibrate_rig(wam.pixel_encoder.rig, config.data[0], config.model, data.stats)
    if wam.dense is not None and wam.dense.depth_offset is not None:
        wam.dense.set_depth_prior(torch.from_numpy(depth_prior_of(data, config.train.seed)))


def depth_prior_of(data: WAMData, seed: int) -> np.ndarray:
    """The per-pixel mean-depth prior (Ho, Wo), in metres, of the future depth maps of a fixed
    sample of PRIOR_WINDOWS training windows (model.probe.depth.depth_prior); computed once per
    dataset."""
    if getattr(data, "_depth_prior", None) is None:
        frames = data.store.frames_of(data.train_eps)
        pick = np.random.default_rng(seed).choice(frames, min(PRIOR_WINDOWS, len(frames)), replace=False)
        b = data.batch(np.sort(pick))
        data._depth_prior = depth_prior(b["depth"][b["frame_mask"]])
    return data._depth_prior


def calibrate_rig(rig, path, model_cfg, stats: D.NormStats) -> None:
    """A CameraRig (model/network/cameras.py) calibrated from the dataset at `path`, with the
    state's and the positions' normalization of `stats`."""
    s_center, s_half = stats.state_center_half()
    a_center, a_half = stats.action_center_half()
    rig.calibrate(**calibration_from_dataset(path, model_cfg.cameras, model_cfg.image_size), state_center=s_center,
                  state_half=s_half, position_center=a_center[:3], position_half=a_half[:3])
