"""Stage 1 of a run: fit the image autoencoder on the dataset's mosaics, then freeze it.

    ae = ImageAutoencoder(model_cfg.autoencoder)
    psnr = train_autoencoder(ae, store, train_eps, val_eps, train_cfg, dist, log)   # held-out dB
    save_autoencoder(run_dir, ae); load_autoencoder(run_dir, model_cfg, device)     # resume skips it
    ae = reuse_autoencoder(other_run, model_cfg, device)   # `geosem train --autoencoder RUN`

One autoencoder per dataset and seed, shared by every variant (docs/training.md).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm import tqdm

from geosem_common.lifetime import partial_path
from geosem_common.outputs import disk_writes
from model.training import checkpoint as ckpt
from model.training import data as D
from model.network.autoencoder import ImageAutoencoder, psnr
from model.training.distributed import Dist, all_finite, average_gradients
from model.training.overrides import ConfigError
from model.training.runlog import MetricsLog, NonFiniteLoss
from model.training.schedule import lr_at

# RUN_DIR/autoencoder.safetensors: the same file name as in a checkpoint folder
AUTOENCODER_FILE = ckpt.AUTOENCODER


def mosaic_to_tensor(rgb: np.ndarray, device) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float in [0, 1], the autoencoder's input range."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).to(device)
    return x.permute(0, 3, 1, 2).float().div_(255.0)  # (N, 3, H, W)


def random_crops(x: torch.Tensor, size: int, align: int, gen: np.random.Generator) -> torch.Tensor:
    """(B, 3, H, W) -> (B, 3, size, size) random crops at offsets on the latent grid (multiples of
    `align`), so the encoder sees patches exactly as it sees them inside a whole mosaic."""
    H, W = x.shape[-2:]
    size = (min(size, H, W) // align) * align
    if size <= 0 or (size == H and size == W):
        return x
    ys = gen.integers(0, (H - size) // align + 1, len(x)) * align
    xs = gen.integers(0, (W - size) // align + 1, len(x)) * align
    return torch.stack([img[:, y : y + size, c : c + size] for img, y, c in zip(x, ys, xs)])


# A pixel is foreground for the label-free weight when one of its colour channels is this far
# from the dataset's per-pixel median image (RGB in [0, 1]; the measured setup used 0.08).
MEDIAN_THRESHOLD = 0.08


class Foreground:
    """Stage 1's foreground masks (B, 1, H, W) float of training mosaics (TrainConfig.ae_weight)."""

    def __init__(self, store: D.FrameStore, frames: np.ndarray, mode: str, device):
        self.store, self.mode, self.device = store, mode, device
        if mode == "median":
            pick = frames[np.linspace(0, len(frames) - 1, min(512, len(frames))).astype(np.int64)]
            self.median = mosaic_to_tensor(np.median(store.rgb[pick], axis=0)[None].astype(np.uint8), device)
        elif mode == "objects" and store.objects is None:
            raise ValueError("ae_weight 'objects' needs the object masks: load the frames with load_objects=True")

    def masks(self, idx: np.ndarray, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "objects":
            return torch.from_numpy(self.store.objects[idx]).to(self.device, torch.float32)[:, None]
        return ((x - self.median).abs().amax(1, keepdim=True) > MEDIAN_THRESHOLD).float()


def focused_crops(x: torch.Tensor, fg: torch.Tensor, size: int, align: int, focus: float,
                  gen: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops of images (B, 3, H, W) and their masks (B, 1, H, W), each on the latent grid; a
    fraction `focus` of them (those with any foreground) placed so that a random foreground
    pixel falls inside, at a random place in the crop. The others as random_crops."""
    H, W = x.shape[-2:]
    size = (min(size, H, W) // align) * align
    if size <= 0 or (size == H and size == W):
        return x, fg
    xs, ms = [], []
    for img, m in zip(x, fg):
        ys_, xs_ = torch.nonzero(m[0], as_tuple=True)
        if len(ys_) and gen.random() < focus:
            k = int(gen.integers(len(ys_)))
            y0 = int(np.clip(int(ys_[k]) - int(gen.integers(size)), 0, H - size)) // align * align
            x0 = int(np.clip(int(xs_[k]) - int(gen.integers(size)), 0, W - size)) // align * align
        else:
            y0 = int(gen.integers(0, (H - size) // align + 1)) * align
            x0 = int(gen.integers(0, (W - size) // align + 1)) * align
        xs.append(img[:, y0 : y0 + size, x0 : x0 + size])
        ms.append(m[:, y0 : y0 + size, x0 : x0 + size])
    return torch.stack(xs), torch.stack(ms)


def train_autoencoder(ae, store: D.FrameStore, train_eps, val_eps, cfg, dist: Dist, log: MetricsLog,
                      progress: bool = True) -> float | None:
    """Fit the autoencoder on training mosaics; returns the held-out PSNR (dB), or None without validation.

    cfg: the run's TrainConfig (ae_steps, ae_batch_size, ae_crop, ae_lr and the shared optimizer settings).
    """
    device = torch.device(cfg.device)
    frames = store.frames_of(train_eps)
    gen = np.random.default_rng([cfg.seed, 0xAE])
    opt = torch.optim.AdamW(ae.parameters(), lr=cfg.ae_lr, betas=cfg.betas, weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, cfg.ae_steps, cfg.warmup_frac))
    bar = tqdm(range(cfg.ae_steps), desc="autoencoder", disable=not (progress and dist.main), dynamic_ncols=True)
    per_rank = max(1, cfg.ae_batch_size // dist.world)
    fg = Foreground(store, frames, cfg.ae_weight, device) if cfg.ae_weight != "none" else None
    for step in bar:
        idx = gen.choice(frames, size=cfg.ae_batch_size, replace=len(frames) < cfg.ae_batch_size)
        idx = idx[dist.rank :: dist.world][:per_rank]
        x = mosaic_to_tensor(store.rgb[idx], device)  # (B, 3, H, W)
        if fg is None:
            loss, _ = ae.reconstruction_loss(random_crops(x, cfg.ae_crop, ae.downsample, gen))  # (B, 3, c, c) crops
        else:
            x, m = focused_crops(x, fg.masks(idx, x), cfg.ae_crop, ae.downsample, cfg.ae_focus, gen)
            loss, _ = ae.reconstruction_loss(x, 1.0 + cfg.ae_weight_gain * m)
        if not all_finite(loss, dist):
            raise NonFiniteLoss(f"the autoencoder loss became non-finite at step {step}; lower ae_lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        average_gradients(ae, dist)
        torch.nn.utils.clip_grad_norm_(ae.parameters(), cfg.grad_clip, foreach=True)
        opt.step()
        sched.step()
        if step % cfg.log_every == 0 or step == cfg.ae_steps - 1:
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if dist.main:
                log.write({"stage": "autoencoder", "step": step, "loss": loss.item(), "lr": sched.get_last_lr()[0]})
    ae.eval().requires_grad_(False)
    if len(val_eps) == 0:
        return None
    value = autoencoder_psnr(ae, store, store.frames_of(val_eps), device)
    if dist.main:
        log.write({"stage": "autoencoder", "split": "val", "psnr": value})
    return value


@torch.no_grad()
def autoencoder_psnr(ae, store: D.FrameStore, frames: np.ndarray, device, max_frames: int = 256) -> float:
    pick = frames[np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).astype(np.int64)]
    x = mosaic_to_tensor(store.rgb[pick], device)
    return psnr(ae(x), x)


def save_autoencoder(run_dir: Path, ae) -> None:
    """RUN_DIR/autoencoder.safetensors, written once stage 1 is complete (resume skips stage 1)."""
    path = run_dir / AUTOENCODER_FILE
    tmp = partial_path(path)
    state = ae.state_dict()
    with disk_writes(path, needed=lambda: ckpt.state_nbytes(state), partial=tmp):
        ckpt.save_tensors(state, tmp)
        tmp.replace(path)


def load_autoencoder(run_dir: Path, model_cfg, device) -> ImageAutoencoder | None:
    """The run's frozen stage-1 autoencoder, or None before stage 1 has finished."""
    path = run_dir / AUTOENCODER_FILE
    if not path.is_file():
        return None
    ae = ImageAutoencoder(model_cfg.autoencoder).to(device)
    ae.load_state_dict(load_file(str(path), device=str(device)))
    return ae


def check_reusable(source: Path, model_cfg) -> Path:
    """The autoencoder file of `source`, or a one-sentence ConfigError when it is missing or was
    trained for other images or another shape (read from its config; no weights loaded)."""
    source = Path(source)
    path = source / AUTOENCODER_FILE
    if not path.is_file():
        raise ConfigError(f"{source} has no {AUTOENCODER_FILE}: pass a run folder whose stage 1 has finished")
    theirs = ckpt.model_config(ckpt.read_config(source), source)
    for name in ("image_size", "cameras", "autoencoder"):
        a, b = getattr(theirs, name), getattr(model_cfg, name)
        if a != b:
            raise ConfigError(f"the autoencoder of {source} was trained with {name} {_show(a)}, "
                              f"but this run has {_show(b)}")
    return path


def reuse_autoencoder(source: Path, model_cfg, device) -> ImageAutoencoder:
    """The frozen autoencoder (with its latent statistics) of another finished run, for a run of
    `model_cfg`; refused in one sentence when it was trained for other images or another shape."""
    path = check_reusable(source, model_cfg)
    ae = ImageAutoencoder(model_cfg.autoencoder).to(device)
    ae.load_state_dict(load_file(str(path), device=str(device)))
    return ae.eval().requires_grad_(False)


def _show(value) -> str:
    return str(list(value)) if isinstance(value, tuple) else str(dataclasses.asdict(value)) if dataclasses.is_dataclass(value) else str(value)
