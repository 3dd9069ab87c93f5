"""A training run: the latent autoencoder (stage 1), then the World Action Model (stage 2).

    stage 1  autoencoder on dataset mosaics -> frozen; latent per-channel mean/std; held-out PSNR
             (model/training/autoencoder_stage.py, called from model/training/wam_data.py)
    stage 2  latents of every frame cached once (model/training/wam_data.py); the WAM trained on windows
             with the variant's loss weights; AdamW + warmup/cosine + grad clip + EMA; periodic
             validation (model/training/validation.py); checkpoints with a `last` pointer; resume; DDP
             under torchrun (model/training/distributed.py); optionally the objectives' gradient conflict
             measured, and PCGrad (model/training/gradconflict.py)

    summary = run(run_dir, add_layout(resolve_run_config(...)))       # the library call
    summary = train(out, data_paths, variant=..., recipe="paper", overrides=...)   # `geosem train`: folder rules too

Defaults of the optimizer and schedule are the reference design's (Fast-WAM:
AdamW lr 1e-4, betas (0.9, 0.95), weight decay 0.01, cosine with 5 % warmup, clip 1.0); the
`tiny` preset's step counts, batch size and learning rate are measured (docs/training.md).
`train` resolves a new run with a named recipe (model/training/recipes.py, DEFAULT_RECIPE unless
told otherwise) as `geosem train` does; `resolve_run_config` applies one only when named.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from geosem_common import schema
from geosem_common.lifetime import raise_if_interrupted
from geosem_common.outputs import DiskFull
from model.training import checkpoint as ckpt
from model.training import data as D
from model.network.config import DEFAULT_PRESET, DEFAULT_VARIANT
from model.training.autoencoder_stage import (AUTOENCODER_FILE, check_reusable, load_autoencoder, reuse_autoencoder,
                                     save_autoencoder)
from model.training.augment import augment_batch
from model.training.device import check_device
from model.training.distributed import Dist, all_finite, barrier, gather_rng, init_distributed, mean_over_ranks, wrap_ddp
from model.training.ema import EMA
from model.training.gradconflict import GradConflict, make_grad_conflict
from model.training.overrides import ConfigError
from model.training.rng import seed_everything, set_rng_state
from model.training.runconfig import RunConfig, TrainConfig, add_layout, resolve_for_resume, resolve_run_config
from model.training.runfolder import after_full_disk, hold_run_folder, remove_unstarted_run
from model.training.runlog import MetricsLog, NonFiniteLoss
from model.training.recipes import DEFAULT_RECIPE
from model.training.schedule import lr_at, make_optimizer
from model.training.validation import LOSS_KEYS, loss_terms, validate
from model.network.wam import GeoSemWAM
from model.training.wam_data import WAMData, calibrate_from_data, prepare_data, to_torch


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
    config: RunConfig | None = None
    is_main: bool = True  # rank 0 (the only rank that writes and reports)
    # the gradient-conflict measurement's cost: {"measurements", "seconds", "fraction"} ({} when off)
    grad_conflict: dict = field(default_factory=dict)


def compile_blocks(wam: GeoSemWAM, backend: str = "inductor") -> None:
    """train.compile: the MoT blocks compiled in place (inductor), the rest of the step eager.

    The blocks hold the step's many small operators (norms, modulation, RoPE, GELU around small
    matmuls), which inductor fuses. The dense heads stay eager: their convolutions run at what
    oneDNN reaches with 8-16 channels, and compiled they were slower (docs/model.md). The noise
    draws stay eager too, so a compiled run draws what an eager one does. The blocks share one
    graph (one more for the last block): about a minute to compile the first time, against
    nearly three for the whole model.
    """
    for blk in wam.blocks:
        blk.compile(backend=backend)


def forward_backward(model, opt, batch: dict, dist: Dist, amp: str = "none", conflict: GradConflict | None = None,
                     step: int = 0) -> dict | None:
    """Losses and gradients of this rank's share of the global batch (DDP averages them).

    amp "bf16": the forward under bf16 autocast (the losses and the backward stay float32).
    conflict: the gradient-conflict work of step `step` takes over the backward (its record, on
    a measured step, under the key "grad_conflict"). None, with no gradient computed, when the
    loss is non-finite on any rank.
    """
    device = next(iter(batch.values())).device.type
    with torch.autocast(device, dtype=torch.bfloat16, enabled=amp == "bf16"):
        out = model(batch)
    out = {k: v.float() if torch.is_tensor(v) else v for k, v in out.items()}
    if not all_finite(out["loss"], dist):
        return None
    opt.zero_grad(set_to_none=True)
    if conflict is None:
        out["loss"].backward()
    else:
        out["grad_conflict"] = conflict.backward(out, step)
    return out


# --------------------------------------------------------------------------------------------
# The WAM stage, in named pieces


@dataclass
class _Training:
    """What the WAM loop changes: the network (and its DDP wrapper), optimizer, schedule, EMA,
    data order and step, plus what it reports (last checkpoint, loss curve, last terms)."""

    wam: GeoSemWAM
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    ema: EMA
    sampler: D.EpochSampler
    step: int = 0
    folder: Path | None = None
    curve: list = field(default_factory=list)
    terms: dict = field(default_factory=dict)
    last_val: dict = field(default_factory=dict)
    samples: int = 0
    t_loop: float = 0.0
    conflict: GradConflict | None = None

    def state_dict(self, rngs) -> dict:
        """training_state.pt: everything a resume needs to continue bit-identically."""
        return {"model": self.wam.state_dict(), "optimizer": self.opt.state_dict(),
                "scheduler": self.sched.state_dict(), "ema": self.ema.state_dict(),
                "sampler": self.sampler.state_dict(), "step": self.step, "rng": rngs}

    def samples_per_s(self) -> float:
        return self.samples / max(time.perf_counter() - self.t_loop, 1e-9)


def _setup_process(train_cfg: TrainConfig) -> tuple[TrainConfig, Dist, torch.device]:
    """Threads, the process group, and this rank's device (a bare "cuda" means its own GPU)."""
    if train_cfg.num_threads > 0:
        torch.set_num_threads(train_cfg.num_threads)
    dist = init_distributed(train_cfg.device)
    device = torch.device(f"cuda:{dist.local_rank}" if train_cfg.device == "cuda" and dist.enabled
                          else train_cfg.device)
    return dataclasses.replace(train_cfg, device=str(device)), dist, device


