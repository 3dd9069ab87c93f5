"""The study's knobs: one dataclass, validated on construction, and the parsers of its flag texts.

The fields are the flags of `geosem study` (same names, same defaults), already parsed: tasks,
variants and seeds as tuples, the demo counts per task, the alternatives as (name, overrides).
`reproduce_command` writes them back as the command line that gives the same options.
"""

from __future__ import annotations

import shlex
import statistics
from dataclasses import dataclass
from pathlib import Path

from model.network.config import DENSE_GATES, GRAD_SURGERIES, STATE_INPUTS
from model.training.recipes import DEFAULT_RECIPE, RECIPES
from sim.tasks import TASKS as TASK_REGISTRY

STAGES = ("collect", "train", "eval", "probe", "report")  # in the order they run
TASKS = tuple(TASK_REGISTRY)  # every task of the suite
MODEL_VARIANTS = ("plain", "rgb", "geo", "sem", "geosem")  # the order of the report's columns
STUDY_VARIANTS = ("rgb", "geo", "sem", "geosem")  # the paper's ablation (Table 3)
# The default budget (sized to about 2 hours on 2 CPU cores on the paper's path; docs/study.md has
# the measured stages):
# 64 px demos and model input, 1000 WAM steps of 32 windows, 8 episodes per evaluation cell.
DEFAULT_OVERRIDES = ("image_size=64", "aux_size=[32,64]")
DEFAULT_DEMOS = 50
ALTERNATIVE_VARIANT = "geosem"  # the protocol's one alternative choice is tried on geosem

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_REPORT = REPO_ROOT / "docs" / "study.md"  # its figures go to docs/study/


@dataclass
class StudyOptions:
    """Everything that decides the study's commands and its report."""

    out: Path = Path("outputs/study")  # data, runs, eval, probe, stages.json
    results: Path = DEFAULT_REPORT  # the report; its figures go to the folder of the same stem beside it
    stage: str = "all"
    tasks: tuple[str, ...] = TASKS
    variants: tuple[str, ...] = STUDY_VARIANTS
    seeds: tuple[int, ...] = (0,)
    demos: dict[str, int] | None = None  # demos per task; None: DEFAULT_DEMOS for every task
    preset: str = "tiny"
    train_steps: int = 1000  # 0: the preset's
    batch_size: int = 32  # 0: the preset's
    resolution: int = 64  # camera resolution of the collected demos (px)
    overrides: tuple[str, ...] = DEFAULT_OVERRIDES  # `geosem train` KEY=VALUE, on top of the recipe
    recipe: str = DEFAULT_RECIPE  # `geosem train --recipe` of every new run
    lambda_geo: float | None = None
    lambda_sem: float | None = None
    dense_taps: str | None = None  # "I,J,..."
    dense_gate: str | None = None
    state_input: str | None = None
    grad_conflict_every: int = 50
    grad_surgery: str | None = None
    alternatives: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (name, overrides) of every --alternative
    eval_episodes: int = 8
    shifted_episodes: int | None = None  # episodes per b1, b2 and d cell; None: eval_episodes
    hours: float | None = None  # this sitting's limit; None: no limit
    workers: int = 2
    data_seed: int = 0
    eval_seed: int = 0

    def __post_init__(self):
        self.out, self.results = Path(self.out), Path(self.results)
        self.tasks, self.variants, self.seeds = tuple(self.tasks), tuple(self.variants), tuple(self.seeds)
        self.overrides = tuple(self.overrides)
        self.alternatives = tuple((name, tuple(sets)) for name, sets in self.alternatives)
        if self.stage not in ("all", *STAGES):
            raise ValueError(f"--stage {self.stage!r} is not a stage; expected all or one of {', '.join(STAGES)}")
        _check_names("--tasks", self.tasks, TASKS)
        _check_names("--variants", self.variants, MODEL_VARIANTS)
        if not self.seeds or len(set(self.seeds)) < len(self.seeds):
            raise ValueError(f"--seeds needs one or more different seeds, got {list(self.seeds)}")
        if self.demos is None:
            self.demos = dict.fromkeys(self.tasks, DEFAULT_DEMOS)
        if set(self.demos) != set(self.tasks) or not all(n >= 1 for n in self.demos.values()):
            raise ValueError(f"--demos needs a positive count for every task of {', '.join(self.tasks)}, "
                             f"got {self.demos}")
        self.demos = {t: self.demos[t] for t in self.tasks}
        if self.recipe not in RECIPES:
            raise ValueError(f"--recipe {self.recipe!r} is not a recipe; expected one of {', '.join(RECIPES)}")
        for flag, value, choices in (("--dense-gate", self.dense_gate, DENSE_GATES),
                                     ("--state-input", self.state_input, STATE_INPUTS),
                                     ("--grad-surgery", self.grad_surgery, GRAD_SURGERIES)):
            if value is not None and value not in choices:
                raise ValueError(f"{flag} {value!r} is not one of {', '.join(choices)}")
        for flag, value, least in (("--train-steps", self.train_steps, 0), ("--batch-size", self.batch_size, 0),
                                   ("--resolution", self.resolution, 1), ("--eval-episodes", self.eval_episodes, 1),
                                   ("--shifted-episodes", self.shifted_episodes, 1), ("--workers", self.workers, 1),
                                   ("--grad-conflict-every", self.grad_conflict_every, 0)):
            if value is not None and value < least:
                raise ValueError(f"{flag} must be at least {least}, got {value}")
        if self.hours is not None and not self.hours > 0:
            raise ValueError(f"--hours must be positive, got {self.hours}")
        names = [name for name, _ in self.alternatives]
        if len(set(names)) < len(names):
            raise ValueError(f"--alternative names must differ, got {', '.join(names)}")
        if self.alternatives and ALTERNATIVE_VARIANT not in self.variants:
            raise ValueError(f"--alternative is a variant of {ALTERNATIVE_VARIANT}, which --variants "
                             f"({','.join(self.variants)}) leaves out")

    @property
    def stages(self) -> tuple[str, ...]:
        """The stages this invocation runs, in order."""
        return STAGES if self.stage == "all" else (self.stage,)


