"""`geosem train`: resolve the run config, check the run folder, call model.train.run, summarize.

    geosem train data.hdf5 --variant geosem --preset tiny --out runs/geosem
    geosem train data.hdf5 --out runs/geosem lr=3e-4 depth=6 autoencoder.latent_channels=16
    geosem train --out runs/geosem --resume --steps 8000          # continue, extend the schedule
    torchrun --nproc-per-node 2 -m geosem_cli.main train data.hdf5 --out runs/ddp   # DDP (gloo)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import typer

from geosem_cli.errors import UserError, user_errors


def _parse_overrides(items: list[str]) -> dict:
    from model.train import parse_value

    out = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"{item!r} is neither a dataset file nor a key=value override")
        key, value = item.split("=", 1)
        out[key.strip()] = parse_value(value.strip())
    return out


def _looks_like_run(path: Path) -> bool:
    return (path / "config.json").is_file() or (path / "checkpoints").is_dir() or (path / "metrics.jsonl").is_file()


def train_command(
    args: list[str] = typer.Argument(None, help="Dataset files (.hdf5), then optional key=value overrides."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (config, metrics, checkpoints, export)."),
    variant: str = typer.Option(None, "--variant", help="rgb, geo, sem, geosem or plain (default geosem)."),
    preset: str = typer.Option(None, "--preset", help="Model size preset (default tiny)."),
    steps: int = typer.Option(None, "--steps", help="WAM optimizer steps."),
    ae_steps: int = typer.Option(None, "--ae-steps", help="Autoencoder optimizer steps (stage 1)."),
    batch_size: int = typer.Option(None, "--batch-size", help="Global batch size (split across processes)."),
    seed: int = typer.Option(None, "--seed", help="Seed of the split, initialization, noise and data order."),
    config: Path = typer.Option(None, "--config", help="JSON config (the layout of RUN_DIR/config.json, or part of it)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete an existing run folder in --out first."),
    device: str = typer.Option(None, "--device", help="cpu or cuda."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Train a World Action Model: the autoencoder stage, then the WAM, with checkpoints and an export."""
    with user_errors():
        import torch  # noqa: F401  (heavy import only when the command runs)

        from model import train as T

        args = list(args or [])
        data = [a for a in args if "=" not in a]
        overrides = _parse_overrides([a for a in args if "=" in a])
        for name, value in (("steps", steps), ("ae_steps", ae_steps), ("batch_size", batch_size),
                            ("seed", seed), ("device", device)):
            if value is not None:
                overrides[f"train.{name}"] = value
        if resume and overwrite:
            raise UserError("--resume and --overwrite contradict each other; pick one")
        file_config = {}
        if config is not None:
            try:
                file_config = json.loads(Path(config).read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise UserError(f"cannot read the config file {config} ({e})") from None

        dist = T.init_distributed(overrides.get("train.device", "cpu"))
        try:
            if resume:
                run_config = _resume_config(out, data, variant, preset, file_config, overrides)
            else:
                if out.exists() and any(out.iterdir()):
                    if not overwrite:
                        raise UserError(f"run folder {out} already exists; use --resume to continue it or --overwrite to replace it")
                    if not _looks_like_run(out):
                        raise UserError(f"{out} is not a geosem run folder, so --overwrite will not delete it")
                if not data:
                    raise UserError("no dataset given: pass at least one .hdf5 file written by `geosem collect`")
                run_config = T.resolve_run_config(data, variant or "geosem", preset or "tiny", file_config, overrides)
                run_config = T.add_layout(run_config)
                T._barrier(dist)  # every rank has checked the folder before rank 0 replaces it
                if overwrite and dist.main and out.exists():
                    shutil.rmtree(out)
            T._barrier(dist)
            summary = T.run(out, run_config, resume=resume, progress=progress)
        except T.ConfigError as e:
            raise UserError(str(e)) from None
        except T.NonFiniteLoss as e:
            raise UserError(str(e)) from None
        if dist.main:
            typer.echo(_summary_text(summary, run_config))


def _resume_config(out: Path, data, variant, preset, file_config, overrides) -> dict:
    """The run's own config with the new options applied; refuse changes that alter what it learns."""
    from model import train as T

    saved_path = out / "config.json"
    if not saved_path.is_file():
        raise UserError(f"nothing to resume: {out} has no config.json")
    saved = json.loads(saved_path.read_text())
    if data and [str(Path(p).resolve()) for p in data] != saved["data"]:
        raise UserError(f"--resume with other datasets ({data}) than the run was trained on ({saved['data']})")
    for name, value in (("variant", variant), ("preset", preset)):
        if value is not None and value != saved[name]:
            raise UserError(f"--resume with {name} {value!r}, but the run was trained with {saved[name]!r}")
    new = T.deep_merge(json.loads(json.dumps(saved)), {k: v for k, v in file_config.items() if k in ("model", "train")})
    for key, value in overrides.items():
        T._set_path(new, T.qualify_key(key), value)
    new = {**T.validate_run_config(new), "layout": saved.get("layout", {})}
    diff = T.config_differences(saved, new)
    if diff:
        raise UserError(f"cannot resume with a different config: {', '.join(diff)} differ from {saved_path}")
    return new


def _summary_text(s, cfg: dict) -> str:
    lines = [f"trained {cfg['variant']} ({cfg['preset']}) for {s.steps} steps in {s.wall_s / 60:.1f} min "
             f"({s.samples_per_s:.0f} samples/s)"]
    if s.ae_psnr is not None:
        lines.append(f"  autoencoder held-out PSNR {s.ae_psnr:.2f} dB")
    if s.final_losses:
        lines.append("  last losses: " + ", ".join(f"{k} {v:.4f}" for k, v in sorted(s.final_losses.items())))
    if s.validation:
        lines.append("  validation:  " + ", ".join(f"{k[4:]} {v:.4g}" for k, v in sorted(s.validation.items())))
    if s.checkpoint:
        lines.append(f"  checkpoint {s.checkpoint}")
    if s.export:
        lines.append(f"  export     {s.export}")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    app.command(
        "train",
        context_settings={"allow_extra_args": False},
        help="Train a World Action Model on collected datasets (autoencoder stage, then the WAM).",
    )(train_command)
