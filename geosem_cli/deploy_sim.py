"""`geosem deploy-sim`: run a policy on the simulated robot at its control rate, served from its
own process, and record the episode with rerun."""

from __future__ import annotations

import functools
from pathlib import Path

import typer

from geosem_cli.errors import UserError, as_user_error, user_errors
from geosem_cli.paths import check_output_file
from geosem_common.outputs import DiskFull
from geosem_common.policy import EXPERT, check_grasp_hold, check_n_action_steps
from geosem_common.schema import DEFAULT_RESOLUTION
from sim.deploy import DeployLogger, limit_simulation_threads, run_deploy, split_cores
from sim.policy_server import PolicyServer, PolicyServerError
from sim.env import check_resolution
from sim.seeds import episode_seed
from sim.tasks import SCENES, check_scene, check_task


def deploy_command(
    checkpoint: str = typer.Argument(None, help="Checkpoint: run folder, step folder or export."),
    task: str = typer.Option(..., "--task", "-t", help="Task to run."),
    scene: str = typer.Option("base", "--scene", "-s", help=f"Scene: {', '.join(SCENES)}."),
    seed: int = typer.Option(0, "--seed", help="Base seed; the episode uses episode_seed(seed, 0, 'eval')."),
    rrd: Path = typer.Option(None, "--rrd", help="Save the rerun recording to this .rrd file."),
    spawn: bool = typer.Option(False, "--spawn", help="Open the rerun viewer (needs a display)."),
    policy: str = typer.Option(None, "--policy", help="'expert': drive the scripted expert instead of a checkpoint."),
    n_action_steps: int = typer.Option(None, "--n-action-steps", help="Actions executed per chunk (default: a third of it)."),
    max_steps: int = typer.Option(None, "--max-steps", help="Override the task's step limit."),
    resolution: int = typer.Option(None, "--resolution", help=f"Camera resolution (default: the checkpoint's, else {DEFAULT_RESOLUTION})."),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="Keep the task's control rate (sleep between ticks)."),
    device: str = typer.Option("cpu", "--device", help="Torch device for the policy server."),
    threads: int = typer.Option(None, "--threads", help="Torch threads of the policy server (default: the cores less one, which the simulation keeps)."),
    compile: bool = typer.Option(False, "--compile", help="Serve the policy through torch.compile (same actions, lower latency; the server compiles before the episode starts)."),
    grasp_hold: float = typer.Option(0.0, "--grasp-hold", help="Hold the waypoint head's grasp point once the TCP is within this many metres of it, until the gripper closes (0 = off; as geosem eval's)."),
    grasp_hold_from: float = typer.Option(0.0, "--grasp-hold-from", help="With --grasp-hold: hold the median of the head's points since the TCP came within this many metres of them (as geosem eval's)."),
) -> None:
    """Deploy a policy on the simulated robot and report its outcome, latency and loop jitter."""
    with user_errors():
        if policy is not None and policy != EXPERT:
            raise UserError(f"--policy must be 'expert', got {policy!r}")
        if (checkpoint is None) == (policy is None):
            raise UserError("give exactly one of CHECKPOINT or --policy expert")
        with as_user_error():
            check_task(task)
            check_scene(scene)
        if n_action_steps is not None and n_action_steps < 1:
            raise UserError(f"--n-action-steps must be >= 1, got {n_action_steps}")
        if threads is not None and threads < 1:
            raise UserError(f"--threads must be >= 1, got {threads}")
        if max_steps is not None and max_steps < 1:
            raise UserError(f"--max-steps must be >= 1, got {max_steps}")
        if grasp_hold < 0:
            raise UserError(f"--grasp-hold must be >= 0 m, got {grasp_hold}")
        if grasp_hold_from and not grasp_hold_from > grasp_hold > 0:
            raise UserError(f"--grasp-hold-from ({grasp_hold_from} m) must be beyond a --grasp-hold > 0 (got {grasp_hold} m)")
        if rrd is not None:
            check_output_file(rrd, "--rrd", suffix=".rrd")
        if resolution is not None:
            with as_user_error():
                check_resolution(resolution)
        episode = episode_seed(seed, 0, "eval")

        logger = None
        server = None
        unwritten = None  # a recording the disk had no room for: reported after the episode's report
        try:
            if policy == EXPERT:
                actor, label, res = EXPERT, EXPERT, resolution or DEFAULT_RESOLUTION
            else:
                from model.training.checkpoint import summary
                from model.training.device import check_device
                from model.policy.policy import WAMPolicy  # torch: only when a checkpoint is deployed

                with as_user_error():
                    check_device(device)
                    s = summary(checkpoint)  # refused here, before a server process starts
                    check_n_action_steps(n_action_steps, s.chunk_size)
                    check_grasp_hold(grasp_hold, s)
                if resolution is not None and resolution != s.resolution:
                    raise UserError(f"--resolution {resolution} differs from the checkpoint's {s.resolution}")

                policy_threads, sim_threads = split_cores(threads)
                limit_simulation_threads(sim_threads)
                server = PolicyServer(functools.partial(WAMPolicy, checkpoint, device=device, compile=compile,
                                                        grasp_hold=grasp_hold, grasp_hold_from=grasp_hold_from),
                                      threads=policy_threads, start_timeout_s=1800.0 if compile else 300.0)
                try:
                    with as_user_error():  # a bad checkpoint raises its own CheckpointError here
                        server.start()
                except PolicyServerError as e:
                    raise UserError(str(e)) from None
                actor, label, res = server.client(), checkpoint, s.resolution
                typer.echo(f"policy server at {server.address[0]}:{server.address[1]} ({actor.info.get('class')})")
            logger = DeployLogger(str(rrd) if rrd is not None else None, spawn=spawn)
            report = run_deploy(
                task, scene, episode, actor, n_action_steps,
                logger=logger, resolution=res, max_steps=max_steps, realtime=realtime, label=label,
            )
        finally:
            try:
                if logger is not None:
                    logger.close()
            except DiskFull as e:
                unwritten = e
            finally:
                if server is not None:
                    server.stop()
        typer.echo(report.format())
        if unwritten is not None:
            raise unwritten
        if rrd is not None:
            typer.echo(f"recording: {rrd}")


def register(app: typer.Typer) -> None:
    app.command("deploy-sim")(deploy_command)