def _check_names(flag: str, names: tuple[str, ...], known: tuple[str, ...]) -> None:
    unknown = [n for n in names if n not in known]
    if not names or unknown or len(set(names)) < len(names):
        raise ValueError(f"{flag} needs different names among {', '.join(known)}, got {','.join(names) or 'none'}")


def alt_label(name: str) -> str:
    """The arm an --alternative trains: geosem-NAME."""
    return f"{ALTERNATIVE_VARIANT}-{name}"


def arm_variant(arm: str) -> str:
    """The model variant an arm trains: its own name, or geosem for an --alternative."""
    return arm if arm in MODEL_VARIANTS else ALTERNATIVE_VARIANT


def split_list(text: str) -> tuple[str, ...]:
    """'a,b,,c' -> ('a', 'b', 'c')."""
    return tuple(x.strip() for x in text.split(",") if x.strip())


def parse_seeds(text: str) -> tuple[int, ...]:
    """'0,1' -> (0, 1)."""
    items = split_list(text)
    if not all(x.lstrip("-").isdigit() for x in items):
        raise ValueError(f"--seeds wants whole numbers, comma-separated, got {text!r}")
    return tuple(int(x) for x in items)


def parse_alternative(text: str) -> tuple[str, tuple[str, ...]]:
    """'gate-linear:dense.gate=linear,loss.geo=0.05' -> ('gate-linear', ('dense.gate=linear', 'loss.geo=0.05')).

    Commas split the overrides except inside brackets (dense.taps=[1,3] stays one)."""
    name, sep, rest = text.partition(":")
    if not sep or not name or not all(c.isalnum() or c in "-_." for c in name):
        raise ValueError(f"--alternative wants NAME:KEY=VALUE[,KEY=VALUE...] with a plain NAME, got {text!r}")
    sets, depth, cur = [], 0, ""
    for c in rest + ",":
        depth += (c == "[") - (c == "]")
        if c == "," and depth == 0:
            if cur.strip():
                sets.append(cur.strip())
            cur = ""
        else:
            cur += c
    if not sets or not all("=" in x for x in sets):
        raise ValueError(f"--alternative {name}: give its config overrides as KEY=VALUE, got {rest!r}")
    return name, tuple(sets)


def parse_demos(text: str, tasks: tuple[str, ...]) -> dict[str, int]:
    """'50' or '200,multi-pick=1000' -> the demo count of every task (a bare count is the default)."""
    default, counts = None, {}
    for item in split_list(str(text)):
        name, _, value = item.rpartition("=")
        if name and name not in tasks:
            raise ValueError(f"--demos names {name!r}, which is not one of the study's tasks ({', '.join(tasks)})")
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"--demos needs positive whole counts, got {item!r}")
        if name:
            counts[name] = int(value)
        else:
            default = int(value)
    missing = [t for t in tasks if t not in counts]
    if missing and default is None:
        raise ValueError(f"--demos gives no count for {', '.join(missing)}; add a bare default count")
    return {t: counts.get(t, default) for t in tasks}


def demos_text(demos: dict[str, int]) -> str:
    """The --demos value that gives these counts: the most common count bare, the others by task."""
    default = statistics.mode(demos.values())
    return ",".join([str(default)] + [f"{t}={n}" for t, n in demos.items() if n != default])


def reproduce_command(o: StudyOptions) -> str:
    """The command line that reproduces these options (the stage, the report path and --hours
    aside: they change where and how long, not what)."""
    parts = ["geosem study", f"--out {o.out}", f"--tasks {','.join(o.tasks)}", f"--variants {','.join(o.variants)}",
             f"--seeds {','.join(map(str, o.seeds))}", f"--demos {demos_text(o.demos)}", f"--resolution {o.resolution}",
             f"--preset {o.preset}", f"--recipe {o.recipe}"]
    if o.train_steps:
        parts.append(f"--train-steps {o.train_steps}")
    if o.batch_size:
        parts.append(f"--batch-size {o.batch_size}")
    parts += [f"--set {shlex.quote(x)}" for x in o.overrides]
    for flag, value in (("--lambda-geo", o.lambda_geo), ("--lambda-sem", o.lambda_sem), ("--dense-taps", o.dense_taps),
                        ("--dense-gate", o.dense_gate), ("--state-input", o.state_input)):
        if value is not None:
            parts.append(f"{flag} {value}")
    parts.append(f"--grad-conflict-every {o.grad_conflict_every}")
    if o.grad_surgery is not None:
        parts.append(f"--grad-surgery {o.grad_surgery}")
    parts += [f"--alternative {shlex.quote(name + ':' + ','.join(sets))}" for name, sets in o.alternatives]
    parts.append(f"--eval-episodes {o.eval_episodes}")
    if o.shifted_episodes is not None:
        parts.append(f"--shifted-episodes {o.shifted_episodes}")
    parts += [f"--data-seed {o.data_seed}", f"--eval-seed {o.eval_seed}"]
    return " ".join(parts)
