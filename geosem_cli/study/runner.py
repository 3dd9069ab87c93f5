"""The study's stages, each a few `geosem` commands run in subprocesses, resumable and timed.

Every stage is skipped when its output is complete and resumed when it is not. Each command and
its wall time go to OUT/stages.json (summed over reruns and sittings), so the report lists exactly
the commands that produced its numbers. Under --hours a sitting ends at the time limit (a training
run at a step with a checkpoint, an evaluation with its finished episodes) and `run_study` returns
PART_OVER_EXIT; the same command continues.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from geosem_cli.study.layout import StudyFolder
from geosem_common.outputs import write_atomic
from geosem_cli.study.options import StudyOptions, alt_label, arm_variant

PART_OVER_EXIT = 75  # EX_TEMPFAIL: not done yet, try again


class PartOver(Exception):
    """This sitting's --hours are spent; the same command continues the study where it stopped."""


def geosem_exe() -> list[str]:
    """The `geosem` of this interpreter's environment."""
    exe = Path(sys.executable).with_name("geosem")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "geosem_cli.main"]


class Study(StudyFolder):
    """The stages that fill the study folder, each command timed and recorded."""

    def __init__(self, options: StudyOptions):
        super().__init__(options)
        self.t_start = time.time()  # this sitting's start, for --hours

    # -- bookkeeping ---------------------------------------------------------------------------
    def time_left(self) -> float | None:
        """Seconds left of this sitting's --hours (None: no limit)."""
        hours = self.options.hours
        return None if hours is None else self.t_start + 3600.0 * hours - time.time()

    def run(self, stage: str, cmd: list[str]) -> None:
        """Run one command of a stage, record it and its wall time (summed over reruns and sittings).

        Under --hours a training run is told the time left (`--for-minutes`: it stops at a step
        with a checkpoint) and any other command is stopped with SIGTERM when the time is up (an
        evaluation keeps its finished episodes); then PartOver ends the sitting."""
        line = " ".join(shlex.quote(c) for c in ["geosem", *cmd])
        left = self.time_left()
        if left is not None and left <= 0:
            raise PartOver
        print(f"\n$ {line}", flush=True)
        full = [*geosem_exe(), *cmd]
        if left is not None and cmd[0] == "train":
            full += ["--for-minutes", f"{math.ceil(left / 60 * 1000) / 1000:.3f}"]  # it stops at the first step after
        t0, stopped = time.time(), False
        proc = subprocess.Popen(full, env=os.environ | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        try:
            rc = proc.wait(timeout=None if left is None or cmd[0] == "train" else left)
        except subprocess.TimeoutExpired:
            proc.terminate()  # geosem takes SIGTERM as Ctrl-C: it stops and keeps what it finished
            rc, stopped = proc.wait(), True
        except KeyboardInterrupt:
            proc.wait()  # the child got the terminal's Ctrl-C too
            raise
        self._record(stage, line, time.time() - t0)
        if stopped:
            raise PartOver
        if rc != 0:
            raise subprocess.CalledProcessError(rc, line)
        if left is not None and self.time_left() <= 0:
            raise PartOver

    def _record(self, stage: str, line: str, wall_s: float) -> None:
        entry = self.stages.setdefault(stage, {"wall_s": 0.0, "commands": []})
        entry["wall_s"] += wall_s
        if line not in entry["commands"]:
            entry["commands"].append(line)
        write_atomic(self.stages_file, json.dumps(self.stages, indent=2))

    # -- stages --------------------------------------------------------------------------------
    def collect(self) -> None:
        o = self.options
        for task in o.tasks:
            path = self.data(task)
            if path.exists():  # collect writes to a temporary file and renames when complete
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            self.run("collect", ["collect", task, "--episodes", str(o.demos[task]), "--workers", str(o.workers),
                                 "--seed", str(o.data_seed), "--resolution", str(o.resolution), "--out", str(path)])

    def train(self) -> None:
        for arm, seed, run in self.runs():  # every seed of the first variant comes first
            if (run / "export" / "config.json").exists():
                continue
            self.run("train", self.train_command(arm, seed, run))

    def train_command(self, arm: str, seed: int, run: Path) -> list[str]:
        """The `geosem train` command of one run: a resume when it has a checkpoint (its config is
        in the run folder), else a fresh run of the recipe with the study's knobs on top."""
        o = self.options
        data = [str(self.data(t)) for t in o.tasks]
        if (run / "checkpoints" / "last").exists():
            return ["train", *data, "--out", str(run), "--resume", "--no-progress"]
        variant = arm_variant(arm)
        cmd = ["train", *data, "--variant", variant, "--preset", o.preset, "--recipe", o.recipe, "--seed", str(seed),
               "--out", str(run), "--no-progress", "--overwrite"]
        if run != self.stage1(seed):
            cmd += ["--autoencoder", str(self.stage1(seed))]
        if o.train_steps:  # 0 keeps the preset's
            cmd += ["--steps", str(o.train_steps)]
        if o.batch_size:
            cmd += ["--batch-size", str(o.batch_size)]
        cmd += [*o.overrides, *model_choices(o, variant), *training_choices(o, variant)]
        alternatives = {alt_label(name): list(sets) for name, sets in o.alternatives}
        return cmd + alternatives.get(arm, [])  # last, so they win over the study's own choices

    def evaluate(self) -> None:
        o = self.options
        runs = [str(r) for _, _, r in self.runs()]
        for scenes, episodes, out in self.eval_groups():
            self.run("eval", ["eval", *runs, "--task", ",".join(o.tasks), "--scene", ",".join(scenes),
                              "--episodes", str(episodes), "--workers", str(o.workers), "--threads", "1",
                              "--seed", str(o.eval_seed), "--out", str(out), "--no-progress"])

    def probe(self) -> None:
        runs = [str(r) for _, _, r in self.runs()]
        self.run("probe", ["probe", *runs, "--data", str(self.data(self.options.tasks[0])),
                           "--out", str(self.out / "probe"), "--seed", "0", "--no-progress"])

    def report(self) -> None:
        from geosem_cli.study.report import render_report

        text = render_report(self)
        path = self.options.results
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")

    def run_stage(self, stage: str) -> None:
        {"collect": self.collect, "train": self.train, "eval": self.evaluate, "probe": self.probe,
         "report": self.report}[stage]()


def model_choices(o: StudyOptions, variant: str) -> list[str]:
    """The config overrides of the study's model-choice flags for one variant: a lambda reaches
    only the variants with that head (rgb and plain keep zero), the dense-head choices only the
    variants with a dense head."""
    out = []
    geo, sem = variant in ("geo", "geosem"), variant in ("sem", "geosem")
    if o.lambda_geo is not None and geo:
        out.append(f"loss.geo={o.lambda_geo}")
    if o.lambda_sem is not None and sem:
        out.append(f"loss.sem={o.lambda_sem}")
    if geo or sem:
        if o.dense_taps is not None:
            out.append(f"dense.taps=[{o.dense_taps}]")
        if o.dense_gate is not None:
            out.append(f"dense.gate={o.dense_gate}")
    if o.state_input is not None:
        out.append(f"state_input={o.state_input}")
    return out


def training_choices(o: StudyOptions, variant: str) -> list[str]:
    """The config overrides of the study's training flags for one variant: the gradient-conflict
    measurement for every variant (plain, with one objective, logs that it has nothing to compare),
    the surgery for every variant with two or more objectives (plain's would be refused)."""
    out = [f"grad_conflict_every={o.grad_conflict_every}"]
    if o.grad_surgery is not None and variant != "plain":
        out.append(f"grad_surgery={o.grad_surgery}")
    return out


def run_study(options: StudyOptions) -> int:
    """Run the options' stages; 0 when they are done, PART_OVER_EXIT when --hours ran out first.
    A failed command raises subprocess.CalledProcessError."""
    study = Study(options)
    try:
        for stage in options.stages:
            study.run_stage(stage)
    except PartOver:
        print(f"this sitting's --hours {options.hours} are spent; run the same command again to continue", flush=True)
        return PART_OVER_EXIT
    return 0
