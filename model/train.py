"""The two training stages of a run: the latent autoencoder, then the World Action Model.

    stage 1  autoencoder on dataset mosaics -> frozen; latent per-channel mean/std; held-out PSNR
    stage 2  latents of every frame cached once; the WAM trained on windows with the variant's
             loss weights; AdamW + warmup/cosine + grad clip + EMA; periodic validation;
             checkpoints with a `last` pointer; resume; DDP under torchrun

Defaults of the optimizer and schedule are the reference design's (Fast-WAM:
AdamW lr 1e-4, betas (0.9, 0.95), weight decay 0.01, cosine with 5 % warmup, clip 1.0); the
`tiny` preset's step counts, batch size and learning rate are measured (docs/training.md).
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from geosem_common import schema
from model import checkpoint as ckpt
from model import data as D
from model.ema import EMA


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass
class TrainConfig:
    """Everything about optimization and bookkeeping; the network lives in ModelConfig."""

    steps: int = 2000  # WAM optimizer steps
    ae_steps: int = 1000  # autoencoder optimizer steps (stage 1)
    batch_size: int = 32  # global batch (split across DDP ranks)
    ae_batch_size: int = 32
    # The autoencoder is fully convolutional: it trains on random square crops of the mosaics
    # (0 = whole mosaics). A 48 px crop costs 1/8 of a 96 x 192 mosaic per sample.
    ae_crop: int = 48
    lr: float = 1e-4  # reference default; presets may override (see TRAIN_PRESETS)
    ae_lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.01
    warmup_frac: float = 0.05
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    seed: int = 0
    val_fraction: float = 0.1
    val_windows: int = 64  # held-out windows per validation
    log_every: int = 25
    val_every: int = 500
    ckpt_every: int = 500
    keep_checkpoints: int = 3
    num_threads: int = 0  # torch intra-op threads per process; 0 keeps torch's choice
    device: str = "cpu"

    def __post_init__(self):
        self.betas = tuple(float(b) for b in self.betas)
        for name in ("steps", "batch_size", "ae_batch_size", "log_every", "val_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} ({getattr(self, name)}) must be >= 1")
        if self.ae_crop < 0:
            raise ValueError(f"ae_crop ({self.ae_crop}) must be >= 0 (0 trains on whole mosaics)")
        if self.ae_steps < 0:
            raise ValueError(f"ae_steps ({self.ae_steps}) must be >= 0")
        if not (self.lr > 0 and self.ae_lr > 0):
            raise ValueError(f"lr ({self.lr}) and ae_lr ({self.ae_lr}) must be > 0")
        if not 0.0 <= self.warmup_frac < 1.0:
            raise ValueError(f"warmup_frac ({self.warmup_frac}) must be in [0, 1)")
        if not all(0.0 <= b < 1.0 for b in self.betas) or len(self.betas) != 2:
            raise ValueError(f"betas ({self.betas}) must be two numbers in [0, 1)")
        if self.grad_clip <= 0:
            raise ValueError(f"grad_clip ({self.grad_clip}) must be > 0")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay ({self.ema_decay}) must be in [0, 1)")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction ({self.val_fraction}) must be in [0, 1)")


# Per-preset training defaults. `tiny` is sized for about 30 minutes on the 2-core CPU with 50
# easy-pick demos (docs/training.md, "The tiny budget"), from process CPU time, which load on a
# shared machine barely changes: a geosem step at batch 16 costs 0.85 s on one thread (rgb 0.68,
# ratio 1.25), an AE step on 48 px crops at batch 32 0.14 s. The lr is above the reference's
# 1e-4, which fine-tunes a pretrained 5B model over tens of thousands of steps; a 2M model from
# scratch in ~2k steps needs a larger one (nanoGPT-scale models use 6e-4..1e-3). Not swept here.
TRAIN_PRESETS: dict[str, dict] = {
    "tiny": dict(steps=2000, ae_steps=1000, batch_size=16, lr=5e-4, val_every=500, ckpt_every=500),
}

# Config keys a resume may change: they extend or re-pace the run without changing what it learns.
RESUMABLE_KEYS = {"train.steps", "train.log_every", "train.val_every", "train.ckpt_every",
                  "train.keep_checkpoints", "train.num_threads", "train.device"}


def train_config_for(preset: str, **overrides) -> TrainConfig:
    return TrainConfig(**{**TRAIN_PRESETS.get(preset, {}), **overrides})


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(old: dict, new: dict, ignore=RESUMABLE_KEYS) -> list[str]:
    """Dotted keys whose values differ between two run configs (lists and tuples compare equal)."""
    a, b = flatten(json.loads(json.dumps(old))), flatten(json.loads(json.dumps(new)))
    return sorted(k for k in set(a) | set(b) if k not in ignore and a.get(k) != b.get(k))


# --------------------------------------------------------------------------------------------
# Schedule, RNG, distributed


def lr_at(step: int, total: int, warmup_frac: float) -> float:
    """Multiplier of the base lr at an optimizer step: linear warmup, then cosine to 0."""
    warmup = max(1, int(round(warmup_frac * total)))
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def init_distributed(device: str) -> Dist:
    """torch.distributed from torchrun's env:// variables when WORLD_SIZE > 1, else one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local_rank)  # so that a bare "cuda" means this rank's GPU everywhere
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo", init_method="env://")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _barrier(d: Dist) -> None:
    if d.enabled:
        import torch.distributed as dist

        dist.barrier()


