"""`geosem study`: parse the flags into StudyOptions, run the stages, exit 75 while not done.

    geosem study                                  # every stage, then docs/study.md (~2 h)
    geosem study --stage eval                     # one stage (collect, train, eval, probe, report)
    geosem study --seeds 0,1 --eval-episodes 50   # the full protocol (much longer)
    geosem study --recipe pathway --train-steps 4000 --batch-size 64   # on the policies that succeed
    geosem study --recipe paper                   # the frame enters as the frozen latent only (the paper)
    geosem study ... --hours 2                    # one sitting of at most 2 h; the same command continues
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Literal

import typer

from geosem_cli.errors import UserError, user_errors
from geosem_cli.paths import check_output_dir
from geosem_cli.study.options import (ALTERNATIVE_VARIANT, DEFAULT_OVERRIDES, MODEL_VARIANTS, STAGES, STUDY_VARIANTS,
                                      TASKS, StudyOptions, parse_alternative, parse_demos, parse_seeds, split_list)
# plain tuples and dicts (no torch), so that `--help` stays fast
from model.network.config import DENSE_GATES, GRAD_SURGERIES, STATE_INPUTS
from model.training.recipes import DEFAULT_RECIPE, RECIPES

StageName = Literal[("all", *STAGES)]
RecipeName = Literal[tuple(RECIPES)]
DenseGate = Literal[tuple(DENSE_GATES)]
StateInput = Literal[tuple(STATE_INPUTS)]
SurgeryName = Literal[tuple(GRAD_SURGERIES)]

_HELP = """Run the paper's ablation and analysis at small scale, end to end and resumable.

The defaults are the budget that fits a 2-core machine: rgb, geo, sem and geosem, one seed, 50
demos per task at 64 px, 1000 WAM steps of 32 windows, 8 episodes per evaluation cell; the
objectives' gradient conflict is measured every 50 steps (`geosem inspect RUN` plots it), and
`--grad-surgery pcgrad` trains every variant with PCGrad.

