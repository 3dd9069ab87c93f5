"""`geosem dataset info PATH` and `geosem dataset view PATH --episode I --rrd OUT.rrd`."""

from __future__ import annotations

from pathlib import Path

import typer

from geosem_cli.errors import UserError, user_errors
from geosem_common.dataset_info import summarize
from geosem_common.schema import validate
from sim.visualize import write_dataset_episode


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="Look at a dataset: a summary, or one episode as a rerun recording.",
                      no_args_is_help=True)
    app.add_typer(sub, name="dataset")

    @sub.command()
    def info(path: Path = typer.Argument(..., help="Dataset file (.hdf5)."),
             instructions: int = typer.Option(10, help="How many distinct instructions to print.")) -> None:
        """Episodes, steps, instructions and the semantic class histogram."""
        with user_errors():
            s = summarize(path)
            typer.echo(f"{s['path']}: {s['episodes']} episodes, {s['steps']} steps "
                       f"(mean {s['mean_length']:.1f}), {s['successes']} successful")
            typer.echo(f"cameras {', '.join(s['cameras'])} at {s['resolution'][0]}x{s['resolution'][1]}, "
                       f"{s['control_hz']:g} Hz")
            typer.echo("tasks: " + ", ".join(f"{k} ({v})" for k, v in s["tasks"].items()))
            texts = sorted(s["instructions"].items(), key=lambda kv: -kv[1])
            typer.echo(f"instructions ({len(texts)} distinct):")
            for text, n in texts[:instructions]:
                typer.echo(f"  {n:4d}  {text}")
            if s["class_share"] is None:
                typer.echo("no segmentation in this file")
            else:
                typer.echo("class histogram (share of pixels, both cameras):")
                for name, share in s["class_share"].items():
                    typer.echo(f"  {name:<10} {100 * share:6.2f}%")

    @sub.command()
    def view(path: Path = typer.Argument(..., help="Dataset file (.hdf5)."),
             episode: int = typer.Option(0, "--episode", "-e", help="Episode index (demo_<i>)."),
             rrd: Path = typer.Option(..., "--rrd", help="Output rerun recording (.rrd).")) -> None:
        """Write one episode to a rerun recording: RGB, depth, segmentation, state and action curves."""
        with user_errors():
            info = validate(path)
            if not 0 <= episode < len(info.episodes):
                raise UserError(f"--episode must be between 0 and {len(info.episodes) - 1} for {path}, got {episode}")
            parent = rrd.parent if str(rrd.parent) else Path(".")
            if not parent.is_dir():
                raise UserError(f"cannot write {rrd}: the directory {parent} does not exist")
            steps = write_dataset_episode(info, episode, rrd)
            typer.echo(f"wrote {info.episodes[episode]} ({steps} steps) to {rrd}; open it with `rerun {rrd}`")