def _resume_point(run_dir: Path) -> tuple[Path | None, dict | None, dict | None]:
    """(newest complete step folder, its training state, its stats), or Nones before the first save."""
    last = ckpt.last_step_folder(run_dir)
    if last is None:
        return None, None, None
    state = ckpt.load_training_state(last)
    try:
        stats = json.loads((last / ckpt.STATS).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ckpt.CheckpointError(f"{last / ckpt.STATS} cannot be read ({type(e).__name__}), so the run cannot "
                                   f"resume from it; to resume from an earlier step folder, write its name into "
                                   f"{last.parent / ckpt.LAST}") from None
    return last, state, stats


def _build_training(config: RunConfig, cfg: TrainConfig, data: WAMData, device, dist: Dist,
                    state: dict | None) -> _Training:
    """The seeded network, optimizer, schedule, EMA and sampler; a training state restores them."""
    seed_everything(cfg.seed)
    wam = GeoSemWAM(config.model).to(device)
    if state is None:
        calibrate_from_data(wam, config, data)
    opt = make_optimizer(wam, cfg)
    # the schedule's lambda is a function, so a checkpoint never stores it: after a resume it is
    # this one, and a longer run stretches the cosine over the new total (LambdaLR keeps the step)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, cfg.steps, cfg.warmup_frac))
    ema = EMA(wam, cfg.ema_decay)
    sampler = D.EpochSampler(data.store.frames_of(data.train_eps), cfg.batch_size, cfg.seed, dist.rank, dist.world)
    step = 0 if state is None else int(state["step"])
    if state is not None:
        wam.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        ema.load_state_dict(state["ema"])
        sampler.load_state_dict(state["sampler"])
        set_rng_state(state["rng"][dist.rank] if isinstance(state["rng"], list) else state["rng"])
    else:
        # different noise per rank; rank 0 of a DDP run draws what a single process draws
        torch.manual_seed(cfg.seed * 1000 + 1 + dist.rank)
    # PCGrad averages each objective's gradient over the ranks itself, so DDP's one all-reduce of
    # the summed gradient must not run (every rank applies the same update, so the weights stay equal)
    model = wrap_ddp(wam, dist, cfg.device) if cfg.grad_surgery == "none" else wam
    if cfg.compile:
        compile_blocks(wam)  # compiles on the first step (inductor; cached on disk)
    model.train()
    return _Training(wam, model, opt, sched, ema, sampler, step,
                     conflict=make_grad_conflict(wam, config.model.loss, cfg, dist))


def _optimizer_step(t: _Training, data: WAMData, cfg: TrainConfig, dist: Dist, device) -> tuple[float, dict | None]:
    """One step on the next batch; returns the gradient norm before clipping and, on a step the
    gradient conflict is measured, its record."""
    batch = to_torch(data.batch(t.sampler.next(), step=t.step + 1), device)
    augment_batch(batch, cfg.augment, cfg.seed, t.step + 1, len(t.wam.config.cameras),  # the same for every variant
                  data.encode_frames, t.wam.config.loss.future_samples(len(batch["actions"])))
    out = forward_backward(t.model, t.opt, batch, dist, cfg.amp, t.conflict, t.step + 1)
    if out is None:
        where = f"the last good checkpoint is {t.folder}" if t.folder else "no checkpoint was written yet"
        raise NonFiniteLoss(f"the training loss became non-finite at step {t.step}; {where}")
    gnorm = clip_gradients(t.wam, cfg)
    t.opt.step()
    t.sched.step()
    t.ema.update(t.wam)
    t.step += 1
    t.samples += (cfg.batch_size // dist.world) * dist.world
    t.terms = loss_terms(out)
    t.curve.append((t.step, t.terms["loss"]))
    return float(gnorm), out.get("grad_conflict")


def clip_gradients(wam: GeoSemWAM, cfg: TrainConfig) -> float:
    """Clip the whole gradient to cfg.grad_clip; returns its norm before clipping."""
    return float(torch.nn.utils.clip_grad_norm_(wam.parameters(), cfg.grad_clip, foreach=True))


def _log_step(t: _Training, gnorm: float, dist: Dist, log: MetricsLog, bar) -> None:
    t.terms = mean_over_ranks(t.terms, dist)
    rate = t.samples_per_s()
    bar.set_postfix({k: f"{t.terms[k]:.3f}" for k in ("loss",) + LOSS_KEYS + ("way",) if k in t.terms} | {"sps": f"{rate:.0f}"})
    log.write({"stage": "wam", "step": t.step, **t.terms, "grad_norm": gnorm,
               "lr": t.sched.get_last_lr()[0], "samples_per_s": rate})


def _log_conflict(t: _Training, record: dict, log: MetricsLog) -> None:
    """A gradient-conflict record, with the measurement's running cost: its seconds since this
    process started the loop, and their share of the loop's time."""
    cost = _conflict_summary(t)
    log.write({**record, "total_s": cost["seconds"], "fraction": cost["fraction"]})


def _conflict_summary(t: _Training) -> dict:
    """The measurement's cost so far: measurements, seconds, and their share of the loop's time."""
    if t.conflict is None or not t.conflict.measured:
        return {}
    loop_s = time.perf_counter() - t.t_loop
    return {"measurements": t.conflict.measured, "seconds": t.conflict.seconds,
            "fraction": t.conflict.seconds / max(loop_s, 1e-9)}


def _validate_step(t: _Training, data: WAMData, cfg: TrainConfig, dist: Dist, device, log: MetricsLog, bar) -> None:
    if dist.main:
        t.last_val = validate(t.ema.model, data, cfg, device)
        log.write({"stage": "wam", "split": "val", "step": t.step, **t.last_val})
        bar.write(f"step {t.step}: " + ", ".join(f"{k[4:]} {v:.4g}" for k, v in t.last_val.items()))
    barrier(dist)


def _save_step(t: _Training, run_dir: Path, config: RunConfig, ae, data: WAMData, cfg: TrainConfig,
               dist: Dist) -> None:
    """A step folder (EMA weights, autoencoder, stats, training state); rank 0 writes it."""
    rngs = gather_rng(dist)
    if dist.main:
        t.folder = ckpt.save_step(run_dir, t.step, config.to_dict(), t.ema.model.state_dict(), ae.state_dict(),
                                  data.stats_dict(), t.state_dict(rngs), keep=cfg.keep_checkpoints)
    barrier(dist)


# --------------------------------------------------------------------------------------------
# The run


def run(run_dir: Path, config: RunConfig, resume: bool = False, progress: bool = True,
        stop_after: int | None = None, export: bool = True, time_limit_s: float | None = None) -> TrainSummary:
    """Train (or continue) the run in run_dir with its config; only rank 0 writes.

    stop_after: leave the loop after this many optimizer steps have been taken in total (the run
    stays resumable; tests use it to interrupt a run at a known step).
    time_limit_s: leave the loop at the first step boundary this many seconds after the call
    began, with a checkpoint of that step (a sitting's share of a long run; `--resume` continues
    it as if it had never stopped). The run is exported only once it reaches its last step.
    run_dir is locked while the run writes it (OutputBusy for a second writer). A full disk
    raises DiskFull saying what is kept: the complete checkpoints and the finished stage 1.
    """
    dist = init_distributed(config.train.device)
    with hold_run_folder(Path(run_dir), dist):
        try:
            return _run(run_dir, config, resume, progress, stop_after, export, time_limit_s)
        except DiskFull as e:
            raise after_full_disk(e, Path(run_dir), fresh=False) from None


def _run(run_dir: Path, config: RunConfig, resume: bool, progress: bool, stop_after: int | None, export: bool,
         time_limit_s: float | None) -> TrainSummary:
    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    cfg, dist, device = _setup_process(config.train)
    if dist.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        D.save_json_atomic(run_dir / "config.json", config.to_dict())
    log = MetricsLog(run_dir / "metrics.jsonl" if dist.main else None)

    # -- resume: the newest complete step folder, its stats, the frozen autoencoder
    last, state, stats = _resume_point(run_dir) if resume else (None, None, None)
    if resume and dist.main:
        log.rewind(int(state["step"]) if state is not None else None, (run_dir / AUTOENCODER_FILE).is_file())
        ckpt.remove_partial_folders(run_dir)
    ae = load_autoencoder(run_dir, config.model, device) if resume else None
    if ae is None and cfg.autoencoder_from is not None:
        ae = reuse_autoencoder(Path(cfg.autoencoder_from), config.model, device)
        if dist.main:
            log.write({"stage": "autoencoder", "reused": str(cfg.autoencoder_from)})
    data, ae, ae_psnr = prepare_data(config, config.data, run_dir, dist, stats, ae, progress, log,
                                     reuse_stats=cfg.autoencoder_from is not None)
    if dist.main and not (run_dir / AUTOENCODER_FILE).is_file():
        save_autoencoder(run_dir, ae)  # the run folder carries its stage 1, trained or reused

    t = _build_training(config, cfg, data, device, dist, state)
    t.folder = last
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    bar = tqdm(total=cfg.steps, initial=t.step, desc=f"wam {config.variant}",
               disable=not (progress and dist.main), dynamic_ncols=True)
    if t.step == 0 and dist.main:
        # the untrained model's validation: the baseline every later record is compared with
        log.write({"stage": "wam", "split": "val", "step": 0, **validate(t.ema.model, data, cfg, device)})
    if cfg.grad_conflict_every and t.conflict is None and dist.main:
        bar.write(f"grad_conflict_every {cfg.grad_conflict_every}: variant {config.variant} has one objective "
                  f"({', '.join(config.model.loss.objectives)}), so there is no gradient conflict to measure")
    barrier(dist)
    t.t_loop = time.perf_counter()
    first = t.step
    while t.step < end:
        raise_if_interrupted()
        if time_limit_s is not None and _out_of_time(t_start + time_limit_s, dist, device, t.step, cfg.log_every):
            if t.step != first and t.step % cfg.ckpt_every != 0:  # else that step's checkpoint exists
                _save_step(t, run_dir, config, ae, data, cfg, dist)
            break
        gnorm, conflict = _optimizer_step(t, data, cfg, dist, device)
        if cfg.compile and t.step == first + 1:  # the first compiled step pays for the compilation
            compile_s = time.perf_counter() - t.t_loop
            bar.write(f"compiled the training step in {compile_s:.1f} s")
            if dist.main:
                log.write({"stage": "wam", "compile_s": compile_s})
            t.t_loop, t.samples = time.perf_counter(), 0  # samples/s of the compiled steps
        bar.update(1)
        if conflict is not None:
            _log_conflict(t, conflict, log)
        if t.step % cfg.log_every == 0 or t.step == end:
            _log_step(t, gnorm, dist, log, bar)
        if t.step % cfg.val_every == 0 or t.step == cfg.steps:
            _validate_step(t, data, cfg, dist, device, log, bar)
        if t.step % cfg.ckpt_every == 0 or t.step == end:
            _save_step(t, run_dir, config, ae, data, cfg, dist)
    bar.close()
    cost = _conflict_summary(t)  # `geosem train` prints it; the summary record holds it

    exported = None
    if export and t.step >= cfg.steps and dist.main and t.folder is not None:
        exported = ckpt.export(t.folder, run_dir / "export", t.wam.training_only_prefixes)
    wall = time.perf_counter() - t_start
    summary = TrainSummary(run_dir, t.step, ae_psnr, t.terms, t.last_val, t.samples_per_s(), wall, t.folder,
                           exported, t.curve, config, dist.main, cost)
    if dist.main:
        extra = {f"grad_conflict_{k}": v for k, v in cost.items()}
        log.write({"stage": "summary", "step": t.step, "wall_s": wall, "ae_psnr": ae_psnr, **t.terms, **t.last_val,
                   **extra})
    return summary


def _out_of_time(deadline: float, dist: Dist, device: str, step: int, every: int) -> bool:
    """Whether the deadline has passed, the same answer on every rank (rank 0's clock decides).

    One process asks its clock before every step. Under DDP the answer is rank 0's, broadcast,
    which is a host sync, so the ranks ask only at steps that are multiples of `every` (log_every,
    where the logging syncs anyway) and stop at the first of those after the deadline."""
    late = time.perf_counter() >= deadline
    if not dist.enabled:
        return late
    if step % every != 0:
        return False
    flag = torch.tensor([float(late)], device=device)
    torch.distributed.broadcast(flag, src=0)
    return bool(flag.item())


def _check_device(device: str) -> None:
    try:
        check_device(device)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def looks_like_run(path: Path) -> bool:
    return (path / "config.json").is_file() or (path / "checkpoints").is_dir() or (path / "metrics.jsonl").is_file()


def train(out: Path, data_paths=(), variant: str | None = None, preset: str | None = None,
          file_config: dict | None = None, overrides: dict | None = None, resume: bool = False,
          overwrite: bool = False, progress: bool = True, time_limit_s: float | None = None,
          recipe: str | None = None) -> TrainSummary:
    """`geosem train`: a new run in `out` (refusing to replace what is there unless `overwrite`,
    and only a run folder) or the continuation of the run in `out`; then `run`, given time_limit_s.

    A new run resolves preset -> recipe (None: DEFAULT_RECIPE) -> file_config -> overrides; a
    resume keeps the run's own config and recipe, and refuses another recipe.
    Raises ConfigError for a config or folder the user can fix, NonFiniteLoss when training diverges,
    OutputBusy when another process writes `out`, DiskFull when the disk fills (a new run that
    finished nothing is removed).
    """
    out = Path(out)
    overrides = dict(overrides or {})
    _check_device(overrides.get("train.device", "cpu"))  # before anything is created in `out`
    dist = init_distributed(overrides.get("train.device", "cpu"))
    with hold_run_folder(out, dist):  # before the folder checks: two runs started together meet here
        if resume:
            config = resolve_for_resume(out, data_paths, variant, preset, file_config, overrides, recipe)
        else:
            if out.exists() and any(out.iterdir()):
                if not overwrite:
                    raise ConfigError(f"run folder {out} already exists; use --resume to continue it or --overwrite to replace it")
                if not looks_like_run(out):
                    raise ConfigError(f"{out} is not a geosem run folder, so --overwrite will not delete it")
            if not data_paths:
                raise ConfigError("no dataset given: pass at least one .hdf5 file written by `geosem collect`")
            config = add_layout(resolve_run_config(data_paths, variant or DEFAULT_VARIANT, preset or DEFAULT_PRESET,
                                                   file_config, overrides, recipe or DEFAULT_RECIPE))
            _check_device(config.train.device)  # also a device from --config
            if config.train.autoencoder_from is not None:
                check_reusable(Path(config.train.autoencoder_from), config.model)
            barrier(dist)  # every rank has checked the folder before rank 0 replaces it
            if overwrite and dist.main and out.exists():
                shutil.rmtree(out)
        barrier(dist)
        existed = out.is_dir()  # for a new run: an empty folder, or none (--overwrite removed it above)
        try:
            return run(out, config, resume=resume, progress=progress, time_limit_s=time_limit_s)
        except DiskFull as e:  # a new run that finished nothing leaves no folder
            raise after_full_disk(e, out, fresh=not resume) from None
        except schema.SchemaError:
            # a dataset that validates but cannot be read (a damaged chunk) fails while the frames
            # load, before any training: the new run's folder would only make the next plain run refuse
            if not resume and dist.main:
                remove_unstarted_run(out, existed)
            raise

