"""`geosem eval`: closed-loop success of checkpoints (and the scripted expert) on the sim tasks."""

from __future__ import annotations

import functools
from pathlib import Path

import typer

from geosem_cli.errors import UserError, user_errors


def split_list(values: list[str] | None) -> list[str]:
    """`--task a --task b,c` -> [a, b, c], order kept, repeats dropped."""
    out: list[str] = []
    for v in values or []:
        for part in v.split(","):
            part = part.strip()
            if part and part not in out:
                out.append(part)
    return out


class Prebuilt:
    """A factory returning a policy already built in this process (no reload when workers=1)."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self):
        return self.policy


def checkpoint_policy(path: str, device: str = "cpu", n_action_steps: int | None = None):
    """Load a checkpoint as a policy; a missing, damaged or mismatched one raises CheckpointError."""
    from model.policy import WAMPolicy

    try:
        policy = WAMPolicy(path, n_action_steps=n_action_steps, device=device)
    except ValueError as e:  # n_action_steps outside [1, chunk_size]; CheckpointError passes through
        from geosem_common.schema import SchemaError

        if isinstance(e, SchemaError):
            raise
        raise UserError(str(e)) from None
    return policy


def policy_description(policy, path: str | None) -> dict:
    info = {"kind": "checkpoint" if path else "expert"}
    if path:
        info["path"] = str(Path(path).resolve())
    for name in ("chunk_size", "n_action_steps", "resolution", "variant", "preset", "step"):
        value = getattr(policy, name, None)
        if isinstance(value, (int, float, str, bool)):
            info[name] = value
    return info


def policy_resolution(policy) -> int | None:
    value = getattr(policy, "resolution", None)
    if isinstance(value, (tuple, list)):
        value = value[0]
    return int(value) if value is not None else None


def eval_command(
    checkpoints: list[str] = typer.Argument(None, help="Checkpoints: run folders, step folders or exports."),
    task: list[str] = typer.Option(..., "--task", "-t", help="Task(s); repeat or comma-separate."),
    variant: str = typer.Option("base", "--variant", "-v", help="Variants, comma-separated: base,b1,b2,d."),
    episodes: int = typer.Option(50, "--episodes", "-n", help="Episodes per task and variant."),
    workers: int = typer.Option(1, "--workers", "-w", help="Parallel worker processes."),
    seed: int = typer.Option(0, "--seed", help="Base seed; episode i uses episode_seed(seed, i, 'eval')."),
    out: Path = typer.Option(None, "--out", "-o", help="Folder for eval_info.json and videos; a rerun continues it."),
    policy: str = typer.Option(None, "--policy", help="'expert': also evaluate the scripted expert (the upper bound)."),
    n_action_steps: int = typer.Option(None, "--n-action-steps", help="Actions executed per replan (default: a third of the chunk)."),
    videos: int = typer.Option(0, "--videos", help="Write mp4s of the first N episodes of every cell (needs --out)."),
    resolution: int = typer.Option(None, "--resolution", help="Camera resolution (default: the checkpoint's, else 96)."),
    max_steps: int = typer.Option(None, "--max-steps", help="Override the per-task step limit."),
    device: str = typer.Option("cpu", "--device", help="Torch device for checkpoints."),
    threads: int = typer.Option(None, "--threads", help="Torch threads per process (default: the cores shared among workers)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Evaluate policies in closed loop and print a success table with 95% intervals."""
    with user_errors():
        from sim.evaluate import EXPERT, EvalConfig, EvalResumeError, evaluate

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
            import torch

            # In this process (workers=1) at once; workers get it through EvalConfig.threads. On a
            # loaded machine fewer threads than cores is much faster (oversubscribed OpenMP spins).
            torch.set_num_threads(threads)
        factories: dict[str, object] = {}
        info: dict[str, dict] = {}
        resolutions = set()
        if policy == EXPERT:
            factories[EXPERT] = EXPERT
            info[EXPERT] = policy_description(None, None)
        for path in paths:
            loaded = checkpoint_policy(path, device, n_action_steps)  # refuses bad checkpoints here
            info[path] = policy_description(loaded, path)
            if policy_resolution(loaded) is not None:
                resolutions.add(policy_resolution(loaded))
            # Workers build their own copy; in-process, the loaded one is reused.
            factories[path] = Prebuilt(loaded) if workers <= 1 else functools.partial(checkpoint_policy, path, device, n_action_steps)
        if len(resolutions) > 1:
            raise UserError(f"the checkpoints were trained at different resolutions {sorted(resolutions)}; evaluate them separately")
        if resolution is None:
            resolution = resolutions.pop() if resolutions else 96
        elif resolutions and resolution not in resolutions:
            raise UserError(f"--resolution {resolution} differs from the checkpoint's {resolutions.pop()}")

        try:
            config = EvalConfig(
                tasks=tuple(split_list(task)),
                variants=tuple(split_list([variant])),
                episodes=episodes,
                seed=seed,
                n_action_steps=n_action_steps,
                workers=workers,
                resolution=resolution,
                max_steps=max_steps,
                videos=videos,
                threads=threads,
            )
        except ValueError as e:
            raise UserError(str(e)) from None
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
    import numpy as np

    lines = []
    for label in labels:
        lat = [r.latency_ms_median for r in records if r.policy == label and r.latency_ms_median is not None]
        if lat:
            lines.append(f"{label}: median inference latency {np.median(lat):.1f} ms per chunk")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
