"""`geosem eval`: closed-loop success of checkpoints (and the scripted expert) on the sim tasks."""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path

import numpy as np
import typer

from geosem_cli.errors import UserError, as_user_error, user_errors
from geosem_cli.limits import cap_workers
from geosem_cli.paths import check_output_dir
from geosem_common.outputs import OutputLock
from geosem_common.policy import EXPERT, Prebuilt, check_grasp_hold, check_n_action_steps, default_n_action_steps
from geosem_common.schema import DEFAULT_RESOLUTION
from sim.evaluation.config import EvalConfig
from sim.evaluation.evaluate import evaluate
from sim.evaluation.log import EvalResumeError, check_resume, describe_policy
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


def inspect_checkpoints(paths: list[str], device: str) -> tuple[dict, list[str]]:
    """Every checkpoint's summary (config and fingerprint, no weights), one per content: the same
    checkpoint spelled twice is evaluated once. Returns (label -> summary, notes for the user)."""
    from model.training.checkpoint import summary
    from model.training.device import check_device

    with as_user_error():
        check_device(device)
    found, notes = {}, []
    for path in paths:
        s = summary(path)
        same = next((label for label, other in found.items() if other.fingerprint == s.fingerprint), None)
        if same is not None:
            notes.append(f"{path} is the same checkpoint as {same} (fingerprint {s.fingerprint[:12]}); evaluating it once")
            continue
        found[path] = s
    return found, notes


def load_policies(summaries: dict, device: str, workers: int, compile: bool = False, hold: dict | None = None) -> dict:
    """Load every checkpoint once here (workers build their own copy from a picklable factory;
    in-process, the loaded one is reused). hold: the grasp hold's options (EvalConfig.hold).
    Returns label -> factory."""
    from model.policy.policy import WAMPolicy  # torch: only when there are checkpoints to load

    factories = {}
    for path in summaries:
        with as_user_error():
            loaded = WAMPolicy(path, device=device, compile=compile and workers <= 1, **(hold or {}))
        if loaded.compile_s is not None:
            typer.echo(f"{path}: compiled the inference graphs in {loaded.compile_s:.1f} s")
        factories[path] = (Prebuilt(loaded) if workers <= 1
                           else functools.partial(WAMPolicy, path, device=device, compile=compile, **(hold or {})))
    return factories


def describe(path: str, s, n_action_steps: int | None) -> dict:
    """A checkpoint's entry in eval_info.json's "policies" section, from its summary."""
    return describe_policy(None, path, fingerprint=s.fingerprint, chunk_size=s.chunk_size,
                           n_action_steps=n_action_steps or default_n_action_steps(s.chunk_size),
                           resolution=s.resolution, variant=s.variant, preset=s.preset, step=s.step)


def eval_command(
    checkpoints: list[str] = typer.Argument(None, help="Checkpoints: run folders, step folders or exports."),
    task: list[str] = typer.Option(..., "--task", "-t", help="Task(s), or a Meta-World task set (metaworld/mt10); repeat or comma-separate."),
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
    rerun: bool = typer.Option(False, "--rerun", help="Evaluate again a checkpoint whose content changed since --out recorded it."),
    compile: bool = typer.Option(False, "--compile", help="Run inference through torch.compile (same actions, faster; compiles once per process, minutes the first time)."),
    grasp_hold: float = typer.Option(0.0, "--grasp-hold", help="Hold the waypoint head's grasp point once the TCP is within this many metres of it, until the gripper closes (0 = off; docs/model.md)."),
    grasp_hold_from: float = typer.Option(0.0, "--grasp-hold-from", help="With --grasp-hold: hold the median of the head's points since the TCP came within this many metres of them (0 = off: the point of that moment)."),
) -> None:
    """Evaluate policies in closed loop and print a success table with 95% intervals."""
    with user_errors(), contextlib.ExitStack() as held:
        paths = list(checkpoints or [])
        if policy is not None and policy != EXPERT:
            raise UserError(f"--policy must be 'expert', got {policy!r}")
        if not paths and policy is None:
            raise UserError("nothing to evaluate: give at least one CHECKPOINT or --policy expert")
        if videos and out is None:
            raise UserError("--videos needs --out, the folder the videos are written to")
        if out is not None:
            check_output_dir(out, "--out")
            held.enter_context(OutputLock(out, "geosem eval"))  # a second writer is refused before any work
        if threads is not None and threads < 1:
            raise UserError(f"--threads must be >= 1, got {threads}")

        summaries, notes = inspect_checkpoints(paths, device) if paths else ({}, [])
        for note in notes:
            typer.echo(note)
        resolutions = {s.resolution for s in summaries.values()}
        if len(resolutions) > 1:
            raise UserError(f"the checkpoints were trained at different resolutions {sorted(resolutions)}; evaluate them separately")
        if resolution is None:
            resolution = resolutions.pop() if resolutions else DEFAULT_RESOLUTION
        elif resolutions and resolution not in resolutions:
            raise UserError(f"--resolution {resolution} differs from the checkpoint's {resolutions.pop()}")
        with as_user_error():
            for s in summaries.values():
                check_n_action_steps(n_action_steps, s.chunk_size)
                check_grasp_hold(grasp_hold, s)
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
                grasp_hold=grasp_hold,
                grasp_hold_from=grasp_hold_from,
            )
        info: dict[str, dict] = {EXPERT: describe_policy(None, None)} if policy == EXPERT else {}
        info.update({path: describe(path, s, n_action_steps) for path, s in summaries.items()})
        try:  # a folder that cannot be continued is refused before any checkpoint loads
            check_resume(out, config, info, rerun=rerun)
        except EvalResumeError as e:
            raise UserError(str(e)) from None

        if threads is not None and paths:
            import torch  # heavy: only when checkpoints are evaluated

            # In this process (workers=1) at once; workers get it through EvalConfig.threads. On a
            # loaded machine fewer threads than cores is much faster (oversubscribed OpenMP spins).
            torch.set_num_threads(threads)
        config.workers = cap_workers(config.workers)
        factories: dict[str, object] = {EXPERT: EXPERT} if policy == EXPERT else {}
        factories.update(load_policies(summaries, device, config.workers, compile, config.hold()))

        try:
            result = evaluate(config, factories, out, policy_info=info, progress=progress, rerun=rerun)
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
