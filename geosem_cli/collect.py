"""`geosem collect TASK --episodes N --out PATH`: expert demonstrations into a dataset file."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from tqdm import tqdm

from geosem_cli.errors import UserError, as_user_error, user_errors
from geosem_cli.limits import cap_workers
from geosem_cli.paths import check_output_file, check_path_length
from geosem_common.schema import DEFAULT_RESOLUTION, SchemaError, validate
from sim.collect import CollectConfig, collect
from sim import metaworld_suite as MW
from sim.tasks import SCENES, SELECTION_SCENES, TASKS, task_list


def _check_output(out: Path, overwrite: bool, append: bool) -> str:
    """The writer mode for `out`; refuses an existing file unless asked, and unwritable places."""
    if overwrite and append:
        raise UserError("--overwrite and --append exclude each other; choose one")
    check_path_length(out, "--out")
    if out.is_dir():
        raise UserError(f"--out {out} is a directory; expected a file path such as {out / 'dataset.hdf5'}")
    check_output_file(out, "--out")
    if out.exists():
        if append:
            return "a"
        if not overwrite:
            raise UserError(f"{out} already exists; pass --overwrite to replace it or --append to add to it")
        return "w"
    if append:
        raise UserError(f"--append needs an existing dataset, but {out} does not exist")
    return "w"


def list_tasks() -> str:
    lines = ["tasks:"]
    for name, spec in TASKS.items():
        lines.append(f"  {name:<11} {spec.description} (at most {spec.max_steps} steps)")
    lines.append("scenes: " + ", ".join(SCENES) + "  (base: training mat; b1 yellow mat; "
                 "b2 blue-yellow checker mat; d table raised 4 cm)")
    lines.append("selection scenes: " + ", ".join(SELECTION_SCENES) + "  (v1 mauve mat; v2 speckled mat; v3 ruled mat; for "
                 "choosing a lever, never evaluated)")
    lines.append(f"Meta-World v3 tasks (scene base only, at most {MW.MAX_STEPS} steps; group as DP3 reports them):")
    for name in MW.task_names():
        lines.append(f"  {name:<40} {MW.group_of(name):<9}  {MW.TASKS[name[len(MW.PREFIX):]][0]}")
    lines.append("Meta-World task sets (--episodes of each task): "
                 + ", ".join(f"{MW.PREFIX}{k} ({len(v)} tasks)" for k, v in MW.TASK_SETS.items()))
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    @app.command("collect")
    def collect_command(
        task: Optional[str] = typer.Argument(None, help="Task name, or a Meta-World task set (see --list)."),
        episodes: int = typer.Option(50, "--episodes", "-n", help="Successful episodes to keep."),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output dataset file (.hdf5)."),
        scene: str = typer.Option("base", "--scene", "-s", help=f"Scene: {', '.join(SCENES)}."),
        workers: int = typer.Option(1, help="Worker processes."),
        seed: int = typer.Option(0, help="Base seed; episode i uses episode_seed(seed, i, 'train')."),
        resolution: int = typer.Option(DEFAULT_RESOLUTION, help="Square image size in pixels for both cameras."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
        append: bool = typer.Option(False, "--append", help="Add episodes to an existing output file."),
        detour: float = typer.Option(0.0, "--detour", help="The expert arrives above the object up to this far "
                                     "to its side (m) and descends diagonally to it: off-path views labelled with "
                                     "its own grasp (sim/experts.py). 0: the straight approach."),
        list_: bool = typer.Option(False, "--list", help="List tasks and scenes and exit."),
    ) -> None:
        """Collect scripted-expert demonstrations (RGB, depth, semantics, state, actions) into HDF5."""
        with user_errors():
            if list_:
                typer.echo(list_tasks())
                return
            if task is None:
                raise UserError(f"name a task to collect; expected one of {', '.join(TASKS)} (or pass --list)")
            if out is None:
                raise UserError("--out is required: the dataset file to write, e.g. --out data/easy-pick.hdf5")
            mode = _check_output(out, overwrite, append)
            with as_user_error():
                config = CollectConfig(task, episodes, out, scene, workers, seed, resolution, mode, detour=detour)
            config.workers = cap_workers(config.workers)
            summary = _run(config)
            if len(summary.per_task) > 1:
                for name, (kept, failed) in summary.per_task.items():
                    typer.echo(f"  {name:<40} expert succeeded in {kept}/{kept + failed} = "
                               f"{100 * kept / max(kept + failed, 1):.0f}%")
            tried = summary.kept + summary.failed
            typer.echo(
                f"kept {summary.kept} episodes ({summary.steps} steps), discarded {summary.failed} expert "
                f"failures (the expert succeeded in {100 * summary.kept / max(tried, 1):.1f}% of {tried}), "
                f"{summary.episodes_per_s:.2f} episodes/s, {summary.frames_per_s:.1f} frames/s -> {summary.path}")


def _run(config: CollectConfig):
    state = {"kept": 0, "bar": None}

    def progress(kept: int, failed: int) -> None:
        if state["bar"] is None:  # drawn from the first episode on: a refusal before it prints one line
            state["bar"] = tqdm(total=config.episodes * len(task_list(config.task)), unit="ep", desc=f"{config.task}/{config.scene}",
                                dynamic_ncols=True)
        state["bar"].update(kept - state["kept"])
        state["kept"] = kept
        state["bar"].set_postfix(failed=failed)

    try:
        summary = collect(config, progress)
    except SchemaError as e:
        raise UserError(f"cannot append: {e}") from None
    except RuntimeError as e:
        raise UserError(str(e)) from None
    finally:
        if state["bar"] is not None:
            state["bar"].close()
    validate(summary.path)
    return summary
