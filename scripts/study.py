"""The study: the paper's ablation and analysis at small scale, end to end and resumable.

    python scripts/study.py                                  # every stage, then docs/results.md (~2 h)
    python scripts/study.py --stage eval                     # one stage (collect, train, eval, probe, report)
    python scripts/study.py --seeds 0,1 --eval-episodes 50   # the issue's full protocol (much longer)
    python scripts/study.py --recipe pathway --train-steps 4000 --batch-size 64   # on the policies that succeed
    python scripts/study.py ... --hours 2                    # one sitting of at most 2 h; the same command continues

The defaults are the budget that fits this 2-core machine: rgb, geo, sem and geosem, one seed,
50 demos per task at 64 px, 1000 WAM steps of 32 windows, 8 episodes per evaluation cell; the
objectives' gradient conflict is measured every 50 steps (`geosem inspect RUN` plots it), and
`--grad-surgery pcgrad` trains every variant with PCGrad.

Stages, each skipped when its output is complete and resumed when it is not:
1. collect: base-scene demos of easy-pick, multi-pick, multi-goal and pick-pour;
2. train:   rgb, geo, sem, geosem (and plain if asked) on identical data, preset, steps and seeds,
           one stage-1 autoencoder per seed (trained by the first variant's run, reused by the rest);
3. eval:    every checkpoint on every task x {base, b1, b2, d}, identical episodes;
4. probe:   depth probe and token clustering of every checkpoint on identical samples;
5. report:  docs/results.md from the stages' own outputs (tables A-D, commands, wall times).

Every stage runs the `geosem` command line, so the commands written into the report are exactly
the ones that produced its numbers. Wall times per stage go to OUT/stages.json, summed over
sittings.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.evaluation.stats import wilson_interval as wilson  # noqa: E402  the same interval as the eval table
from model.network.config import DENSE_GATES, GRAD_SURGERIES, STATE_INPUTS  # noqa: E402  the choices the study flags offer
from sim.tasks import SCENES  # noqa: E402  every scene is evaluated

TASKS = ("easy-pick", "multi-pick", "multi-goal", "pick-pour")
MODEL_VARIANTS = ("plain", "rgb", "geo", "sem", "geosem")
STUDY_VARIANTS = ("rgb", "geo", "sem", "geosem")  # the paper's ablation (Table 3)
# The default budget (about 2 hours on 2 CPU cores; see docs/results.md for the measured stages):
# 64 px demos and model input, 1000 WAM steps of 32 windows, 8 episodes per evaluation cell.
DEFAULT_OVERRIDES = ("image_size=64", "aux_size=[32,64]")
# --recipe pathway (ours): the pixel pathway supervised by the demos' grasp and place points, the
# chunk as offsets from them, the pathway conditioned on the instruction and trained at its own lr,
# a quarter of each batch's futures (docs/first-runs.md; the configuration of the policies that
# succeed), the same for every variant and added to the overrides.
PATHWAY_RECIPE = ("pixel_widths=[32,64,64]", "pixel_shift=2", "pixel_waypoints=1", "pixel_detach=true",
                  "pixel_waypoint_input=true", "pixel_relative=true", "pixel_film=true", "loss.future_fraction=0.25",
                  "train.pathway_lr=2e-3")


class PartOver(Exception):
    """This sitting's --hours are spent; the same command continues the study where it stopped."""


PART_OVER_EXIT = 75  # EX_TEMPFAIL: not done yet, try again


def geosem_exe() -> list[str]:
    exe = Path(sys.executable).with_name("geosem")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "geosem_cli.main"]


