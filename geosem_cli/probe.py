"""`geosem probe`: depth probe and token clustering of frozen checkpoints, side by side.

Parses the options into a ProbeConfig, calls model.probe.probe_checkpoints, prints the table."""

from __future__ import annotations

from pathlib import Path

import typer

from geosem_cli.errors import UserError, user_errors
from geosem_cli.paths import check_output_dir


def probe_command(
    checkpoints: list[str] = typer.Argument(..., help="Checkpoints: run folders, step folders or exports."),
    data: Path = typer.Option(..., "--data", "-d", help="Dataset file written by `geosem collect`."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for probe.json and the figures."),
    layer: str = typer.Option("middle", "--layer", "-l", help="Video block index, 'middle' or 'all' (per-layer curve)."),
    samples: int = typer.Option(256, "--samples", "-n", help="Current frames probed (train + held-out episodes)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sample choice, the split and the probe training."),
    heldout: float = typer.Option(0.25, "--heldout", help="Fraction of episodes held out of every fit."),
    probe: str = typer.Option("linear", "--probe", help="Depth probe: 'linear' (per token + upsampling) or 'conv'."),
    steps: int = typer.Option(600, "--steps", help="Depth-probe optimisation steps (same for every checkpoint)."),
    depth_height: int = typer.Option(48, "--depth-height", help="Rows of the depth mosaic the probe predicts."),
    purity: float = typer.Option(0.75, "--purity", help="Share of a token's pixels its class must cover to be labelled."),
    embed: str = typer.Option("pca", "--embed", help="2D embedding of the cluster figure: 'pca' or 'tsne'."),
    cache: Path = typer.Option(None, "--cache", help="Feature cache folder (default: ~/.cache/geosem/probe)."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Always extract tokens, store nothing."),
    device: str = typer.Option("cpu", "--device", help="Torch device for the backbones."),
    threads: int = typer.Option(0, "--threads", help="Torch CPU threads (0: torch's choice; 1 is faster on a busy CPU)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Probe what frozen checkpoints' video tokens encode: depth (AbsRel, RMSE, delta) and classes
    (silhouette, kNN, linear accuracy), on identical samples with identical probe training."""
    with user_errors():
        check_output_dir(out, "--out")
        if cache is not None and not no_cache:
            check_output_dir(cache, "--cache")
        from model import probe as P
        from model.probe.clustering import ClusterConfig

        try:
            cfg = P.ProbeConfig(
                samples=samples,
                heldout_fraction=heldout,
                seed=seed,
                layer=P.parse_layer(layer),
                depth=P.DepthProbeConfig(kind=probe, steps=steps, height=depth_height, seed=seed),
                cluster=ClusterConfig(purity=purity, embed=embed, seed=seed),
                device=device,
            )
        except ValueError as e:
            raise UserError(str(e)) from None
        report = P.probe_checkpoints(checkpoints, data, out, cfg, cache=cache, use_cache=not no_cache,
                                     threads=threads, progress=progress, log=lambda m: typer.echo(m, err=True))
        typer.echo(P.format_table(report))
        typer.echo(
            f"{report['samples']['num_train']} training / {report['samples']['num_heldout']} held-out frames; "
            f"wrote {Path(out) / 'probe.json'} and {', '.join(report['figures'].values()) or 'no figures'} "
            f"in {report['seconds']:.1f} s"
        )


def register(app: typer.Typer) -> None:
    app.command("probe")(probe_command)
