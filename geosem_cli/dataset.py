"""`geosem dataset info PATH`, `geosem dataset check PATH` and
`geosem dataset view PATH --episode I --rrd OUT.rrd`."""

from __future__ import annotations

from pathlib import Path

import typer

from geosem_cli.errors import UserError, user_errors
from geosem_cli.paths import check_output_file
from geosem_common.dataset_info import check_chunks, summarize
from geosem_common.schema import validate
from sim.visualize import write_dataset_episode


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="Look at a dataset: a summary, or one episode as a rerun recording.",
                      no_args_is_help=True)
    app.add_typer(sub, name="dataset")

    @sub.command()
    def info(path: Path = typer.Argument(..., help="Dataset file (.hdf5)."),
             instructions: int = typer.Option(10, help="How many distinct instructions to print.")) -> None:
        """Episodes, steps, instructions and the semantic class histogram (from every k-th frame:
        `geosem dataset check` reads every chunk)."""
        with user_errors():
            s = summarize(path)
            typer.echo(f"{s['path']}: {s['episodes']} episodes, {s['steps']} steps "
                       f"(mean {s['mean_length']:.1f}), {s['successes']} successful")
            typer.echo(f"cameras {', '.join(s['cameras'])} at {s['resolution'][0]}x{s['resolution'][1]}, "
                       f"{s['control_hz']:g} Hz")
            typer.echo("tasks: " + ", ".join(f"{k} ({v})" for k, v in s["tasks"].items()))
            if s["splits"]:
                typer.echo("split (/mask): " + ", ".join(f"{n} {key}" for key, n in s["splits"].items()))
            for key, names in s["splits_missing"].items():
                typer.echo(f"  /mask/{key} also lists {_names(names)}, which the file does not hold (not counted; "
                           f"`geosem dataset check {path}` refuses the file)")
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
            typer.echo(f"(the file's structure and a sample of its frames were read; `geosem dataset check {path}` "
                       "reads every chunk)")

    @sub.command()
    def check(path: Path = typer.Argument(..., help="Dataset file (.hdf5).")) -> None:
        """Read every chunk of every array against its checksum; exit 2 naming the damaged ones."""
        with user_errors():
            r = check_chunks(path)
            damaged = r["damaged"]
            if damaged:
                where = "; ".join(f"{name} chunk {i}" for name, i, _ in damaged[:3])
                more = f" and {len(damaged) - 3} more" if len(damaged) > 3 else ""
                raise UserError(f"{path} has {len(damaged)} damaged chunk{'s' if len(damaged) > 1 else ''} of "
                                f"{r['chunks']}: {where}{more} ({damaged[0][2]})")
            if r["masks_missing"]:
                key, names = next(iter(r["masks_missing"].items()))
                raise UserError(f"{path}: /mask/{key} lists {_names(names)}, which the file does not hold (removed "
                                "after collection?), so robomimic's split would fail on it; restore the episode, or "
                                "delete the file's /mask group (robomimic then trains on every episode)")
            typer.echo(f"{path}: all {r['chunks']} chunks of {r['arrays']} arrays read "
                       f"({r['bytes'] / 2**20:.1f} MiB decompressed), no damage found")

    @sub.command()
    def view(path: Path = typer.Argument(..., help="Dataset file (.hdf5)."),
             episode: int = typer.Option(0, "--episode", "-e", help="Episode index (demo_<i>)."),
             rrd: Path = typer.Option(..., "--rrd", help="Output rerun recording (.rrd).")) -> None:
        """Write one episode to a rerun recording: RGB, depth, segmentation, state and action curves."""
        with user_errors():
            check_output_file(rrd, "--rrd", suffix=".rrd")
            info = validate(path)
            # --episode I is demo_I, whatever is missing before it (episodes are sorted by index)
            last = int(info.episodes[-1].split("_")[1])
            if not 0 <= episode <= last:
                raise UserError(f"--episode must be between 0 and {last} for {path}, got {episode}")
            name = f"demo_{episode}"
            if name not in info.episodes:
                raise UserError(f"{path} has no {name} (removed after collection?); its episodes are "
                                f"{_names(info.episodes)}")
            steps = write_dataset_episode(info, info.episodes.index(name), rrd)
            typer.echo(f"wrote {name} ({steps} steps) to {rrd}; open it with `rerun {rrd}`")


def _names(names, most: int = 5) -> str:
    """demo_0, demo_2 and 3 more."""
    shown = ", ".join(names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")