class Study:
    def __init__(self, args):
        self.a = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.stages_file = self.out / "stages.json"
        self.stages = json.loads(self.stages_file.read_text()) if self.stages_file.exists() else {}
        self.t_start = time.time()

    # -- bookkeeping ---------------------------------------------------------------------------
    def time_left(self) -> float | None:
        """Seconds left of this sitting's --hours (None: no limit)."""
        return None if self.a.hours is None else self.t_start + 3600.0 * self.a.hours - time.time()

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
        proc = subprocess.Popen(full, cwd=ROOT, env=os.environ | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        try:
            rc = proc.wait(timeout=None if left is None or cmd[0] == "train" else left)
        except subprocess.TimeoutExpired:
            proc.terminate()  # geosem takes SIGTERM as Ctrl-C: it stops and keeps what it finished
            rc, stopped = proc.wait(), True
        except KeyboardInterrupt:
            proc.wait()  # the child got the terminal's Ctrl-C too
            raise
        entry = self.stages.setdefault(stage, {"wall_s": 0.0, "commands": []})
        entry["wall_s"] += time.time() - t0
        if line not in entry["commands"]:
            entry["commands"].append(line)
        tmp = self.stages_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.stages, indent=2))
        tmp.replace(self.stages_file)
        if stopped:
            raise PartOver
        if rc != 0:
            raise subprocess.CalledProcessError(rc, full)
        if left is not None and self.time_left() <= 0:
            raise PartOver

    def data(self, task: str) -> Path:
        return self.out / "data" / f"{task}.hdf5"

    def arms(self) -> list[str]:
        """What the report compares: every variant, then every --alternative (a geosem variant)."""
        return [*self.a.variants, *(alt_label(name) for name, _ in self.a.alternatives)]

    def runs(self) -> list[tuple[str, int, Path]]:
        """(arm, seed, run folder) of every training run: every variant at every seed, then every
        --alternative at the first seed."""
        runs = [(v, s, self.run_dir(v, s)) for v in self.a.variants for s in self.a.seeds]
        seed = self.a.seeds[0]
        return runs + [(alt_label(name), seed, self.run_dir(alt_label(name), seed)) for name, _ in self.a.alternatives]

    def run_dir(self, arm: str, seed: int) -> Path:
        return self.out / "runs" / f"{arm}-s{seed}"

    # -- stages --------------------------------------------------------------------------------
    def collect(self):
        for task in self.a.tasks:
            path = self.data(task)
            if path.exists():  # collect writes to a temporary file and renames when complete
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            self.run("collect", ["collect", task, "--episodes", str(self.a.demos[task]), "--workers", str(self.a.workers),
                                 "--seed", str(self.a.data_seed), "--resolution", str(self.a.resolution),
                                 "--out", str(path)])

    def stage1(self, seed: int) -> Path:
        """The run that trains the stage-1 autoencoder of a seed: the first variant's. Every other
        variant of that seed reuses it (`geosem train --autoencoder`), as the paper's variants share
        one frozen VAE, so their differences are the WAM stage's alone."""
        return self.run_dir(self.a.variants[0], seed)

    def train(self):
        data = [str(self.data(t)) for t in self.a.tasks]
        alternatives = {alt_label(name): list(sets) for name, sets in self.a.alternatives}
        for arm, seed, run in self.runs():  # every seed of the first variant comes first
            variant = arm_variant(arm)
            if (run / "export" / "config.json").exists():
                continue
            if (run / "checkpoints" / "last").exists():
                cmd = ["train", *data, "--out", str(run), "--resume", "--no-progress"]
            else:
                cmd = ["train", *data, "--variant", variant, "--preset", self.a.preset, "--seed", str(seed),
                       "--out", str(run), "--no-progress", "--overwrite"]
                if run != self.stage1(seed):
                    cmd += ["--autoencoder", str(self.stage1(seed))]
                if self.a.train_steps:  # 0 keeps the preset's
                    cmd += ["--steps", str(self.a.train_steps)]
                if self.a.batch_size:
                    cmd += ["--batch-size", str(self.a.batch_size)]
                cmd += self.a.overrides + model_choices(self.a, variant) + training_choices(self.a, variant)
                cmd += alternatives.get(arm, [])  # last, so they win over the study's own choices
            self.run("train", cmd)

    def eval_groups(self) -> list[tuple[tuple[str, ...], int, Path]]:
        """(scenes, episodes per cell, output folder) of every evaluation call: one for all scenes,
        or, with --shifted-episodes, the base scenes and the shifted ones (b1, b2, d) apart."""
        shifted = self.a.shifted_episodes
        if shifted is None or shifted == self.a.eval_episodes:
            return [(SCENES, self.a.eval_episodes, self.out / "eval")]
        return [(("base",), self.a.eval_episodes, self.out / "eval"),
                (tuple(s for s in SCENES if s != "base"), shifted, self.out / "eval-shifted")]

    def evaluate(self):
        runs = [str(r) for _, _, r in self.runs()]
        for scenes, episodes, out in self.eval_groups():
            self.run("eval", ["eval", *runs, "--task", ",".join(self.a.tasks), "--scene", ",".join(scenes),
                              "--episodes", str(episodes), "--workers", str(self.a.workers), "--threads", "1",
                              "--seed", str(self.a.eval_seed), "--out", str(out), "--no-progress"])

    def records(self) -> list[dict]:
        """Every evaluated episode of every evaluation call (eval_info.json's records, version 1)."""
        files = [out / "eval_info.json" for _, _, out in self.eval_groups()]
        return [r for f in files if f.exists() for r in json.loads(f.read_text())["episodes"]]

    def probe(self):
        runs = [str(r) for _, _, r in self.runs()]
        self.run("probe", ["probe", *runs, "--data", str(self.data(self.a.tasks[0])), "--out", str(self.out / "probe"),
                           "--seed", "0", "--no-progress"])

    def report(self):
        text = render_report(self)
        path = Path(self.a.results)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")


def model_choices(a: argparse.Namespace, variant: str) -> list[str]:
    """The config overrides of the study's model-choice flags for one variant: a lambda reaches
    only the variants with that head (rgb and plain keep zero), the dense-head choices only the
    variants with a dense head."""
    out = []
    geo, sem = variant in ("geo", "geosem"), variant in ("sem", "geosem")
    if a.lambda_geo is not None and geo:
        out.append(f"loss.geo={a.lambda_geo}")
    if a.lambda_sem is not None and sem:
        out.append(f"loss.sem={a.lambda_sem}")
    if geo or sem:
        if a.dense_taps is not None:
            out.append(f"dense.taps=[{a.dense_taps}]")
        if a.dense_gate is not None:
            out.append(f"dense.gate={a.dense_gate}")
    if a.state_input is not None:
        out.append(f"state_input={a.state_input}")
    return out


# -- statistics -------------------------------------------------------------------------------

def training_choices(a: argparse.Namespace, variant: str) -> list[str]:
    """The config overrides of the study's training flags for one variant: the gradient-conflict
    measurement for every variant (plain, with one objective, logs that it has nothing to compare),
    the surgery for every variant with two or more objectives (plain's would be refused)."""
    out = [f"grad_conflict_every={a.grad_conflict_every}"]
    if a.grad_surgery is not None and variant != "plain":
        out.append(f"grad_surgery={a.grad_surgery}")
    return out