class NonFiniteLoss(RuntimeError):
    """The loss became NaN or inf; the message names the step and the last good checkpoint."""


# --------------------------------------------------------------------------------------------
# Run configuration


def model_config_from(run_config: dict):
    from model.config import ModelConfig

    return ModelConfig.from_dict(run_config["model"])


def train_config_from(run_config: dict) -> TrainConfig:
    known = {f.name for f in fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in run_config["train"].items() if k in known})


# --------------------------------------------------------------------------------------------
# Helpers of the loop


def to_torch(batch: dict[str, np.ndarray], device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


def mosaic_to_tensor(rgb: np.ndarray, device) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float in [0, 1], the autoencoder's input range."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).to(device)
    return x.permute(0, 3, 1, 2).float().div_(255.0)  # (N, 3, H, W)


@dataclass
class MetricsLog:
    path: Path | None

    t0: float = field(default_factory=time.time)

    def write(self, record: dict) -> None:
        if self.path is None:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({**record, "elapsed_s": round(time.time() - self.t0, 3)}) + "\n")


@dataclass
class TrainSummary:
    run_dir: Path
    steps: int
    ae_psnr: float | None
    final_losses: dict
    validation: dict
    samples_per_s: float
    wall_s: float
    checkpoint: Path | None
    export: Path | None
    loss_curve: list = field(default_factory=list)  # (step, loss) of every optimizer step on rank 0


# --------------------------------------------------------------------------------------------
# Adapters to the network modules (model.autoencoder, model.text, model.wam)


def build_autoencoder(model_cfg):
    from model.autoencoder import ImageAutoencoder

    return ImageAutoencoder(model_cfg.autoencoder)


def build_wam(model_cfg):
    from model.wam import GeoSemWAM

    return GeoSemWAM(model_cfg)


def encode_text(model_cfg, instructions: list[str]) -> D.TextTable:
    """Token states of each distinct instruction, computed once (the encoder is frozen)."""
    from model.text import TextEncoder

    with torch.no_grad():
        tokens, mask = TextEncoder()(list(instructions))  # (I, L, Dt), (I, L)
    return D.TextTable(tokens.float().cpu().numpy(), mask.bool().cpu().numpy())


# --------------------------------------------------------------------------------------------
# Stage 1: the autoencoder


