"""What the machine can run, settled before the work starts: --workers at most the cores."""

from __future__ import annotations

import typer

from sim.deploy import available_cores


def cap_workers(workers: int, option: str = "--workers", cores: int | None = None) -> int:
    """`workers`, or the cores this process may run on when it asks for more, with a one-line
    warning: worker processes beyond the cores only take turns on them (each also starts its own
    renderer and simulator), so a run with more is slower, not faster. A count below 1 is left
    for the command's own check to refuse."""
    cores = available_cores() if cores is None else int(cores)
    if workers <= cores:
        return workers
    typer.echo(f"warning: {option} {workers} is more than the {cores} cores this process may run on; "
               f"running {cores} workers", err=True)
    return cores
