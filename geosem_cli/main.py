"""Entry point: `geosem <subcommand>`. Each subcommand lives in its own module with `register(app)`.

Heavy libraries (torch, mujoco) are imported inside the commands so that `--help` stays fast.
"""

from __future__ import annotations

import os

import typer

# Headless rendering by default (Mesa EGL); a user's own setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from geosem_cli import collect, dataset, deploy_sim, eval as eval_cmd, inspect_run, probe, train  # noqa: E402
from geosem_cli.study import command as study  # noqa: E402
from geosem_cli.errors import OneLineErrors  # noqa: E402

app = typer.Typer(
    name="geosem",
    help="Geometry- and Semantic-aware World Action Models: collect, train, inspect, eval, probe, deploy-sim, study.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=OneLineErrors,
)

for module in (collect, dataset, train, inspect_run, eval_cmd, probe, deploy_sim, study):
    module.register(app)


if __name__ == "__main__":
    app()
