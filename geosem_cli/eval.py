"""`geosem eval`: closed-loop success of checkpoints (and the scripted expert) on the sim tasks."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import typer

from geosem_cli.errors import UserError, as_user_error, user_errors
from geosem_common.policy import EXPERT, Prebuilt, check_n_action_steps, default_n_action_steps
from geosem_common.schema import DEFAULT_RESOLUTION
from sim.evaluation.config import EvalConfig
from sim.evaluation.evaluate import evaluate
from sim.evaluation.log import EvalResumeError, describe_policy
from sim.tasks import SCENES


def split_list(values: list[str] | None) -> list[str]:
    """`--task a --task b,c` -> [a, b, c], order kept, repeats dropped."""
    out: list[str] = []
    for v in values or []:
        for part in v.split(","):
            part = part.strip()
            if part and part not in out:
                out.append(part)
    return out


def load_checkpoints(paths: list[str], device: str, n_action_steps: int | None, workers: int):
    """Load every checkpoint once here (a bad one is refused before any episode runs).

    Returns (label -> factory, label -> eval_info.json description, the checkpoints' resolutions).
    Workers build their own copy from a picklable factory; in-process, the loaded one is reused.
    """
    from model.policy import WAMPolicy  # torch: only when there are checkpoints to load

    factories, info, resolutions = {}, {}, set()
    for path in paths:
        with as_user_error():
            loaded = WAMPolicy(path, device=device)
            check_n_action_steps(n_action_steps, loaded.chunk_size)
        executed = n_action_steps or default_n_action_steps(loaded.chunk_size)
        info[path] = describe_policy(loaded, path, n_action_steps=executed)
        resolutions.add(int(loaded.resolution))
        factories[path] = Prebuilt(loaded) if workers <= 1 else functools.partial(WAMPolicy, path, device=device)
    return factories, info, resolutions


def eval_command(
    checkpoints: list[str] = typer.Argument(None, help="Checkpoints: run folders, step folders or exports."),
    task: list[str] = typer.Option(..., "--task", "-t", help="Task(s); repeat or comma-separate."),
    scene: str = typer.Option("base", "--scene", "-s", help=f"Scenes, comma-separated: {','.join(SCENES)}."),
    episodes: int = typer.Option(50, "--episodes", "-n", help="Episodes per task and scene."),
    workers: int = typer.Option(1, "--workers", "-w", help="Parallel worker processes."),
    seed: int = typer.Option(0, "--seed", help="Base seed; episode i uses episode_seed(seed, i, 'eval')."),
    out: Path = typer.Option(None, "--out", "-o", help="Folder for eval_info.json and videos; a rerun continues it."),
    policy: str = typer.Option(None, "--policy", help="'expert': also evaluate the scripted expert (the upper bound)."),
    n_action_steps: int = typer.Option(None, "--n-action-steps", help="Actions executed per replan (default: a third of the chunk)."),
    videos: int = typer.Option(0, "--videos", help="Write mp4s of the first N episodes of every cell (needs --out)."),
    resolution: int = typer.Option(None, "--resolution", help=f"Camera resolution (default: the checkpoint's, else {DEFAULT_RESOLUTION})."),
    max_steps: int = typer.Option(None, "--max-steps", help="Override the per-task step limit."),
    device: str = typer.Option("cpu", "--device", help="Torch device for checkpoints."),
    threads: int = typer.Option(None, "--threads", help="Torch threads per process (default: the cores shared among workers)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Evaluate policies in closed loop and print a success table with 95% intervals."""
    with user_errors():
        paths = list(checkpoints or [])
        if policy is not None and policy != EXPERT:
            raise UserError(f"--policy must be 'expert', got {policy!r}")
        if not paths and policy is None:
            raise UserError("nothing to evaluate: give at least one CHECKPOINT or --policy expert")
        if len(set(paths)) != len(paths):
            raise UserError(f"checkpoint paths repeat in {paths}")
        if videos and out is None:
            raise UserError("--videos needs --out, the folder the videos are written to")

        if threads is not None and threads < 1:
            raise UserError(f"--threads must be >= 1, got {threads}")
        if threads is not None and paths:
            import torch  # heavy: only when checkpoints are evaluated

            # In this process (workers=1) at once; workers get it through EvalConfig.threads. On a
            # loaded machine fewer threads than cores is much faster (oversubscribed OpenMP spins).
            torch.set_num_threads(threads)
        factories: dict[str, object] = {}
        info: dict[str, dict] = {}
        if policy == EXPERT:
            factories[EXPERT] = EXPERT
            info[EXPERT] = describe_policy(None, None)
        loaded, loaded_info, resolutions = load_checkpoints(paths, device, n_action_steps, workers)
        factories.update(loaded)
        info.update(loaded_info)
        if len(resolutions) > 1:
            raise UserError(f"the checkpoints were trained at different resolutions {sorted(resolutions)}; evaluate them separately")
        if resolution is None:
            resolution = resolutions.pop() if resolutions else DEFAULT_RESOLUTION
        elif resolutions and resolution not in resolutions:
            raise UserError(f"--resolution {resolution} differs from the checkpoint's {resolutions.pop()}")

        with as_user_error():
            config = EvalConfig(
                tasks=tuple(split_list(task)),
                scenes=tuple(split_list([scene])),
                episodes=episodes,
                seed=seed,
                n_action_steps=n_action_steps,
                workers=workers,
                resolution=resolution,
                max_steps=max_steps,
                videos=videos,
                threads=threads,
            )
        try:
            result = evaluate(config, factories, out, policy_info=info, progress=progress)
        except EvalResumeError as e:
            raise UserError(str(e)) from None

        typer.echo(result.table)
        lat = _latency_lines(result.records, list(factories))
        if lat:
            typer.echo(lat)
        if result.path is not None:
            typer.echo(f"per-episode records: {result.path}")
        if result.interrupted:
            n = len(result.records)
            where = f"; rerun with --out {out} to continue" if out is not None else ""
            typer.echo(f"interrupted: {n} finished episodes kept{where}", err=True)
            raise typer.Exit(130)


def _latency_lines(records, labels) -> str:
    lines = []
    for label in labels:
        lat = [r.latency_ms_median for r in records if r.policy == label and r.latency_ms_median is not None]
        if lat:
            lines.append(f"{label}: median inference latency {np.median(lat):.1f} ms per chunk")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
