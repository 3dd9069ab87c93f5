"""`geosem train`: parse the options, call model.training.train.train, print the summary.

    geosem train data.hdf5 --variant geosem --preset tiny --out runs/geosem     # the default recipe
    geosem train data.hdf5 --recipe paper --out runs/paper      # the paper's path (model/training/recipes.py)
    geosem train data.hdf5 --out runs/geosem lr=3e-4 depth=6 autoencoder.latent_channels=16
    geosem train --out runs/geosem --resume --steps 8000          # continue, extend the schedule
    geosem train data.hdf5 --out runs/pc --grad-surgery pcgrad --grad-conflict-every 50
    torchrun --nproc-per-node 2 -m geosem_cli.main train data.hdf5 --out runs/ddp   # DDP (gloo)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import typer

from geosem_cli.errors import UserError, user_errors
from geosem_cli.paths import check_output_dir
# plain dataclasses and dicts (no torch), so that `--help` stays fast
from model.network.config import DEFAULT_PRESET, DEFAULT_VARIANT, GRAD_SURGERIES, PRESETS, VARIANTS
from model.training.recipes import DEFAULT_RECIPE, RECIPES

# The choices of --variant, --preset and --recipe are the registries' keys.
VariantName = Literal[tuple(VARIANTS)]
PresetName = Literal[tuple(PRESETS)]
RecipeName = Literal[tuple(RECIPES)]
SurgeryName = Literal[tuple(GRAD_SURGERIES)]
RECIPE_HELP = (f"Named training options over the preset (default {DEFAULT_RECIPE}), under --config, "
               "key=value and the flags: " + "; ".join(f"{name}, {r.summary}" for name, r in RECIPES.items()) + ".")


def train_command(
    args: list[str] = typer.Argument(None, help="Dataset files (.hdf5), then optional key=value overrides."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (config, metrics, checkpoints, export)."),
    variant: VariantName = typer.Option(None, "--variant",
                                        help=f"Which losses the model gets (default {DEFAULT_VARIANT})."),
    preset: PresetName = typer.Option(None, "--preset",
                                      help=f"Model size preset and its training defaults (default {DEFAULT_PRESET})."),
    recipe: RecipeName = typer.Option(None, "--recipe", help=RECIPE_HELP),
    steps: int = typer.Option(None, "--steps", help="WAM optimizer steps."),
    ae_steps: int = typer.Option(None, "--ae-steps", help="Autoencoder optimizer steps (stage 1)."),
    batch_size: int = typer.Option(None, "--batch-size", help="Global batch size (split across processes)."),
    seed: int = typer.Option(None, "--seed", help="Seed of the split, initialization, noise and data order."),
    autoencoder: Path = typer.Option(None, "--autoencoder",
                                     help="Reuse this finished run's stage-1 autoencoder and latent statistics."),
    config: Path = typer.Option(None, "--config", help="JSON config (the layout of RUN_DIR/config.json, or part of it)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete an existing run folder in --out first."),
    device: str = typer.Option(None, "--device", help="cpu or cuda."),
    grad_conflict_every: int = typer.Option(
        None, "--grad-conflict-every", metavar="N",
        help="Every N steps, measure the objectives' gradient norms and cosines on the video expert (0: off)."),
    grad_surgery: SurgeryName = typer.Option(
        None, "--grad-surgery", help="How the objectives' gradients combine: none (their sum) or pcgrad."),
    for_minutes: float = typer.Option(
        None, "--for-minutes", metavar="M",
        help="Stop at the first step after M minutes, with a checkpoint of that step; --resume continues it."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Train a World Action Model: the autoencoder stage, then the WAM, with checkpoints and an export."""
    with user_errors():
        from model.training.overrides import ConfigError, parse_overrides
        from model.training.runlog import NonFiniteLoss
        from model.training.train import train

        data, pairs = split_args(list(args or []))
        if resume and overwrite:
            raise UserError("--resume and --overwrite contradict each other; pick one")
        check_output_dir(out, "--out")
        if for_minutes is not None and not for_minutes > 0:
            raise UserError(f"--for-minutes must be a positive number of minutes, got {for_minutes}")
        if autoencoder is not None and not autoencoder.is_dir():
            raise UserError(f"--autoencoder {autoencoder} is not a folder; expected a finished run folder")
        try:
            overrides = parse_overrides(pairs)
            for name, value in (("steps", steps), ("ae_steps", ae_steps), ("batch_size", batch_size),
                                ("seed", seed), ("device", device), ("grad_conflict_every", grad_conflict_every),
                                ("grad_surgery", grad_surgery)):
                if value is not None:
                    overrides[f"train.{name}"] = value
            if autoencoder is not None:
                overrides["train.autoencoder_from"] = str(autoencoder.resolve())
            summary = train(out, data, variant, preset, _read_config(config), overrides, resume=resume,
                            overwrite=overwrite, progress=progress,
                            time_limit_s=None if for_minutes is None else 60.0 * for_minutes, recipe=recipe)
        except (ConfigError, NonFiniteLoss) as e:
            raise UserError(str(e)) from None
        if summary.is_main:
            typer.echo(_summary_text(summary))


DATA_SUFFIXES = (".hdf5", ".h5")


def split_args(args: list[str]) -> tuple[list[str], list[str]]:
    """(dataset paths, key=value overrides): an existing file or a name ending in .hdf5/.h5 is a
    dataset even when it contains '=' (a=b.hdf5), anything else with '=' an override."""
    data, pairs = [], []
    for a in args:
        is_data = "=" not in a or Path(a).is_file() or a.endswith(DATA_SUFFIXES)
        (data if is_data else pairs).append(a)
    return data, pairs


def _read_config(path: Path | None) -> dict:
    if path is None:
        return {}
    try:
        config = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read the config file {path} ({e})") from None
    if not isinstance(config, dict):
        raise UserError(f"the config file {path} must hold a JSON object, got {type(config).__name__}")
    return config


def _summary_text(s) -> str:
    cfg = s.config
    recipe = f"recipe {cfg.recipe}" if cfg.recipe is not None else "no recipe"
    lines = [f"trained {cfg.variant} ({cfg.preset}, {recipe}) for {s.steps} steps in {s.wall_s / 60:.1f} min "
             f"({s.samples_per_s:.0f} samples/s)"]
    if s.ae_psnr is not None:
        lines.append(f"  autoencoder held-out PSNR {s.ae_psnr:.2f} dB")
    if s.final_losses:
        lines.append("  last losses: " + ", ".join(f"{k} {v:.4f}" for k, v in sorted(s.final_losses.items())))
    if s.validation:
        lines.append("  validation:  " + ", ".join(f"{k[4:]} {v:.4g}" for k, v in sorted(s.validation.items())))
    if s.grad_conflict:
        c = s.grad_conflict
        lines.append(f"  gradient conflict: {c['measurements']} measurements took {c['seconds']:.1f} s, "
                     f"{100 * c['fraction']:.1f} % of the training loop (`geosem inspect {s.run_dir}` plots them)")
    if s.checkpoint:
        lines.append(f"  checkpoint {s.checkpoint}")
    if s.export:
        lines.append(f"  export     {s.export}")
    elif s.steps < cfg.train.steps:
        lines.append(f"  stopped at step {s.steps} of {cfg.train.steps}: `geosem train --out {s.run_dir} --resume` "
                     "continues it")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    app.command(
        "train",
        context_settings={"allow_extra_args": False},
        help="Train a World Action Model on collected datasets (autoencoder stage, then the WAM).",
    )(train_command)