def newcombe_diff(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """p2 - p1 and its 95% interval by Newcombe's hybrid score method (from the Wilson intervals)."""
    p1, p2 = k1 / max(n1, 1), k2 / max(n2, 1)
    l1, u1 = wilson(k1, n1)
    l2, u2 = wilson(k2, n2)
    d = p2 - p1
    lo = d - math.sqrt((p2 - l2) ** 2 + (u1 - p1) ** 2)
    hi = d + math.sqrt((u2 - p2) ** 2 + (p1 - l1) ** 2)
    return d, lo, hi


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


# -- report -----------------------------------------------------------------------------------

PAPER_DIRECTION = {  # what the paper reports for each variant against rgb (Tables 3-4, Figure 3)
    "success": "geo and sem each above rgb, geosem highest",
    "depth": "geometry supervision (geo, geosem) gives a better frozen-backbone depth probe",
    "cluster": "semantic supervision (sem, geosem) gives clearer class clusters",
}


def _episodes_by_run(study: Study, records: list[dict]) -> dict[tuple[str, int], list[dict]]:
    """The episodes of every study run, keyed (variant, seed); a policy label names its run by
    path or folder name. Episodes of other policies are left out."""
    runs = {}
    for variant, seed, run in study.runs():
        runs[run.name] = runs[str(run)] = (variant, seed)
    by = {}
    for r in records:
        key = runs.get(r["policy"]) or runs.get(Path(r["policy"]).name)
        if key is not None:
            by.setdefault(key, []).append(r)
    return by


def _episodes_by_variant(study: Study, records: list[dict]) -> dict[str, list[dict]]:
    """Pool the episodes of every seed of a model variant."""
    by = {}
    for (variant, _), recs in _episodes_by_run(study, records).items():
        by.setdefault(variant, []).extend(recs)
    return by


def _success(recs: list[dict]) -> tuple[int, int]:
    return sum(bool(r["success"]) for r in recs), len(recs)


def _median(xs: list[float]) -> float | None:
    return statistics.median_high(xs) if xs else None


def _data_counts(path: Path) -> tuple[int, int] | None:
    """(episodes, control steps) of a collected dataset, None when it is missing."""
    if not path.exists():
        return None
    from geosem_common.schema import validate

    info = validate(path)
    return len(info.episodes), sum(info.lengths)


def _train_cost(run: Path) -> dict:
    """Median WAM samples/s and step time, and the run's wall time (summed over its sittings: each
    ends with a summary record), from its metrics.jsonl."""
    rates, wall, batch = [], None, None
    cfg = run / "config.json"
    if cfg.exists():
        batch = json.loads(cfg.read_text())["train"]["batch_size"]
    mfile = run / "metrics.jsonl"
    if mfile.exists():
        for line in mfile.read_text().splitlines():
            rec = json.loads(line)
            if rec.get("stage") == "wam" and "samples_per_s" in rec:
                rates.append(rec["samples_per_s"])
            if rec.get("stage") == "summary" and rec.get("wall_s") is not None:
                wall = (wall or 0.0) + rec["wall_s"]
    rate = _median(rates)
    step_ms = 1000.0 * batch / rate if rate and batch else None
    return {"samples_per_s": rate, "step_ms": step_ms, "wall_s": wall}


def _verdict(d: float, lo: float, hi: float, ref: str = "rgb") -> str:
    if lo > 0:
        return f"higher than {ref} (interval excludes 0)"
    if hi < 0:
        return f"lower than {ref} (interval excludes 0)"
    return f"not distinguishable from {ref} (interval contains 0)"


def _success_figure(study: Study, by_variant: dict[str, list[dict]], path: Path) -> bool:
    """Bar chart of success per task (base scenes) and on the perturbed scenes, with Wilson intervals."""
    variants = [v for v in study.arms() if v in by_variant]
    if not variants:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [(t, lambda r, t=t: r["task"] == t and r["variant"] == "base") for t in study.a.tasks]
    groups.append(("b1/b2/d (all tasks)", lambda r: r["variant"] != "base"))
    fig, ax = plt.subplots(figsize=(1.6 * len(groups) + 2, 3.2))
    width = 0.8 / len(variants)
    for j, v in enumerate(variants):
        ps, errs = [], [[], []]
        for _, keep in groups:
            k, n = _success([r for r in by_variant[v] if keep(r)])
            p = k / n if n else 0.0
            lo, hi = wilson(k, n) if n else (0.0, 0.0)
            ps.append(100 * p)
            errs[0].append(100 * max(0.0, p - lo))  # the Wilson bounds can miss p by rounding at k = 0 or n
            errs[1].append(100 * max(0.0, hi - p))
        xs = [i + (j - (len(variants) - 1) / 2) * width for i in range(len(groups))]
        ax.bar(xs, ps, width, yerr=errs, capsize=2, label=v)
    ax.set_xticks(range(len(groups)), [g for g, _ in groups], fontsize=8)
    ax.set_ylabel("success % (95% Wilson CI)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=len(variants))
    ax.set_title("closed-loop success per task", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _probe_rows(rep: dict) -> dict[str, dict]:
    """Variant name -> the figure layer's metrics of its first checkpoint (the layer Figure 3 shows)."""
    out = {}
    for ck in rep["checkpoints"]:
        layer = str(ck.get("figure_layer", next(iter(ck["layers"]))))
        e = ck["layers"].get(layer) or next(iter(ck["layers"].values()))
        out.setdefault(Path(ck["name"]).name, {"layer": layer, **e})
    return out


PROBE_METRICS = (("AbsRel", "depth", "abs_rel"), ("d<1.25", "depth", "delta1"),
                 ("kNN bal. acc", "cluster", "knn_bal_acc"), ("silhouette", "cluster", "silhouette"))


def probe_means(study: Study, rows: dict[str, dict]) -> dict[str, dict[str, tuple[float, float, int]]]:
    """arm -> metric -> (mean, sample sd (0 for one), seeds) over the arm's probed checkpoints, at the figure layer."""
    out = {}
    for arm in study.arms():
        got = [rows[run.name] for a_, _, run in study.runs() if a_ == arm and run.name in rows]
        for _, part, key in PROBE_METRICS:
            xs = [r[part][key] for r in got if r.get(part, {}).get(key) is not None]
            if xs:
                sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
                out.setdefault(arm, {})[key] = (statistics.mean(xs), sd, len(xs))
    return out


def probe_seed_table(study: Study, rows: dict[str, dict]) -> list[str]:
    """Every arm's probe metrics at the figure layer: mean and spread (sample sd) over its seeds."""
    means = probe_means(study, rows)
    lines = []
    for arm, m in means.items():
        cells = ["-" if key not in m else f"{m[key][0]:.3f}" + (f" +- {m[key][1]:.3f}" if m[key][2] > 1 else " (one seed)")
                 for _, _, key in PROBE_METRICS]
        lines.append(f"| {arm} | {max(x[2] for x in m.values())} | " + " | ".join(cells) + " |")
    if not lines:
        return []
    head = ["Over training seeds (the figure layer; mean +- sample sd):", "",
            "| arm | seeds | " + " | ".join(m[0] for m in PROBE_METRICS) + " |", "|---" * (len(PROBE_METRICS) + 2) + "|"]
    return head + lines + [""]


def render_report(study: Study) -> str:
    a = study.a
    results = Path(a.results)
    fig_dir = results.parent / "results"
    rel = lambda p: os.path.relpath(p, results.parent)  # noqa: E731
    lines = ["# Results: GeoSem-WAM ablation and analysis at small scale", "",
             "Generated by `scripts/study.py` from its own outputs; rerun it to refresh. Every number below "
             "comes from the files under the study folder "
             f"(`{study.out}`); the figures are copied into `{rel(fig_dir)}/`.", ""]

    counts = {t: _data_counts(study.data(t)) for t in a.tasks}
    eval_text = "; ".join(f"{n} episodes per task x scene cell ({', '.join(scenes)})" for scenes, n, _ in study.eval_groups())
    count_text = ", ".join(f"{t} {c[0]} episodes / {c[1]} steps" if c else f"{t} not collected"
                           for t, c in counts.items())
    lines += ["## Setup", "",
              f"- Training data (base scenes, scripted expert, collection seed {a.data_seed}, {a.resolution} px, "
              f"both cameras): {count_text}.",
              f"- Model variants: {', '.join(a.variants)}; preset `{a.preset}`; training seeds {list(a.seeds)}; "
              f"steps: {a.train_steps or 'preset default'}; batch size: {a.batch_size or 'preset default'}; "
              f"overrides: {' '.join(a.overrides) or 'none'}. One stage-1 autoencoder per seed, trained by the "
              f"{a.variants[0] if a.variants else '-'} run and reused by the others (`geosem train --autoencoder`).",
              *[f"- Alternative `{alt_label(name)}`: {ALTERNATIVE_VARIANT} with {' '.join(f'`{x}`' for x in sets)}, "
                f"seed {a.seeds[0]}, otherwise the same." for name, sets in a.alternatives],
              f"- Evaluation: {eval_text}; episode i "
              f"of a cell uses `episode_seed({a.eval_seed}, i, 'eval')`, the same for every checkpoint and disjoint "
              "from the training seeds. Policies run with the default action execution (5 of 16 per replan).",
              "- Intervals: 95% Wilson score intervals for rates; Newcombe's hybrid score interval for differences.", ""]

    # eval_info.json's episode records name their scene "variant" (the file's format, version 1).
    records = study.records()
    by_variant = _episodes_by_variant(study, records)

    # Table A: ablation.
    lines += ["## Table A: ablation (average success)", "",
              "| variant | RGB | geometry | semantic | base scenes SR % [95% CI] | all cells SR % [95% CI] | delta vs rgb, all cells [95% CI] |",
              "|---|---|---|---|---|---|---|"]
    flags = {"plain": ("x", "x", "x"), "rgb": ("v", "x", "x"), "geo": ("v", "v", "x"), "sem": ("v", "x", "v"),
             "geosem": ("v", "v", "v")}
    ref = by_variant.get("rgb", [])
    diffs = {}
    for v in study.arms():
        recs = by_variant.get(v, [])
        if not recs:
            lines.append(f"| {v} | {' | '.join(flags.get(arm_variant(v), ('?',) * 3))} | not evaluated | | |")
            continue
        kb, nb = _success([r for r in recs if r["variant"] == "base"])
        k, n = _success(recs)
        lo, hi = wilson(kb, nb)
        lo2, hi2 = wilson(k, n)
        delta = ""
        if ref and v != "rgb":
            d, dlo, dhi = newcombe_diff(*_success(ref), k, n)
            diffs[v] = (d, dlo, dhi)
            delta = f"{100 * d:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"
        lines.append(f"| {v} | {' | '.join(flags.get(arm_variant(v), ('?',) * 3))} | {pct(kb / max(nb, 1))} [{pct(lo)}, {pct(hi)}] "
                     f"| {pct(k / max(n, 1))} [{pct(lo2)}, {pct(hi2)}] | {delta} |")
    lines.append("")
    if "geosem" in by_variant:
        kb, nb = _success([r for r in by_variant["geosem"] if r["variant"] == "base"])
        met = "met" if nb and kb / nb >= 0.70 else "not met"
        lines += [f"Bar: `{a.preset}` geosem averages {pct(kb / max(nb, 1))}% over the base tasks "
                  f"({kb}/{nb} episodes); the target is >= 70%: **{met}**.", ""]
    if _success_figure(study, by_variant, fig_dir / "success.png"):
        lines += [f"![success per task]({rel(fig_dir / 'success.png')})", ""]

    # Table B: per task x scene, rgb vs geosem (and plain when it was trained).
    cols = [(t, s) for t in a.tasks for s in SCENES]
    shown = [v for v in (*MODEL_VARIANTS, *study.arms()[len(a.variants):]) if v in by_variant]
    lines += ["## Table B: per task and scene variant (success %, 95% CI)", "",
              "| cell | " + " | ".join(shown) + " | geosem - rgb [95% CI] |", "|---" * (len(shown) + 2) + "|"]
    for t, s in cols:
        cells, ks = [], {}
        for v in shown:
            k, n = _success([r for r in by_variant[v] if r["task"] == t and r["variant"] == s])
            ks[v] = (k, n)
            lo, hi = wilson(k, n)
            cells.append(f"{pct(k / n)} [{pct(lo)}, {pct(hi)}]" if n else "-")
        diff = ""
        if "rgb" in ks and "geosem" in ks and ks["rgb"][1] and ks["geosem"][1]:
            d, lo, hi = newcombe_diff(*ks["rgb"], *ks["geosem"])
            diff = f"{100 * d:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
        name = t if s == "base" else f"{t}-{s}"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {diff} |")
    lines.append("")

    lines += seed_table(study, records) + failure_table(study, by_variant)

    # Table C: representations.
    probe_file = study.out / "probe" / "probe.json"
    probe, prior = {}, None
    lines += ["## Table C: representations (frozen-backbone probes, held-out episodes)", ""]
    if probe_file.exists():
        rep = json.loads(probe_file.read_text())
        probe = _probe_rows(rep)
        smp = rep.get("samples", {})
        lines += [f"Depth probe and token clustering of every checkpoint on the same frames of "
                  f"`{Path(rep.get('dataset', '?')).name}`: probes fit on {smp.get('num_train', '?')} frames and are "
                  f"scored on {smp.get('num_heldout', '?')} frames of held-out episodes. AbsRel, RMSE (m) and d<1.25 over "
                  "both cameras; AbsRel (third) over the third-person camera only (the wrist camera's near-lens "
                  "pixels inflate relative errors). Lower AbsRel/RMSE and higher d<1.25, silhouette and balanced "
                  "accuracies are better.", "",
                  "| checkpoint | layer | AbsRel | AbsRel (third) | RMSE | d<1.25 | silhouette | kNN bal. acc | linear bal. acc | tokens kept |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        for ck in rep["checkpoints"]:
            for layer, e in ck["layers"].items():
                d, c = e.get("depth", {}), e.get("cluster", {})
                third = d.get("per_camera", {}).get("third", {}).get("abs_rel")
                lines.append(f"| {Path(ck['name']).name} | {layer} | {f(d.get('abs_rel'))} | {f(third)} | {f(d.get('rmse'))} | "
                             f"{f(d.get('delta1'))} | {f(c.get('silhouette'))} | {f(c.get('knn_bal_acc'))} | "
                             f"{f(c.get('linear_bal_acc'))} | {f(c.get('kept_fraction'))} |")
        prior = rep.get("depth_prior")
        if prior:
            third = prior.get("per_camera", {}).get("third", {}).get("abs_rel")
            lines.append(f"| (per-pixel mean depth) | - | {prior['abs_rel']:.3f} | {f(third)} | {prior['rmse']:.3f} | "
                         f"{prior['delta1']:.3f} | | | | |")
        lines.append("")
        lines += probe_seed_table(study, probe)
        for key, fig in rep.get("figures", {}).items():
            src = study.out / "probe" / fig
            if src.exists():
                dst = fig_dir / fig
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, dst)
                lines += [f"![{key}]({rel(dst)})", ""]
    else:
        lines += ["Not run yet.", ""]

    # Table D: cost.
    lines += ["## Table D: cost", "",
              "Training: median over the run's logged WAM steps (`metrics.jsonl`), measured while nothing else ran. "
              "Inference: median over episodes of the per-episode median latency of one action chunk "
              "(observation in, chunk out; one torch thread per evaluation worker, two workers).", "",
              "| run | WAM step (ms) | vs rgb | samples/s | train wall (min) | inference per chunk (ms) | vs rgb |",
              "|---|---|---|---|---|---|---|"]
    lat_by_label = {}
    for r in records:
        if r.get("latency_ms_median") is not None:
            lat_by_label.setdefault(Path(r["policy"]).name, []).append(r["latency_ms_median"])
    costs = {run.name: (_train_cost(run), _median(lat_by_label.get(run.name, []))) for _, _, run in study.runs()}
    ref_cost = next((costs[run.name] for v, _, run in study.runs() if v == "rgb"), (None, None))
    fmt = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    ratio = lambda x, y: "-" if x is None or not y else f"{x / y:.2f}x"  # noqa: E731
    for _, _, run in study.runs():
        c, lat = costs[run.name]
        lines.append(f"| {run.name} | {fmt(c['step_ms'], '.0f')} | {ratio(c['step_ms'], ref_cost[0] and ref_cost[0]['step_ms'])} "
                     f"| {fmt(c['samples_per_s'], '.1f')} | {fmt(c['wall_s'] and c['wall_s'] / 60, '.1f')} "
                     f"| {fmt(lat, '.1f')} | {ratio(lat, ref_cost[1])} |")
    lines.append("")

    lines += ["## Commands and wall time on this machine", ""]
    total = 0.0
    for stage, entry in study.stages.items():
        total += entry["wall_s"]
        lines.append(f"- **{stage}**: {entry['wall_s'] / 60:.1f} min")
        lines += [f"    - `{c}`" for c in entry["commands"]]
    lines += ["", f"Total: {total / 60:.1f} min on this machine (2 CPU cores). The study command:", "",
              f"    {study_command(a)}", ""]

    lines += ["## Reading", ""]
    lines += reading(study, records, by_variant, diffs, probe, prior, costs)
    lines += ["", "### What it would take", ""] + what_it_would_take(study, records, by_variant)
    lines += ["", READING_NOTE, ""]
    return "\n".join(lines)


def _per_seed(study: Study, records: list[dict]) -> dict[str, dict[int, tuple[int, int]]]:
    """variant -> seed -> (successes, episodes) on the base scenes."""
    by_run = _episodes_by_run(study, [r for r in records if r["variant"] == "base"])
    out = {}
    for variant, seed, _ in study.runs():  # in the study's order of variants and seeds
        if (variant, seed) in by_run:
            out.setdefault(variant, {})[seed] = _success(by_run[(variant, seed)])
    return out


def seed_table(study: Study, records: list[dict]) -> list[str]:
    """Base-scene success of every training seed, their mean and their spread (sample sd)."""
    per = _per_seed(study, records)
    if not per:
        return []
    seeds = list(study.a.seeds)
    lines = ["## Table E: training seeds (base scenes, success %)", "",
             "| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | sd over seeds |",
             "|---" * (len(seeds) + 3) + "|"]
    for v in study.arms():
        if v not in per:
            continue
        rates = [k / n for k, n in per[v].values()]
        cells = [f"{pct(per[v][s][0] / per[v][s][1])} ({per[v][s][0]}/{per[v][s][1]})" if s in per[v] else "-" for s in seeds]
        sd = f"{100 * statistics.stdev(rates):.1f}" if len(rates) > 1 else "- (one seed)"
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {pct(statistics.mean(rates))} | {sd} |")
    return lines + [""]


def failure_table(study: Study, by_variant: dict[str, list[dict]]) -> list[str]:
    """How the episodes of every variant ended, over all cells (sim/outcome.py's failure reasons)."""
    if not by_variant:
        return []
    reasons = sorted({r.get("reason") or "unclassified" for recs in by_variant.values() for r in recs if not r["success"]})
    lines = ["## Failure reasons (episodes, all cells)", "",
             "| variant | episodes | successes | " + " | ".join(reasons) + " |", "|---" * (len(reasons) + 3) + "|"]
    for v in study.arms():
        recs = by_variant.get(v, [])
        if recs:
            counts = [sum(1 for r in recs if not r["success"] and (r.get("reason") or "unclassified") == x) for x in reasons]
            lines.append(f"| {v} | {len(recs)} | {_success(recs)[0]} | " + " | ".join(map(str, counts)) + " |")
    return lines + [""]


Z95, Z80 = 1.96, 0.8416  # two-sided 95% test, 80% power


def episodes_needed(p1: float, p2: float) -> int | None:
    """Evaluation episodes per policy for a two-proportion z-test to tell p1 from p2 (95%, 80%
    power); None when they are equal."""
    if p1 == p2:
        return None
    pbar = (p1 + p2) / 2
    root = Z95 * math.sqrt(2 * pbar * (1 - pbar)) + Z80 * math.sqrt(p1 * (1 - p1) + p2 * (1 - p2))
    return math.ceil((root / (p2 - p1)) ** 2)


def seeds_needed(sd1: float, sd2: float, d: float) -> int | None:
    """Training seeds per variant for a difference d of mean success between seeds whose
    success rates spread by sd1 and sd2 (normal approximation; 95%, 80% power)."""
    if d == 0:
        return None
    return max(2, math.ceil((Z95 + Z80) ** 2 * (sd1 ** 2 + sd2 ** 2) / d ** 2))


def comparisons(study: Study, by_variant: dict[str, list[dict]]) -> list[tuple[str, str]]:
    """(reference, arm) of every comparison the reading makes: each arm against rgb, and each
    --alternative also against the default it varies."""
    pairs = [("rgb", v) for v in study.arms() if v != "rgb" and v in by_variant and "rgb" in by_variant]
    return pairs + [(ALTERNATIVE_VARIANT, alt_label(name)) for name, _ in study.a.alternatives
                    if alt_label(name) in by_variant and ALTERNATIVE_VARIANT in by_variant]


def what_it_would_take(study: Study, records: list[dict], by_variant: dict[str, list[dict]]) -> list[str]:
    """For every comparison on the base scenes: the episodes and the seeds that would resolve the
    observed difference, from the observed rates and the observed spread over seeds."""
    if "rgb" not in by_variant and not comparisons(study, by_variant):
        return ["No rgb policy was evaluated: nothing to size."]
    per = _per_seed(study, records)
    base = lambda v: _success([r for r in by_variant[v] if r["variant"] == "base"])  # noqa: E731
    out = []
    for ref, v in comparisons(study, by_variant):
        (k0, n0), (k, n) = base(ref), base(v)
        if not (n and n0):
            continue
        p0, p = k0 / n0, k / n
        d, lo, hi = newcombe_diff(k0, n0, k, n)
        eps = episodes_needed(p0, p)
        line = f"- {v} vs {ref}, base scenes: {100 * d:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}]"
        if eps is None:
            out.append(line + ": no difference observed, so no sample size resolves it.")
            continue
        line += f"; a difference this size needs about {eps} base episodes per policy (we ran {n0} and {n})"
        sds = [statistics.stdev([a / b for a, b in per.get(x, {}).values()]) if len(per.get(x, {})) > 1 else None
               for x in (ref, v)]
        if None in sds:
            line += "; the spread over training seeds is unknown with one seed per variant."
        else:
            seeds = seeds_needed(sds[0], sds[1], p - p0)
            line += (f" and, at the observed spread over seeds (sd {100 * sds[0]:.1f} and {100 * sds[1]:.1f} points), "
                     f"about {seeds} training seeds per variant (we ran {len(per[ref])} and {len(per[v])}).")
        out.append(line)
    return out or ["Only rgb was evaluated: nothing to compare."]


def study_command(a) -> str:
    """The command line that reproduces this study's configuration."""
    parts = ["python scripts/study.py", f"--out {a.out}", f"--tasks {','.join(a.tasks)}",
             f"--variants {','.join(a.variants)}", f"--seeds {','.join(map(str, a.seeds))}", f"--demos {demos_text(a.demos)}",
             f"--resolution {a.resolution}", f"--preset {a.preset}"]
    if a.train_steps:
        parts.append(f"--train-steps {a.train_steps}")
    if a.batch_size:
        parts.append(f"--batch-size {a.batch_size}")
    parts += [f"--set {shlex.quote(o)}" for o in a.overrides]
    for flag, value in (("--lambda-geo", a.lambda_geo), ("--lambda-sem", a.lambda_sem), ("--dense-taps", a.dense_taps),
                        ("--dense-gate", a.dense_gate), ("--state-input", a.state_input)):
        if value is not None:
            parts.append(f"{flag} {value}")
    parts.append(f"--grad-conflict-every {a.grad_conflict_every}")
    if a.grad_surgery is not None:
        parts.append(f"--grad-surgery {a.grad_surgery}")
    parts += [f"--alternative {shlex.quote(name + ':' + ','.join(sets))}" for name, sets in a.alternatives]
    parts.append(f"--eval-episodes {a.eval_episodes}")
    if a.shifted_episodes is not None:
        parts.append(f"--shifted-episodes {a.shifted_episodes}")
    parts += [f"--data-seed {a.data_seed}", f"--eval-seed {a.eval_seed}"]
    return " ".join(parts)


def reading(study: Study, records: list[dict], by_variant: dict, diffs: dict, rows: dict, prior: dict | None,
            costs: dict) -> list[str]:
    """Sentences computed from the tables: each comparison against rgb, next to the paper's direction."""
    out = []
    if by_variant:
        out.append(f"- Success (paper: {PAPER_DIRECTION['success']}):")
        for v, (d, lo, hi) in diffs.items():
            out.append(f"    - {v} vs rgb over all cells: {100 * d:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}], "
                       f"{_verdict(d, lo, hi)}.")
        if "rgb" in by_variant and "geosem" in by_variant:
            pert = lambda v: _success([r for r in by_variant[v] if r["variant"] != "base"])  # noqa: E731
            d, lo, hi = newcombe_diff(*pert("rgb"), *pert("geosem"))
            out.append(f"    - Generalization (b1, b2, d only), geosem vs rgb: {100 * d:+.1f} points "
                       f"[{100 * lo:+.1f}, {100 * hi:+.1f}], {_verdict(d, lo, hi)}.")
        by_run, seed = _episodes_by_run(study, records), study.a.seeds[0]
        for ref, v in comparisons(study, by_variant):  # an alternative against its default at the same seed
            if ref == "rgb" or (ref, seed) not in by_run:
                continue
            for scope, keep in (("base scenes", lambda r: r["variant"] == "base"), ("all cells", lambda r: True)):
                d, lo, hi = newcombe_diff(*_success([r for r in by_run[(ref, seed)] if keep(r)]),
                                          *_success([r for r in by_variant[v] if keep(r)]))
                out.append(f"    - {v} vs {ref} at seed {seed} (the same stage 1), {scope}: {100 * d:+.1f} points "
                           f"[{100 * lo:+.1f}, {100 * hi:+.1f}], {_verdict(d, lo, hi, ref)}.")
        k_all = sum(_success(r)[0] for r in by_variant.values())
        if k_all == 0:
            out.append("    - No checkpoint succeeded in any episode, so this study cannot rank the variants on "
                       "success at all; only Tables C and D carry information.")
    means = probe_means(study, rows)
    if "rgb" in means:
        base = means["rgb"]
        layer = next(iter(rows.values()))["layer"]

        def vs(v, key, name):
            (m, sd, n), (mb, sdb, nb) = means[v][key], base[key]
            spread = f" (sd {sd:.3f} / {sdb:.3f})" if n > 1 and nb > 1 else ""
            return f"{name} {m:.3f} vs rgb {mb:.3f}{spread}"

        seeds = max(n for _, _, n in base.values())
        over = "one seed, no interval" if seeds < 2 else f"means over {seeds} seeds, sd in brackets"
        out.append(f"- Depth probe, layer {layer} (paper: {PAPER_DIRECTION['depth']}), {over}:")
        for v in ("geo", "sem", "geosem"):
            if v in means and means[v].get("abs_rel") and base.get("abs_rel"):
                better = means[v]["abs_rel"][0] < base["abs_rel"][0]
                out.append(f"    - {v}: {vs(v, 'abs_rel', 'AbsRel')} ({'better' if better else 'not better'}), "
                           f"{vs(v, 'delta1', 'd<1.25')}.")
        if prior:
            third = prior.get("per_camera", {}).get("third", {}).get("abs_rel")
            best = min((r["depth"]["per_camera"].get("third", {}).get("abs_rel", float("inf"))
                        for r in rows.values() if "depth" in r and "per_camera" in r["depth"]), default=None)
            if third is not None and best is not None and third < best:
                out.append(f"    - On the third-person camera alone the per-pixel mean depth (AbsRel {third:.3f}) beats "
                           f"every probe (best {best:.3f}): that view is nearly static, so the probes' advantage over "
                           "the prior comes from the moving wrist camera; upsampled from the token grid, the probes' "
                           "third-person maps are blocky (see the depth figure).")
        out.append(f"- Token clustering (paper: {PAPER_DIRECTION['cluster']}), {over}:")
        for v in ("geo", "sem", "geosem"):
            if v in means and means[v].get("knn_bal_acc") and base.get("knn_bal_acc"):
                out.append(f"    - {v}: {vs(v, 'knn_bal_acc', 'kNN balanced accuracy')}, "
                           f"{vs(v, 'silhouette', 'silhouette')}.")
    lat = {v: costs[run.name][1] for v, s, run in study.runs() if s == study.a.seeds[0]}
    step = {v: costs[run.name][0]["step_ms"] for v, s, run in study.runs() if s == study.a.seeds[0]}
    if lat.get("rgb") and lat.get("geosem"):
        out.append(f"- Inference cost (paper: none added): geosem {lat['geosem']:.1f} ms vs rgb {lat['rgb']:.1f} ms per "
                   "chunk. The dense heads are not on the inference path; the two networks that act are the same "
                   "size, so any gap is timing noise.")
    if step.get("rgb") and step.get("geosem"):
        out.append(f"- Training cost: a geosem step takes {step['geosem'] / step['rgb']:.2f}x an rgb step "
                   "(the DPT heads' forward and backward, plus the depth and segmentation targets).")
    return out


READING_NOTE = (
    "Differences whose interval contains 0 are not evidence either way. With one or two training "
    "seeds and a few episodes per cell, the intervals above are wide compared with the paper's gaps "
    "(+0.5 to +1 point on LIBERO, +4 to +12 on the real Franka); telling such gaps apart needs more "
    "seeds, more evaluation episodes and, likely, a larger preset or far more training than here. "
    "The policies that succeed on these 2 cores need the pixel pathway supervised by the demos' grasp "
    "and place points (docs/first-runs.md: easy-pick 84-86% from 200 demos for geosem, rgb and plain alike, "
    "multi-pick 62% from 1000 with the instruction-conditioned pathway); without it the frozen latent "
    "keeps the small objects too "
    "poorly and every variant stays near 0%."
)


ALTERNATIVE_VARIANT = "geosem"  # the protocol's one alternative choice is tried on geosem


def alt_label(name: str) -> str:
    return f"{ALTERNATIVE_VARIANT}-{name}"


def arm_variant(arm: str) -> str:
    """The model variant an arm trains: its own name, or geosem for an --alternative."""
    return arm if arm in MODEL_VARIANTS else ALTERNATIVE_VARIANT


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
    for item in (x.strip() for x in str(text).split(",") if x.strip()):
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


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="outputs/study", help="study folder (data, runs, eval, probe, stages.json)")
    p.add_argument("--results", default=str(ROOT / "docs" / "results.md"), help="where the report goes")
    p.add_argument("--stage", default="all", choices=["all", "collect", "train", "eval", "probe", "report"])
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--variants", default=",".join(STUDY_VARIANTS),
                   help=f"model variants, comma-separated (any of {', '.join(MODEL_VARIANTS)})")
    p.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    p.add_argument("--demos", default="50", metavar="N[,TASK=N...]",
                   help="demos collected per task: one count, or per task (e.g. 200,multi-pick=1000: 1000 for "
                        "multi-pick, 200 for the others)")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--train-steps", type=int, default=1000, help="WAM steps (0: the preset's)")
    p.add_argument("--batch-size", type=int, default=32, help="WAM batch size (0: the preset's)")
    p.add_argument("--resolution", type=int, default=64, help="camera resolution of the collected demos (px)")
    p.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE",
                   help="model config override passed to `geosem train` (repeatable; replaces the default "
                        f"{' '.join(DEFAULT_OVERRIDES)})")
    p.add_argument("--recipe", default="latent", choices=["latent", "pathway"],
                   help="latent: the frame enters as the frozen latent only (the paper); pathway: adds the "
                        "supervised pixel pathway of the policies that succeed (docs/first-runs.md)")
    p.add_argument("--lambda-geo", type=float, default=None, help="depth-loss weight of geo and geosem")
    p.add_argument("--lambda-sem", type=float, default=None, help="segmentation-loss weight of sem and geosem")
    p.add_argument("--dense-taps", default=None, metavar="I,J,...",
                   help="blocks the dense heads read (0-based, comma-separated; default: evenly spaced)")
    p.add_argument("--dense-gate", default=None, choices=DENSE_GATES,
                   help="noise gate on the dense losses (none, linear: weight 1 - s, threshold)")
    p.add_argument("--state-input", default=None, choices=STATE_INPUTS,
                   help="how the proprio state enters (context: appended to the instruction; token)")
    p.add_argument("--grad-conflict-every", type=int, default=50, metavar="N",
                   help="every N WAM steps, log the objectives' gradient norms and cosines (0: off)")
    p.add_argument("--grad-surgery", default=None, choices=GRAD_SURGERIES,
                   help="how the objectives' gradients combine in every variant with two or more (default: none)")
    p.add_argument("--alternative", dest="alternatives", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                   help=f"also train {ALTERNATIVE_VARIANT} with these config overrides at the first seed, as the "
                        f"arm {ALTERNATIVE_VARIANT}-NAME (reported beside the default; repeatable), e.g. "
                        "gate-linear:dense.gate=linear")
    p.add_argument("--eval-episodes", type=int, default=8, help="episodes per evaluation cell")
    p.add_argument("--shifted-episodes", type=int, default=None, metavar="N",
                   help="episodes per b1, b2 and d cell (default: --eval-episodes)")
    p.add_argument("--hours", type=float, default=None, metavar="H",
                   help="end this sitting after H hours: a training run stops at a step with a checkpoint, an "
                        "evaluation keeps its finished episodes; the same command continues (exit code 75 until done)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=0)
    a = p.parse_args(argv)
    a.tasks = tuple(t for t in a.tasks.split(",") if t)
    a.variants = tuple(v for v in a.variants.split(",") if v)
    a.seeds = tuple(int(s) for s in a.seeds.split(",") if s)
    try:
        a.demos = parse_demos(a.demos, a.tasks)
        a.alternatives = [parse_alternative(x) for x in a.alternatives]
    except ValueError as e:
        p.error(str(e))
    if len({n for n, _ in a.alternatives}) < len(a.alternatives):
        p.error("--alternative names must differ")
    if a.alternatives and ALTERNATIVE_VARIANT not in a.variants:
        p.error(f"--alternative is a variant of {ALTERNATIVE_VARIANT}, which --variants leaves out")
    if a.hours is not None and not a.hours > 0:
        p.error(f"--hours must be positive, got {a.hours}")
    if a.overrides is None:
        a.overrides = list(DEFAULT_OVERRIDES)
    if a.recipe == "pathway":
        a.overrides += [o for o in PATHWAY_RECIPE if o not in a.overrides]
    return a


def main(argv=None):
    a = parse_args(argv)
    study = Study(a)
    stages = ["collect", "train", "eval", "probe", "report"] if a.stage == "all" else [a.stage]
    try:
        for stage in stages:
            {"collect": study.collect, "train": study.train, "eval": study.evaluate, "probe": study.probe,
             "report": study.report}[stage]()
    except PartOver:
        print(f"this sitting's --hours {a.hours} are spent; run the same command again to continue", flush=True)
        sys.exit(PART_OVER_EXIT)


if __name__ == "__main__":
    main()