def train_autoencoder(ae, store: D.FrameStore, train_eps, val_eps, cfg: TrainConfig, dist: Dist, log: MetricsLog,
                      progress: bool = True) -> float | None:
    """Fit the autoencoder on training mosaics; returns the held-out PSNR (dB), or None without validation."""
    from tqdm import tqdm

    device = torch.device(cfg.device)
    frames = store.frames_of(train_eps)
    gen = np.random.default_rng([cfg.seed, 0xAE])
    opt = torch.optim.AdamW(ae.parameters(), lr=cfg.ae_lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, cfg.ae_steps, cfg.warmup_frac))
    bar = tqdm(range(cfg.ae_steps), desc="autoencoder", disable=not (progress and dist.main), dynamic_ncols=True)
    per_rank = max(1, cfg.ae_batch_size // dist.world)
    for step in bar:
        idx = gen.choice(frames, size=cfg.ae_batch_size, replace=len(frames) < cfg.ae_batch_size)
        idx = idx[dist.rank :: dist.world][:per_rank]
        x = random_crops(mosaic_to_tensor(store.rgb[idx], device), cfg.ae_crop, ae.downsample, gen)  # (B, 3, c, c)
        loss, _ = ae.reconstruction_loss(x)
        if not _all_finite(loss, dist):
            raise NonFiniteLoss(f"the autoencoder loss became non-finite at step {step}; lower ae_lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        _average_gradients(ae, dist)
        torch.nn.utils.clip_grad_norm_(ae.parameters(), cfg.grad_clip)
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


def _average_gradients(module, dist: Dist) -> None:
    """All-reduce mean of gradients: the AE stage's loss is not the module's forward, so DDP's
    hooks would not fire; this is what DDP does, without the bucketing."""
    if not dist.enabled:
        return
    import torch.distributed as tdist

    for p in module.parameters():
        if p.grad is not None:
            tdist.all_reduce(p.grad)
            p.grad.div_(dist.world)


@torch.no_grad()
def autoencoder_psnr(ae, store: D.FrameStore, frames: np.ndarray, device, max_frames: int = 256) -> float:
    pick = frames[np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).astype(np.int64)]
    x = mosaic_to_tensor(store.rgb[pick], device)
    from model.autoencoder import psnr

    return psnr(ae(x), x)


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


def _wrap_ddp(module, dist: Dist, device: str):
    if not dist.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [dist.local_rank] if device.startswith("cuda") else None
    return DDP(module, device_ids=ids, find_unused_parameters=True)


# --------------------------------------------------------------------------------------------
# Stage 2: the World Action Model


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

    def stats_dict(self) -> dict:
        """stats.json: normalization of actions, state and latents, and the split."""
        names = self.store.episode_names
        return {
            **self.stats.to_dict(),
            "latent_mean": self.latent_mean.astype(np.float64).tolist(),
            "latent_std": self.latent_std.astype(np.float64).tolist(),
            "action_convention": schema.ACTION_CONVENTION,
            "state_keys": list(schema.STATE_KEYS),
            "split": {"train": [names[i] for i in self.train_eps], "val": [names[i] for i in self.val_eps]},
        }

    def batch(self, starts) -> dict[str, np.ndarray]:
        return D.assemble_batch(self.store, starts, self.spec, self.stats, self.latents, self.text,
                                self.with_depth, self.with_seg)

    def val_starts(self, n: int) -> np.ndarray:
        """A fixed, evenly spaced set of held-out window starts (the same at every validation)."""
        frames = self.store.frames_of(self.val_eps)
        if len(frames) == 0:
            return frames
        return frames[np.linspace(0, len(frames) - 1, min(n, len(frames))).astype(np.int64)]


LOSS_KEYS = ("rgb", "geo", "sem", "act")


def loss_terms(out: dict) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.ndim == 0}