Stages, each skipped when its output is complete and resumed when it is not:
collect (base-scene demos of every task); train (every variant on identical data, preset, steps
and seeds, one stage-1 autoencoder per seed, trained by the first variant's run and reused by the
rest); eval (every checkpoint on every task x {base, b1, b2, d}, identical episodes); probe (depth
probe and token clustering of every checkpoint on identical samples); report (the markdown
report from the stages' own outputs: tables A-E, commands, wall times).

Every stage runs the `geosem` command line, so the commands written into the report are exactly
the ones that produced its numbers. Wall times per stage go to OUT/stages.json, summed over
sittings. Exit code 75: --hours ran out first; the same command continues.
"""
HELP = "\n\n".join(" ".join(paragraph.split()) for paragraph in _HELP.split("\n\n"))  # one line each: rich wraps


def study_command(
    out: Path = typer.Option(Path("outputs/study"), "--out",
                             help="Study folder (data, runs, eval, probe, stages.json)."),
    results: Path = typer.Option(None, "--results", show_default=False,
                                 help="Where the report goes (default: docs/study.md of the repository; "
                                      "its figures go to docs/study/)."),
    stage: StageName = typer.Option("all", "--stage", help="Run every stage, or only this one."),
    tasks: str = typer.Option(",".join(TASKS), "--tasks", help="Tasks, comma-separated."),
    variants: str = typer.Option(",".join(STUDY_VARIANTS), "--variants",
                                 help=f"Model variants, comma-separated (any of {', '.join(MODEL_VARIANTS)})."),
    seeds: str = typer.Option("0", "--seeds", help="Training seeds, comma-separated."),
    demos: str = typer.Option("50", "--demos", metavar="N[,TASK=N...]",
                              help="Demos collected per task: one count, or per task (e.g. 200,multi-pick=1000: "
                                   "1000 for multi-pick, 200 for the others)."),
    preset: str = typer.Option("tiny", "--preset", help="Model size preset of every run."),
    train_steps: int = typer.Option(1000, "--train-steps", help="WAM steps (0: the recipe's or the preset's)."),
    batch_size: int = typer.Option(32, "--batch-size", help="WAM batch size (0: the recipe's or the preset's)."),
    resolution: int = typer.Option(64, "--resolution", help="Camera resolution of the collected demos (px)."),
    overrides: list[str] = typer.Option(None, "--set", metavar="KEY=VALUE", show_default=False,
                                        help="Model config override passed to `geosem train` on top of the recipe "
                                             f"(repeatable; replaces the default {' '.join(DEFAULT_OVERRIDES)})."),
    recipe: RecipeName = typer.Option(DEFAULT_RECIPE, "--recipe",
                                      help="Training recipe of every new run, passed to `geosem train --recipe`; the "
                                           "study's steps, batch size and --set go on top. "
                                           + "; ".join(f"{r.name}: {r.summary}" for r in RECIPES.values()) + "."),
    lambda_geo: float = typer.Option(None, "--lambda-geo", help="Depth-loss weight of geo and geosem."),
    lambda_sem: float = typer.Option(None, "--lambda-sem", help="Segmentation-loss weight of sem and geosem."),
    dense_taps: str = typer.Option(None, "--dense-taps", metavar="I,J,...",
                                   help="Blocks the dense heads read (0-based, comma-separated; "
                                        "default: evenly spaced)."),
    dense_gate: DenseGate = typer.Option(None, "--dense-gate",
                                         help="Noise gate on the dense losses (none, linear: weight 1 - s, "
                                              "threshold)."),
    state_input: StateInput = typer.Option(None, "--state-input",
                                           help="How the proprio state enters (context: appended to the "
                                                "instruction; token)."),
    grad_conflict_every: int = typer.Option(50, "--grad-conflict-every", metavar="N",
                                            help="Every N WAM steps, log the objectives' gradient norms and "
                                                 "cosines (0: off)."),
    grad_surgery: SurgeryName = typer.Option(None, "--grad-surgery",
                                             help="How the objectives' gradients combine in every variant with two or "
                                                  "more (default: none)."),
    alternatives: list[str] = typer.Option(None, "--alternative", metavar="NAME:KEY=VALUE,...", show_default=False,
                                           help=f"Also train {ALTERNATIVE_VARIANT} with these config overrides at the "
                                                f"first seed, as the arm {ALTERNATIVE_VARIANT}-NAME (reported beside "
                                                "the default; repeatable), e.g. gate-linear:dense.gate=linear."),
    eval_episodes: int = typer.Option(8, "--eval-episodes", help="Episodes per evaluation cell."),
    shifted_episodes: int = typer.Option(None, "--shifted-episodes", metavar="N",
                                         help="Episodes per b1, b2 and d cell (default: --eval-episodes)."),
    hours: float = typer.Option(None, "--hours", metavar="H",
                                help="End this sitting after H hours: a training run stops at a step with a "
                                     "checkpoint, an evaluation keeps its finished episodes; the same command "
                                     "continues (exit code 75 until done)."),
    workers: int = typer.Option(2, "--workers", help="Worker processes of collection and evaluation."),
    data_seed: int = typer.Option(0, "--data-seed", help="Seed of the demo collection."),
    eval_seed: int = typer.Option(0, "--eval-seed", help="Seed of the evaluation episodes."),
) -> None:
    with user_errors():
        check_output_dir(out, "--out")
        try:
            task_names = split_list(tasks)
            options = StudyOptions(
                out=out, stage=stage, tasks=task_names, variants=split_list(variants), seeds=parse_seeds(seeds),
                demos=parse_demos(demos, task_names), preset=preset, train_steps=train_steps, batch_size=batch_size,
                resolution=resolution, overrides=tuple(overrides or DEFAULT_OVERRIDES), recipe=recipe,
                lambda_geo=lambda_geo, lambda_sem=lambda_sem, dense_taps=dense_taps, dense_gate=dense_gate,
                state_input=state_input, grad_conflict_every=grad_conflict_every, grad_surgery=grad_surgery,
                alternatives=tuple(parse_alternative(x) for x in alternatives or ()), eval_episodes=eval_episodes,
                shifted_episodes=shifted_episodes, hours=hours, workers=workers, data_seed=data_seed,
                eval_seed=eval_seed, **({} if results is None else {"results": results}))
        except ValueError as e:
            raise UserError(str(e)) from None
    from geosem_cli.study.runner import run_study

    # Outside user_errors, whose SIGTERM handler would leave the study waiting on a `geosem` child
    # that never got the signal; a Ctrl-C reaches both, and the child stops on its own.
    try:
        code = run_study(options)
    except subprocess.CalledProcessError as e:
        typer.echo(f"error: the study stopped: `{e.cmd}` exited with code {e.returncode} (its output is above)",
                   err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None
    raise typer.Exit(code)


def register(app: typer.Typer) -> None:
    app.command("study", help=HELP)(study_command)
