"""The study: the paper's ablation and analysis at small scale, end to end and resumable.

    python scripts/study.py --out study                    # every stage, then docs/results.md
    python scripts/study.py --out study --stage train      # one stage (collect, train, eval, probe, report)
    python scripts/study.py --out study --seeds 0 --train-steps 3000 --eval-episodes 20   # a smaller budget

Stages, each skipped when its output is complete and resumed when it is not:
1. collect: base-variant demos of easy-pick, multi-pick, multi-goal and pick-pour;
2. train:   plain, rgb, geo, sem, geosem on identical data, preset, steps and seeds;
3. eval:    every checkpoint on every task x {base, b1, b2, d}, identical episodes;
4. probe:   depth probe and token clustering of every checkpoint on identical samples;
5. report:  docs/results.md from the stages' own outputs (tables A-D, commands, wall times).

Every stage runs the `geosem` command line, so the commands written into the report are exactly
the ones that produced its numbers. Wall times per stage go to OUT/stages.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.evaluate import wilson_interval as wilson  # noqa: E402  the same interval as the eval table
TASKS = ("easy-pick", "multi-pick", "multi-goal", "pick-pour")
EVAL_VARIANTS = ("base", "b1", "b2", "d")
MODEL_VARIANTS = ("plain", "rgb", "geo", "sem", "geosem")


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

    # -- bookkeeping ---------------------------------------------------------------------------
    def run(self, stage: str, cmd: list[str]) -> None:
        """Run one command of a stage, record it and its wall time (summed over reruns)."""
        line = " ".join(shlex.quote(c) for c in ["geosem", *cmd])
        print(f"\n$ {line}", flush=True)
        t0 = time.time()
        subprocess.run([*geosem_exe(), *cmd], check=True, cwd=ROOT, env=os.environ | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        entry = self.stages.setdefault(stage, {"wall_s": 0.0, "commands": []})
        entry["wall_s"] += time.time() - t0
        if line not in entry["commands"]:
            entry["commands"].append(line)
        tmp = self.stages_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.stages, indent=2))
        tmp.replace(self.stages_file)

    def data(self, task: str) -> Path:
        return self.out / "data" / f"{task}.hdf5"

    def runs(self) -> list[tuple[str, int, Path]]:
        return [(v, s, self.out / "runs" / f"{v}-s{s}") for v in self.a.variants for s in self.a.seeds]

    # -- stages --------------------------------------------------------------------------------
    def collect(self):
        for task in self.a.tasks:
            path = self.data(task)
            if path.exists():  # collect writes to a temporary file and renames when complete
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            self.run("collect", ["collect", task, "--episodes", str(self.a.demos), "--workers", str(self.a.workers),
                                 "--seed", str(self.a.data_seed), "--out", str(path)])

    def train(self):
        data = [str(self.data(t)) for t in self.a.tasks]
        for variant, seed, run in self.runs():
            if (run / "export" / "config.json").exists():
                continue
            if (run / "checkpoints" / "last").exists():
                cmd = ["train", *data, "--out", str(run), "--resume", "--no-progress"]
            else:
                cmd = ["train", *data, "--variant", variant, "--preset", self.a.preset, "--seed", str(seed),
                       "--out", str(run), "--no-progress", "--overwrite"]
                if self.a.train_steps:
                    cmd += ["--steps", str(self.a.train_steps)]
            self.run("train", cmd)

    def evaluate(self):
        runs = [str(r) for _, _, r in self.runs()]
        self.run("eval", ["eval", *runs, "--task", ",".join(self.a.tasks), "--variant", ",".join(EVAL_VARIANTS),
                          "--episodes", str(self.a.eval_episodes), "--workers", str(self.a.workers), "--threads", "1",
                          "--seed", str(self.a.eval_seed), "--out", str(self.out / "eval"), "--no-progress"])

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


# -- statistics -------------------------------------------------------------------------------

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

def _episodes_by_variant(study: Study, records: list[dict]) -> dict[str, list[dict]]:
    """Pool the episodes of every seed of a model variant (policy labels are run folder names)."""
    by = {}
    label_to_variant = {}
    for variant, _, run in study.runs():
        label_to_variant[run.name] = variant
        label_to_variant[str(run)] = variant
    for r in records:
        label = r["policy"]
        variant = label_to_variant.get(label) or label_to_variant.get(Path(label).name)
        if variant is not None:
            by.setdefault(variant, []).append(r)
    return by


def _success(recs: list[dict]) -> tuple[int, int]:
    return sum(bool(r["success"]) for r in recs), len(recs)


def render_report(study: Study) -> str:
    a = study.a
    lines = ["# Results: GeoSem-WAM ablation and analysis at small scale", "",
             "Generated by `scripts/study.py` from its own outputs; rerun it to refresh. Every number below "
             "comes from the files under the study folder "
             f"(`{study.out}`).", ""]
    lines += ["## Setup", "",
              f"- Tasks (base variant for training): {', '.join(a.tasks)}; {a.demos} demos each (collection seed {a.data_seed}).",
              f"- Model variants: {', '.join(a.variants)}; preset `{a.preset}`; training seeds {list(a.seeds)}; "
              f"steps: {a.train_steps or 'preset default'}.",
              f"- Evaluation: {a.eval_episodes} episodes per task x variant cell ({', '.join(EVAL_VARIANTS)}), eval seed "
              f"{a.eval_seed}: identical episodes for every checkpoint, disjoint from the training seeds.", ""]

    eval_file = study.out / "eval" / "eval_info.json"
    records = json.loads(eval_file.read_text())["episodes"] if eval_file.exists() else []
    by_variant = _episodes_by_variant(study, records)

    # Table A: ablation.
    lines += ["## Table A: ablation (average success, all tasks and scene variants)", "",
              "| variant | RGB | geometry | semantic | base tasks SR % [95% CI] | all cells SR % [95% CI] | delta vs rgb (all cells) |",
              "|---|---|---|---|---|---|---|"]
    flags = {"plain": ("x", "x", "x"), "rgb": ("v", "x", "x"), "geo": ("v", "v", "x"), "sem": ("v", "x", "v"),
             "geosem": ("v", "v", "v")}
    ref = by_variant.get("rgb", [])
    for v in a.variants:
        recs = by_variant.get(v, [])
        if not recs:
            lines.append(f"| {v} | {' | '.join(flags.get(v, ('?',) * 3))} | not evaluated | | |")
            continue
        kb, nb = _success([r for r in recs if r["variant"] == "base"])
        k, n = _success(recs)
        lo, hi = wilson(kb, nb)
        lo2, hi2 = wilson(k, n)
        delta = ""
        if ref and v != "rgb":
            d, dlo, dhi = newcombe_diff(*_success(ref), k, n)
            delta = f"{100 * d:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"
        lines.append(f"| {v} | {' | '.join(flags.get(v, ('?',) * 3))} | {pct(kb / max(nb, 1))} [{pct(lo)}, {pct(hi)}] "
                     f"| {pct(k / max(n, 1))} [{pct(lo2)}, {pct(hi2)}] | {delta} |")
    lines.append("")

    # Table B: per task x variant, rgb vs geosem (and plain).
    cols = [(t, s) for t in a.tasks for s in EVAL_VARIANTS]
    shown = [v for v in ("plain", "rgb", "geosem") if v in by_variant]
    lines += ["## Table B: per task and scene variant (success %, 95% CI)", "",
              "| cell | " + " | ".join(shown) + " | geosem - rgb [95% CI] |", "|---" * (len(shown) + 2) + "|"]
    for t, s in cols:
        cells = []
        ks = {}
        for v in shown:
            recs = [r for r in by_variant[v] if r["task"] == t and r["variant"] == s]
            k, n = _success(recs)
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

    # Table C: representations.
    probe_file = study.out / "probe" / "probe.json"
    lines += ["## Table C: representations (frozen-backbone probes, held-out episodes)", ""]
    if probe_file.exists():
        rep = json.loads(probe_file.read_text())
        lines += ["| checkpoint | layer | AbsRel | RMSE | d<1.25 | silhouette | kNN bal. acc | linear bal. acc | kept |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for ck in rep["checkpoints"]:
            for layer, e in ck["layers"].items():
                d, c = e.get("depth", {}), e.get("cluster", {})
                f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
                lines.append(f"| {Path(ck['name']).name} | {layer} | {f(d.get('abs_rel'))} | {f(d.get('rmse'))} | "
                             f"{f(d.get('delta1'))} | {f(c.get('silhouette'))} | {f(c.get('knn_bal_acc'))} | "
                             f"{f(c.get('linear_bal_acc'))} | {f(c.get('kept_fraction'))} |")
        prior = rep.get("depth_prior")
        if prior:
            lines.append(f"| (per-pixel mean depth) | - | {prior['abs_rel']:.3f} | {prior['rmse']:.3f} | {prior['delta1']:.3f} | | | | |")
        for fig in rep.get("figures", {}).values():
            lines.append(f"\n![{fig}]({os.path.relpath(study.out / 'probe' / fig, Path(a.results).parent)})")
    else:
        lines.append("Not run yet.")
    lines.append("")

    # Table D: cost.
    lines += ["## Table D: cost", "", "| run | WAM samples/s (train) | train wall (min) | inference latency per chunk, median (ms) |",
              "|---|---|---|---|"]
    lat_by_label = {}
    for r in records:
        if r.get("latency_ms_median") is not None:
            lat_by_label.setdefault(Path(r["policy"]).name, []).append(r["latency_ms_median"])
    for variant, seed, run in study.runs():
        rates, wall = [], None
        mfile = run / "metrics.jsonl"
        if mfile.exists():
            for line in mfile.read_text().splitlines():
                rec = json.loads(line)
                if rec.get("stage") == "wam" and "samples_per_s" in rec:
                    rates.append(rec["samples_per_s"])
                if rec.get("stage") == "summary":
                    wall = rec.get("wall_s")
        lat = sorted(lat_by_label.get(run.name, []))
        rate = f"{sorted(rates)[len(rates) // 2]:.1f}" if rates else "-"
        lines.append(f"| {run.name} | {rate} | {'-' if wall is None else f'{wall / 60:.1f}'} | "
                     f"{'-' if not lat else f'{lat[len(lat) // 2]:.1f}'} |")
    lines.append("")

    lines += ["## Commands and wall time on this machine", ""]
    for stage, entry in study.stages.items():
        lines.append(f"- **{stage}**: {entry['wall_s'] / 60:.1f} min")
        lines += [f"    - `{c}`" for c in entry["commands"]]
    lines.append("")
    lines += ["## Reading", "", READING_NOTE, ""]
    return "\n".join(lines)


READING_NOTE = (
    "Differences whose interval contains 0 are not evidence either way. With one or two training "
    "seeds and 50 episodes per cell, the intervals above are wide compared with the paper's gaps "
    "(+0.5 to +1 point on LIBERO, +4 to +12 on the real Franka); telling such gaps apart needs more "
    "seeds, more evaluation episodes and, likely, a larger preset than `tiny`."
)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="study", help="study folder (data, runs, eval, probe, stages.json)")
    p.add_argument("--results", default=str(ROOT / "docs" / "results.md"), help="where the report goes")
    p.add_argument("--stage", default="all", choices=["all", "collect", "train", "eval", "probe", "report"])
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--variants", default=",".join(MODEL_VARIANTS))
    p.add_argument("--seeds", default="0,1", help="training seeds, comma-separated")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--train-steps", type=int, default=None, help="WAM steps (default: the preset's)")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=0)
    a = p.parse_args(argv)
    a.tasks = tuple(t for t in a.tasks.split(",") if t)
    a.variants = tuple(v for v in a.variants.split(",") if v)
    a.seeds = tuple(int(s) for s in a.seeds.split(",") if s)
    study = Study(a)
    stages = ["collect", "train", "eval", "probe", "report"] if a.stage == "all" else [a.stage]
    for stage in stages:
        {"collect": study.collect, "train": study.train, "eval": study.evaluate, "probe": study.probe,
         "report": study.report}[stage]()


if __name__ == "__main__":
    main()