@torch.no_grad()
def validate(model, data: WAMData, cfg: TrainConfig, device) -> dict:
    """Per-branch losses and the sampled chunk's error against the demonstration on held-out windows.

    Noise is drawn from a fixed generator inside a forked RNG so validation is comparable across
    steps and leaves the training RNG untouched (resume equality depends on it).
    """
    starts = data.val_starts(cfg.val_windows)
    if len(starts) == 0:
        return {}
    model.eval()
    sums: dict[str, float] = {}
    pos_err, rot_err, grip_err, grip_acc, n_act = 0.0, 0.0, 0.0, 0.0, 0
    seg_hits = seg_total = 0
    absrel_sum = absrel_n = 0.0
    n_cls = len(schema.CLASS_NAMES)
    inter, union = np.zeros(n_cls), np.zeros(n_cls)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed + 0x7A1)
        for i in range(0, len(starts), cfg.batch_size):
            s = starts[i : i + cfg.batch_size]
            b = to_torch(data.batch(s), device)
            out = model(b)
            for k, v in loss_terms(out).items():
                sums[k] = sums.get(k, 0.0) + v * len(s)
            pred = model.predict_actions(b["latents"][:, 0], b["state"], b["text"], b["text_mask"])  # (B, H, A)
            pred = data.stats.unnormalize_actions(pred.float().cpu().numpy())
            true = data.stats.unnormalize_actions(b["actions"].cpu().numpy())
            m = b["action_mask"].cpu().numpy()  # (B, H)
            pos_err += np.linalg.norm(pred[..., 0:3] - true[..., 0:3], axis=-1)[m].sum()
            rot_err += np.abs(pred[..., 3:9] - true[..., 3:9]).mean(-1)[m].sum()
            grip_err += np.abs(pred[..., 9] - true[..., 9])[m].sum()
            grip_acc += ((pred[..., 9] > 0.5) == (true[..., 9] > 0.5))[m].sum()
            n_act += int(m.sum())
            heads = dense_predictions(model, b["latents"][:, 0], b["latents"][:, 1:], b["state"], b["text"],
                                      b["text_mask"])
            fm = b["frame_mask"].cpu().numpy()  # (B, K)
            if "depth" in heads and "depth" in b:
                dp, dt = heads["depth"].float().cpu().numpy()[fm], b["depth"].cpu().numpy()[fm]  # (n, Ho, Wo)
                absrel_sum += float((np.abs(dp - dt) / np.maximum(dt, schema.DEPTH_RANGE[0])).sum())
                absrel_n += dt.size
            if "seg" in heads and "seg" in b:
                sp, st = heads["seg"].cpu().numpy()[fm], b["seg"].cpu().numpy()[fm]
                seg_hits += int((sp == st).sum())
                seg_total += st.size
                for c in range(n_cls):
                    inter[c] += np.logical_and(sp == c, st == c).sum()
                    union[c] += np.logical_or(sp == c, st == c).sum()
    model.train()
    n = len(starts)
    metrics = {f"val_{k}": float(v / n) for k, v in sums.items()}
    metrics.update({
        "val_action_pos_err_m": float(pos_err / max(n_act, 1)),
        "val_action_rot6d_err": float(rot_err / max(n_act, 1)),
        "val_action_gripper_err": float(grip_err / max(n_act, 1)),
        "val_action_gripper_acc": float(grip_acc / max(n_act, 1)),
    })
    if absrel_n:
        metrics["val_depth_absrel"] = float(absrel_sum / absrel_n)
    if seg_total:
        present = union > 0
        metrics["val_seg_pixel_acc"] = float(seg_hits / seg_total)
        metrics["val_seg_miou"] = float((inter[present] / union[present]).mean())
    return metrics


@torch.no_grad()
def dense_predictions(model, latent0, future, state, text, text_mask) -> dict[str, torch.Tensor]:
    """The aux heads on given future latents: {"depth": (B, K, Ho, Wo) m, "seg": (B, K, Ho, Wo)}.

    The future latents enter clean (noise level 0, the end point of denoising): validation feeds
    the demonstration's, the policy its imagined ones. Empty when the model has no dense heads.
    """
    from model.preprocess import denormalize_depth

    pred = model.predict_dense(latent0, future, state, text, text_mask)
    out = {}
    if "depth" in pred:
        out["depth"] = denormalize_depth(pred["depth"])  # (B, K, Ho, Wo) m
    if "seg" in pred:
        out["seg"] = pred["seg"].argmax(2)  # (B, K, Ho, Wo) class ids
    return out


