"""`geosem inspect`: a run's gradient-conflict records as a figure and a table of medians.

    geosem inspect runs/geosem                      # runs/geosem/grad_conflict.png + the table
    geosem inspect runs/geosem --out conflict.png

Reads the records `geosem train --grad-conflict-every N` wrote (model/training/gradreport.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from geosem_cli.errors import as_user_error, user_errors
from geosem_cli.paths import check_output_file

FIGURE = "grad_conflict.png"


def inspect_command(
    run: Path = typer.Argument(..., help="Run folder of `geosem train` (its metrics.jsonl)."),
    out: Path = typer.Option(None, "--out", "-o", help=f"Figure to write (default RUN/{FIGURE})."),
) -> None:
    """Plot the objectives' gradient cosines over training (one line per pair) and print their medians."""
    with user_errors():
        from model.training import gradreport

        with as_user_error():
            records = gradreport.read_records(run)
        path = check_output_file(out if out is not None else run / FIGURE, "--out", ".png")
        typer.echo(gradreport.format_table(records, run, gradreport.training_cost(run)))
        gradreport.conflict_figure(records, path, f"gradient conflict on the video expert: {run}")
        typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect_command)