def training_only_prefixes(model=None) -> tuple[str, ...]:
    """State-dict prefixes of the auxiliary heads, which an export leaves out."""
    from model.wam import TRAINING_ONLY_PREFIXES

    return tuple(TRAINING_ONLY_PREFIXES)


def variant_needs(model_cfg) -> tuple[bool, bool]:
    """(needs depth, needs segmentation) of a model config: a head is trained iff its weight > 0."""
    return model_cfg.loss.geo > 0, model_cfg.loss.sem > 0


def make_optimizer(model, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with weight decay on matrices only (nanoGPT / timm): norms, biases, embeddings of
    size-1 dims are not decayed."""
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    rest = [p for p in params if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas)


def prepare_data(run_config: dict, data_paths, run_dir: Path | None, dist: Dist, stats: dict | None = None,
                 ae=None, progress: bool = True, log: MetricsLog | None = None):
    """Load frames, split, normalization, autoencoder (trained or reused), latents and text.

    Returns (WAMData, autoencoder, ae_psnr). `stats` from a checkpoint skips recomputing the
    normalization; `ae` given skips stage 1.
    """
    model_cfg = model_config_from(run_config)
    cfg = train_config_from(run_config)
    log = log or MetricsLog(None)
    need_depth, need_seg = variant_needs(model_cfg)
    store = D.load_frames(
        data_paths,
        require=D.required_modalities(need_depth, need_seg),
        image_size=model_cfg.image_size,
        aux_size=model_cfg.aux_size,
        load_depth=need_depth,
        load_seg=need_seg,
    )
    train_eps, val_eps = D.split_episodes(store.num_episodes, cfg.val_fraction, cfg.seed)
    norm = D.NormStats.from_dict(stats) if stats else D.compute_stats(store, train_eps)
    device = torch.device(cfg.device)
    ae_psnr = None
    if ae is None:
        seed_everything(cfg.seed)
        ae = build_autoencoder(model_cfg).to(device)
        ae_psnr = train_autoencoder(ae, store, train_eps, val_eps, cfg, dist, log, progress)
    ae.eval().requires_grad_(False)
    cache_path = run_dir / "cache" / "latents.npy" if run_dir is not None else None
    lat_mean = np.asarray(stats["latent_mean"], np.float32) if stats else None
    lat_std = np.asarray(stats["latent_std"], np.float32) if stats else None
    latents = D.LatentCache.load(cache_path, store.num_frames) if cache_path is not None and stats else None
    if latents is None:
        latents, lat_mean, lat_std = encode_all(ae, store, train_eps, device, mean=lat_mean, std=lat_std)
        if cache_path is not None and dist.main:
            cache_path.parent.mkdir(parents=True, exist_ok=True)
            latents.save(cache_path)
    text = encode_text(model_cfg, store.instructions)
    spec = D.WindowSpec(model_cfg.chunk_size, model_cfg.future_frames, model_cfg.frame_stride)
    data = WAMData(store, spec, norm, latents, text, train_eps, val_eps, need_depth, need_seg,
                   lat_mean, lat_std)
    return data, ae, ae_psnr



# --------------------------------------------------------------------------------------------
# The run


def save_autoencoder(run_dir: Path, ae) -> None:
    """RUN_DIR/autoencoder.safetensors, written once stage 1 is complete (resume skips stage 1)."""
    from safetensors.torch import save_file

    tmp = run_dir / "autoencoder.safetensors.tmp"
    save_file({k: v.contiguous().cpu() for k, v in ae.state_dict().items()}, str(tmp))
    tmp.replace(run_dir / "autoencoder.safetensors")


def load_autoencoder(run_dir: Path, model_cfg, device):
    from safetensors.torch import load_file

    path = run_dir / "autoencoder.safetensors"
    if not path.is_file():
        return None
    ae = build_autoencoder(model_cfg).to(device)
    ae.load_state_dict(load_file(str(path), device=str(device)))
    return ae


def run(run_dir: Path, run_config: dict, resume: bool = False, progress: bool = True,
        stop_after: int | None = None, export: bool = True) -> TrainSummary:
    """Train (or continue) the run in run_dir with run_config; only rank 0 writes.

    stop_after: leave the loop after this many optimizer steps have been taken in total (the run
    stays resumable; tests use it to interrupt a run at a known step).
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    model_cfg = model_config_from(run_config)
    cfg = train_config_from(run_config)
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    dist = init_distributed(cfg.device)
    device = torch.device(f"cuda:{dist.local_rank}" if cfg.device == "cuda" and dist.enabled else cfg.device)
    cfg.device = str(device)
    if dist.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        D.save_json_atomic(run_dir / "config.json", run_config)
    log = MetricsLog(run_dir / "metrics.jsonl" if dist.main else None)

    # -- resume: the newest complete step folder, its stats, the frozen autoencoder
    last = ckpt.last_step_folder(run_dir) if resume else None
    state = ckpt.load_training_state(last) if last is not None else None
    stats = json.loads((last / ckpt.STATS).read_text()) if last is not None else None
    ae = load_autoencoder(run_dir, model_cfg, device) if resume else None
    data, ae, ae_psnr = prepare_data(run_config, run_config["data"], run_dir, dist, stats, ae, progress, log)
    if ae_psnr is not None and dist.main:
        save_autoencoder(run_dir, ae)

    # -- the network, optimizer, schedule, EMA
    seed_everything(cfg.seed)
    wam = build_wam(model_cfg).to(device)
    opt = make_optimizer(wam, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, cfg.steps, cfg.warmup_frac))
    ema = EMA(wam, cfg.ema_decay)
    sampler = D.EpochSampler(data.store.frames_of(data.train_eps), cfg.batch_size, cfg.seed, dist.rank, dist.world)
    step = 0
    if state is not None:
        wam.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        # a longer run after resume stretches the cosine over the new total (LambdaLR keeps the step)
        sched.lr_lambdas[0] = lambda s: lr_at(s, cfg.steps, cfg.warmup_frac)
        ema.load_state_dict(state["ema"])
        sampler.load_state_dict(state["sampler"])
        step = int(state["step"])
        set_rng_state(state["rng"][dist.rank] if isinstance(state["rng"], list) else state["rng"])
    else:
        # different noise per rank; rank 0 of a DDP run draws what a single process draws
        torch.manual_seed(cfg.seed * 1000 + 1 + dist.rank)
    model = _wrap_ddp(wam, dist, cfg.device)
    model.train()

    def save(at_step: int) -> Path | None:
        rngs = _gather_rng(dist)
        if not dist.main:
            return None
        training_state = {
            "model": wam.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "ema": ema.state_dict(), "sampler": sampler.state_dict(), "step": at_step, "rng": rngs,
        }
        return ckpt.save_step(run_dir, at_step, run_config, ema.model.state_dict(), ae.state_dict(),
                              data.stats_dict(), training_state, keep=cfg.keep_checkpoints)

    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    per_rank = cfg.batch_size // dist.world
    bar = tqdm(total=cfg.steps, initial=step, desc=f"wam {run_config.get('variant', '')}",
               disable=not (progress and dist.main), dynamic_ncols=True)
    curve, terms, last_val, folder = [], {}, {}, last
    if step == 0 and dist.main:
        # the untrained model's validation: the baseline every later record is compared with
        log.write({"stage": "wam", "split": "val", "step": 0, **validate(ema.model, data, cfg, device)})
    _barrier(dist)
    t_loop, samples = time.perf_counter(), 0
    while step < end:
        batch = to_torch(data.batch(sampler.next()), device)
        out = forward_backward(model, opt, batch, dist)
        if out is None:
            where = f"the last good checkpoint is {folder}" if folder else "no checkpoint was written yet"
            raise NonFiniteLoss(f"the training loss became non-finite at step {step}; {where}")
        gnorm = torch.nn.utils.clip_grad_norm_(wam.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        ema.update(wam)
        step += 1
        samples += per_rank * dist.world
        terms = loss_terms(out)
        curve.append((step, terms["loss"]))
        bar.update(1)
        if step % cfg.log_every == 0 or step == end:
            terms = _mean_over_ranks(terms, dist)
            rate = samples / max(time.perf_counter() - t_loop, 1e-9)
            bar.set_postfix({k: f"{terms[k]:.3f}" for k in ("loss",) + LOSS_KEYS if k in terms} | {"sps": f"{rate:.0f}"})
            log.write({"stage": "wam", "step": step, **terms, "grad_norm": float(gnorm),
                       "lr": sched.get_last_lr()[0], "samples_per_s": rate})
        if step % cfg.val_every == 0 or step == cfg.steps:
            if dist.main:
                last_val = validate(ema.model, data, cfg, device)
                log.write({"stage": "wam", "split": "val", "step": step, **last_val})
                bar.write(f"step {step}: " + ", ".join(f"{k[4:]} {v:.4g}" for k, v in last_val.items()))
            _barrier(dist)
        if step % cfg.ckpt_every == 0 or step == end:
            folder = save(step) or folder
            _barrier(dist)
    bar.close()

    exported = None
    if export and step >= cfg.steps and dist.main and folder is not None:
        exported = ckpt.export(folder, run_dir / "export", training_only_prefixes(wam))
    wall = time.perf_counter() - t_start
    summary = TrainSummary(run_dir, step, ae_psnr, terms, last_val, samples / max(time.perf_counter() - t_loop, 1e-9),
                           wall, folder, exported, curve)
    if dist.main:
        log.write({"stage": "summary", "step": step, "wall_s": wall, "ae_psnr": ae_psnr, **terms, **last_val})
    return summary


def forward_backward(model, opt, batch: dict, dist: Dist) -> dict | None:
    """Losses and gradients of this rank's share of the global batch (DDP averages them).

    None, with no gradient computed, when the loss is non-finite on any rank.
    """
    out = model(batch)
    if not _all_finite(out["loss"], dist):
        return None
    opt.zero_grad(set_to_none=True)
    out["loss"].backward()
    return out


def _all_finite(loss: torch.Tensor, dist: Dist) -> bool:
    ok = torch.isfinite(loss.detach()).float().reshape(1)
    if dist.enabled:
        import torch.distributed as tdist

        tdist.all_reduce(ok, op=tdist.ReduceOp.MIN)
    return bool(ok.item() > 0)


def _mean_over_ranks(terms: dict, dist: Dist) -> dict:
    if not dist.enabled:
        return terms
    import torch.distributed as tdist

    keys = sorted(terms)
    v = torch.tensor([terms[k] for k in keys], dtype=torch.float64)
    tdist.all_reduce(v)
    return {k: float(x) / dist.world for k, x in zip(keys, v)}


def _gather_rng(dist: Dist):
    """Every rank's RNG state (rank 0 stores them all so that each rank resumes its own stream)."""
    state = rng_state()
    if not dist.enabled:
        return state
    import torch.distributed as tdist

    out = [None] * dist.world
    tdist.all_gather_object(out, state)
    return out


# --------------------------------------------------------------------------------------------
# Resolving a run config from a preset, a variant, a config file and key=value overrides


class ConfigError(ValueError):
    """A config key or value the user gave is wrong; the message is one sentence."""


def parse_value(text: str):
    """`3e-4` -> 0.0003, `[64,64]` -> [64, 64], `true` -> True, anything else stays a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _set_path(d: dict, path: list[str], value) -> None:
    for p in path[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise ConfigError(f"config key {'.'.join(path)} goes inside a value that is not a section")
    d[path[-1]] = value


def qualify_key(key: str) -> list[str]:
    """`lr` -> [train, lr]; `depth` -> [model, depth]; `autoencoder.latent_channels` -> [model, ...]."""
    from model.config import ModelConfig

    parts = key.split(".")
    if parts[0] in ("train", "model"):
        section, rest = parts[0], parts[1:]
    elif parts[0] in {f.name for f in fields(TrainConfig)}:
        section, rest = "train", parts
    elif parts[0] in {f.name for f in fields(ModelConfig)}:
        section, rest = "model", parts
    else:
        raise ConfigError(f"unknown config key {key!r}: expected a TrainConfig or ModelConfig field "
                          "(e.g. lr=3e-4, depth=6, autoencoder.latent_channels=16)")
    known = {f.name for f in fields(TrainConfig if section == "train" else ModelConfig)}
    if not rest or rest[0] not in known:
        raise ConfigError(f"unknown config key {key!r}: {section} has no field {rest[0] if rest else ''!r}")
    return [section] + rest


def deep_merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def resolve_run_config(data_paths, variant: str, preset: str, file_config: dict | None = None,
                       overrides: dict | None = None) -> dict:
    """The validated run config (without its data layout) from preset/variant, file and overrides.

    The model section starts from model.config.make_config(preset, variant), the train section
    from TRAIN_PRESETS[preset]; a file config (the same layout as RUN_DIR/config.json, or any
    part of it) is merged over them, then the overrides (dotted keys).
    """
    from model.config import make_config

    try:
        model_cfg = make_config(preset, variant)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    cfg = {"variant": variant, "preset": preset, "data": [str(Path(p).resolve()) for p in data_paths],
           "model": model_cfg.to_dict(), "train": asdict(train_config_for(preset))}
    extra = {k: v for k, v in (file_config or {}).items() if k in ("model", "train")}
    cfg = deep_merge(cfg, json.loads(json.dumps(extra)))  # a copy: overrides never edit the caller's dicts
    for key, value in (overrides or {}).items():
        _set_path(cfg, qualify_key(key), value)
    return validate_run_config(cfg)


def validate_run_config(cfg: dict) -> dict:
    """Build both dataclasses from the dict (their __post_init__ checks) and return the normal form."""
    from model.config import ModelConfig

    try:
        model_cfg = ModelConfig.from_dict(cfg["model"])
        unknown = sorted(set(cfg["train"]) - {f.name for f in fields(TrainConfig)})
        if unknown:
            raise ValueError(f"train config has unknown fields {unknown}")
        train_cfg = TrainConfig(**cfg["train"])
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e)) from None
    return {**cfg, "model": model_cfg.to_dict(), "train": asdict(train_cfg)}


def add_layout(cfg: dict) -> dict:
    """Validate the datasets against the variant and record the data layout in the config."""
    model_cfg = model_config_from(cfg)
    infos = D.validate_datasets(cfg["data"], require=D.required_modalities(*variant_needs(model_cfg)))
    if tuple(infos[0].cameras) != tuple(model_cfg.cameras):
        raise schema.SchemaError(
            f"{infos[0].path} has cameras {list(infos[0].cameras)}, but the model expects {list(model_cfg.cameras)}"
        )
    first = infos[0]
    cfg = dict(cfg)
    cfg["layout"] = {
        "cameras": list(first.cameras),
        "resolution": list(first.resolution),
        "action_dim": schema.ACTION_DIM,
        "state_dim": schema.STATE_DIM,
        "control_hz": first.control_hz,
        "schema_version": schema.SCHEMA_VERSION,
        "episodes": int(sum(len(i.episodes) for i in infos)),
    }
    return cfg
