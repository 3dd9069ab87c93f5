"""`geosem study`: its flags reach the commands it runs, a sitting stops and continues, and the
report is computed from the stages' outputs (tables, intervals, figures, reading)."""

from __future__ import annotations

import json
import math
import shlex
import sys
from pathlib import Path
from types import SimpleNamespace
from unittest import mock

import numpy as np
import pytest
from typer.testing import CliRunner

from geosem_cli.main import app
from geosem_cli.study import options as O, outputs, runner, stats
from geosem_cli.study.report import render_report
from model.training.recipes import DEFAULT_RECIPE, RECIPES


def _parse(argv: list[str]) -> O.StudyOptions:
    """The options `geosem study ARGV --stage report` runs with (the stages themselves do not run)."""
    seen = []
    with mock.patch.object(runner, "run_study", lambda o: seen.append(o) or 0):
        result = CliRunner().invoke(app, ["study", *argv, "--stage", "report"])
    assert result.exit_code == 0 and len(seen) == 1, (result.exit_code, result.stderr, result.exception)
    return seen[0]


def _refused(argv: list[str]) -> str:
    """The one error line of `geosem study ARGV`, which must refuse before any stage runs."""
    with mock.patch.object(runner, "run_study", lambda o: pytest.fail(f"the study ran with {argv}")):
        result = CliRunner().invoke(app, ["study", *argv])
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (result.exit_code,
                                                                                          result.stderr)
    return lines[0]


def _episodes(label: str, successes: dict[tuple[str, str], int], n: int, latency: float) -> list[dict]:
    out = []
    for task in ("easy-pick", "multi-pick"):
        for scene in ("base", "b1", "b2", "d"):
            k = successes.get((task, scene), 0)
            out += [{"policy": label, "task": task, "variant": scene, "index": i, "success": i < k,
                     "latency_ms_median": latency} for i in range(n)]
    return out


def _run_folder(path: Path, batch: int, samples_per_s: float) -> None:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"train": {"batch_size": batch}}))
    lines = [{"stage": "wam", "step": s, "samples_per_s": samples_per_s} for s in range(0, 100, 25)]
    lines.append({"stage": "summary", "wall_s": 600.0})
    (path / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines))


def _probe_layer(abs_rel: float, knn: float) -> dict:
    return {"depth": {"abs_rel": abs_rel, "rmse": 0.2, "delta1": 0.5,
                      "per_camera": {"third": {"abs_rel": abs_rel / 2}}},
            "cluster": {"silhouette": 0.1, "knn_bal_acc": knn, "linear_bal_acc": 0.9, "kept_fraction": 0.6}}


@pytest.fixture()
def study(tmp_path):
    out = tmp_path / "study"
    a = _parse(["--out", str(out), "--results", str(tmp_path / "docs" / "study.md"),
                           "--tasks", "easy-pick,multi-pick", "--variants", "rgb,geosem", "--seeds", "0",
                           "--eval-episodes", "10", "--batch-size", "32", "--set", "image_size=64"])
    s = runner.Study(a)
    _run_folder(out / "runs" / "rgb-s0", 32, 64.0)     # 500 ms per step
    _run_folder(out / "runs" / "geosem-s0", 32, 32.0)  # 1000 ms per step
    records = _episodes(str(out / "runs" / "rgb-s0"), {("easy-pick", "base"): 2}, 10, 40.0)
    records += _episodes(str(out / "runs" / "geosem-s0"), {("easy-pick", "base"): 9, ("multi-pick", "base"): 8,
                                                           ("easy-pick", "b1"): 5}, 10, 41.0)
    (out / "eval").mkdir(parents=True)
    (out / "eval" / "eval_info.json").write_text(json.dumps({"episodes": records}))
    (out / "probe").mkdir(parents=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(out / "probe" / "probe_depth.png", np.zeros((4, 4)))
    probe = {"dataset": "easy-pick.hdf5", "samples": {"num_train": 12, "num_heldout": 4},
             "depth_prior": {"abs_rel": 0.9, "rmse": 0.5, "delta1": 0.1},
             "figures": {"depth": "probe_depth.png"},
             "checkpoints": [{"name": str(out / "runs" / "rgb-s0"), "figure_layer": 2, "layers": {"2": _probe_layer(0.4, 0.7)}},
                             {"name": str(out / "runs" / "geosem-s0"), "figure_layer": 2, "layers": {"2": _probe_layer(0.3, 0.8)}}]}
    (out / "probe" / "probe.json").write_text(json.dumps(probe))
    s.stages = {"train": {"wall_s": 120.0, "commands": ["geosem train x"]}}
    return s


def test_newcombe_interval_brackets_the_difference():
    d, lo, hi = stats.newcombe_diff(2, 10, 9, 10)
    assert math.isclose(d, 0.7)
    assert lo < d < hi and lo > 0  # 2/10 vs 9/10 is a clear difference
    d, lo, hi = stats.newcombe_diff(5, 10, 5, 10)
    assert d == 0 and lo < 0 < hi


def test_report_tables_come_from_the_outputs(study, tmp_path):
    text = render_report(study)
    assert "Generated by `geosem study` from its own outputs" in text
    # Table A: geosem base scenes 17/20 = 85%; rgb 2/20 = 10%.
    assert "| geosem | v | v | v | 85.0 [" in text
    assert "| rgb | v | x | x | 10.0 [" in text
    assert "**met**" in text  # 85% >= 70%
    # Table B: the per-cell difference for easy-pick (2/10 -> 9/10).
    row = next(line for line in text.splitlines() if line.startswith("| easy-pick |"))
    assert row.split("|")[-2].strip().startswith("+70.0 [")  # the geosem - rgb column
    # Table C: third-camera AbsRel column and the copied figure.
    assert "| geosem-s0 | 2 | 0.300 | 0.150 |" in text
    assert (tmp_path / "docs" / "study" / "probe_depth.png").exists()  # beside the report, named after it
    assert (tmp_path / "docs" / "study" / "success.png").exists()
    assert "](study/probe_depth.png)" in text and "](study/success.png)" in text
    # Table D: step time from batch / samples-per-second, ratio against rgb.
    assert "| geosem-s0 | 1000 | 2.00x | 32.0 | 10.0 | 41.0 | 1.02x |" in text
    # Reading: the comparison is computed, with its verdict.
    assert "geosem vs rgb over all cells" in text and "interval excludes 0" in text
    assert "AbsRel 0.300 vs rgb 0.400 (better)" in text
    # The stages' commands and wall times, and the reproduction command with the recipe and the overrides.
    assert "- **train**: 2.0 min\n    - `geosem train x`" in text and "Total: 2.0 min" in text
    line = next(x.strip() for x in text.splitlines() if x.strip().startswith("geosem study "))
    assert f"--recipe {DEFAULT_RECIPE} " in line and "--set image_size=64" in line and "--batch-size 32" in line


def test_report_without_outputs_says_so(tmp_path):
    a = _parse(["--out", str(tmp_path / "empty"), "--results", str(tmp_path / "r.md")])
    text = render_report(runner.Study(a))
    assert "not evaluated" in text and "Not run yet." in text
    assert "**met**" not in text


def test_model_choice_flags_reach_only_the_variants_with_that_head():
    from model.training.overrides import parse_overrides
    from model.training.runconfig import resolve_run_config

    a = _parse(["--lambda-geo", "0.5", "--lambda-sem", "2", "--dense-taps", "0,1,1,3",
                           "--dense-gate", "linear", "--state-input", "token"])
    assert runner.model_choices(a, "geosem") == ["loss.geo=0.5", "loss.sem=2.0", "dense.taps=[0,1,1,3]",
                                                    "dense.gate=linear", "state_input=token"]
    assert runner.model_choices(a, "geo") == ["loss.geo=0.5", "dense.taps=[0,1,1,3]", "dense.gate=linear",
                                                 "state_input=token"]
    assert runner.model_choices(a, "rgb") == ["state_input=token"]  # no dense head: no lambda, no taps
    assert runner.model_choices(_parse([]), "geosem") == []  # unset flags keep the config's
    for variant in ("geosem", "geo", "rgb"):  # every override is one `geosem train` accepts
        cfg = resolve_run_config(["d.hdf5"], variant, "tiny",
                                 overrides=parse_overrides(runner.model_choices(a, variant)))
        assert cfg.model.state_input == "token"
        assert cfg.model.loss.geo == (0.5 if variant != "rgb" else 0.0)
        assert list(cfg.model.dense.taps) == ([0, 1, 1, 3] if variant != "rgb" else [])
    assert "Invalid value for '--dense-gate'" in _refused(["--dense-gate", "sometimes"])


def test_the_gradient_conflict_flags_reach_every_variant_that_has_something_to_compare():
    from model.training.overrides import parse_overrides
    from model.training.runconfig import resolve_run_config

    assert runner.training_choices(_parse([]), "geosem") == ["grad_conflict_every=50"]  # the default
    a = _parse(["--grad-surgery", "pcgrad", "--grad-conflict-every", "10"])
    assert runner.training_choices(a, "rgb") == ["grad_conflict_every=10", "grad_surgery=pcgrad"]
    assert runner.training_choices(a, "plain") == ["grad_conflict_every=10"]  # one objective: no surgery
    for variant in O.MODEL_VARIANTS:  # every override is one `geosem train` accepts
        cfg = resolve_run_config(["d.hdf5"], variant, "tiny",
                                 overrides=parse_overrides(runner.training_choices(a, variant)))
        assert cfg.train.grad_conflict_every == 10
        assert cfg.train.grad_surgery == ("none" if variant == "plain" else "pcgrad")
    assert "--grad-conflict-every 10 --grad-surgery pcgrad" in O.reproduce_command(a)
    assert "Invalid value for '--grad-surgery'" in _refused(["--grad-surgery", "mgda"])


def test_every_variant_of_a_seed_reuses_the_stage_1_of_that_seeds_first_run(tmp_path, monkeypatch):
    a = _parse(["--out", str(tmp_path / "study"), "--variants", "rgb,geosem,plain", "--seeds", "0,1"])
    s = runner.Study(a)
    commands = []
    monkeypatch.setattr(s, "run", lambda stage, cmd: commands.append(cmd))
    s.train()
    runs = tmp_path / "study" / "runs"
    reused = {cmd[cmd.index("--out") + 1]: cmd[cmd.index("--autoencoder") + 1] if "--autoencoder" in cmd else None
              for cmd in commands}
    assert list(reused) == [str(runs / r) for r in ("rgb-s0", "rgb-s1", "geosem-s0", "geosem-s1", "plain-s0", "plain-s1")]
    assert reused[str(runs / "rgb-s0")] is None and reused[str(runs / "rgb-s1")] is None  # they train stage 1
    for variant in ("geosem", "plain"):
        for seed in (0, 1):
            assert reused[str(runs / f"{variant}-s{seed}")] == str(runs / f"rgb-s{seed}")


def test_report_gives_every_seed_the_failure_reasons_and_what_would_resolve_each_difference(tmp_path):
    out = tmp_path / "study"
    a = _parse(["--out", str(out), "--results", str(tmp_path / "r.md"), "--tasks", "easy-pick",
                           "--variants", "rgb,geosem", "--seeds", "0,1"])
    s = runner.Study(a)
    base = {("rgb", 0): 4, ("rgb", 1): 6, ("geosem", 0): 7, ("geosem", 1): 9}  # successes of 10 base episodes
    records = []
    for (variant, seed), k in base.items():
        label = str(out / "runs" / f"{variant}-s{seed}")
        for scene in ("base", "b1"):
            for i in range(10):
                ok = scene == "base" and i < k
                reason = None if ok else ("missed grasp" if i % 2 else "timeout")
                records.append({"policy": label, "task": "easy-pick", "variant": scene, "index": i, "success": ok,
                                "reason": reason, "failure": None if ok else "step limit reached"})
    (out / "eval").mkdir(parents=True)
    (out / "eval" / "eval_info.json").write_text(json.dumps({"episodes": records}))
    text = render_report(s)
    # Table E: each seed's base success, their mean and sample sd (rgb 40, 60: sd 14.1; geosem 70, 90).
    assert "| rgb | 40.0 (4/10) | 60.0 (6/10) | 50.0 | 14.1 |" in text
    assert "| geosem | 70.0 (7/10) | 90.0 (9/10) | 80.0 | 14.1 |" in text
    # Failure reasons counted per variant from the episodes' classified reasons, over all cells.
    expected = {v: {"missed grasp": 0, "timeout": 0} for v in ("rgb", "geosem")}
    for r in records:
        if not r["success"]:
            expected["rgb" if "rgb-s" in r["policy"] else "geosem"][r["reason"]] += 1
    assert "| variant | episodes | successes | missed grasp | timeout |" in text
    assert f"| rgb | 40 | 10 | {expected['rgb']['missed grasp']} | {expected['rgb']['timeout']} |" in text
    assert f"| geosem | 40 | 16 | {expected['geosem']['missed grasp']} | {expected['geosem']['timeout']} |" in text
    # What it would take: the two-proportion sample size, 50% vs 80%:
    # (1.96 sqrt(2 .65 .35) + 0.8416 sqrt(.25 + .16))^2 / 0.3^2 = 38.5 -> 39 per arm, and the seeds
    # at the observed spread, (1.96 + 0.8416)^2 (0.02 + 0.02) / 0.3^2 = 3.5 -> 4.
    assert stats.episodes_needed(0.5, 0.8) == 39
    assert stats.episodes_needed(0.5, 0.6) > stats.episodes_needed(0.5, 0.7) > 39
    assert stats.episodes_needed(0.5, 0.5) is None
    line = next(x for x in text.splitlines() if x.startswith("- geosem vs rgb, base scenes"))
    assert "+30.0 points" in line and "about 39 base episodes per policy (we ran 20 and 20)" in line
    assert "about 4 training seeds per variant (we ran 2 and 2)" in line


def _through_geosem_train(cmd: list[str]):
    """The config `geosem train` would start from this command line (nothing trains)."""
    from model.training.runconfig import resolve_run_config

    got = []

    def train(out, data, variant, preset, file_config, overrides, recipe=None, **_):
        got.append(resolve_run_config(data, variant, preset, file_config, overrides, recipe=recipe))
        return SimpleNamespace(is_main=False)

    with mock.patch("model.training.train.train", train):
        result = CliRunner().invoke(app, cmd)
    assert result.exit_code == 0 and len(got) == 1, (result.exit_code, result.stderr)
    return got[0]


def test_every_new_run_trains_the_recipe_with_the_studys_knobs_on_top(tmp_path, monkeypatch):
    out = tmp_path / "study"
    (out / "runs" / "rgb-s0").mkdir(parents=True)  # the stage 1 that geosem-s0 reuses
    assert _parse([]).recipe == DEFAULT_RECIPE and _parse([]).overrides == O.DEFAULT_OVERRIDES
    data = [str(out / "data" / f"{t}.hdf5") for t in ("easy-pick", "multi-pick")]
    for recipe in RECIPES:
        a = _parse(["--out", str(out), "--tasks", "easy-pick,multi-pick", "--variants", "rgb,geosem",
                    "--recipe", recipe])
        s = runner.Study(a)
        commands = []
        monkeypatch.setattr(s, "run", lambda stage, cmd: commands.append(cmd))
        s.train()
        assert commands[1] == ["train", *data, "--variant", "geosem", "--preset", "tiny", "--recipe", recipe,
                               "--seed", "0", "--out", str(out / "runs" / "geosem-s0"), "--no-progress", "--overwrite",
                               "--autoencoder", str(out / "runs" / "rgb-s0"), "--steps", "1000", "--batch-size", "32",
                               "image_size=64", "aux_size=[32,64]", "grad_conflict_every=50"]
        for cmd in commands:  # what `geosem train` makes of them
            cfg = _through_geosem_train(cmd)
            assert cfg.recipe == recipe and cfg.train.steps == 1000 and cfg.train.batch_size == 32  # the study's win
            assert tuple(cfg.model.image_size) == (64, 64) and cfg.train.grad_conflict_every == 50
            assert cfg.model.pixel_relative == (recipe != "paper")  # the recipe's own choices stay
        assert f" --preset tiny --recipe {recipe} " in O.reproduce_command(a)
        assert _parse(O.reproduce_command(a).split()[2:]).recipe == recipe
    (out / "runs" / "geosem-s0" / "checkpoints" / "last").mkdir(parents=True)  # begun: resumed with its own config
    (out / "runs" / "rgb-s0" / "export").mkdir(parents=True)
    (out / "runs" / "rgb-s0" / "export" / "config.json").write_text("{}")  # finished: skipped
    commands.clear()
    s.train()
    assert commands == [["train", *data, "--out", str(out / "runs" / "geosem-s0"), "--resume", "--no-progress"]]
    assert "Invalid value for '--recipe'" in _refused(["--recipe", "latent"])  # the choices are the registry's
    with pytest.raises(ValueError, match=f"expected one of {', '.join(RECIPES)}"):
        O.StudyOptions(recipe="latent")


def test_demo_counts_per_task_reach_collection_and_the_reproduction_command(tmp_path, monkeypatch):
    tasks = ("easy-pick", "multi-pick", "multi-goal")
    assert O.parse_demos("50", tasks) == dict.fromkeys(tasks, 50)
    assert O.parse_demos("200,multi-pick=1000", tasks) == {"easy-pick": 200, "multi-pick": 1000,
                                                                   "multi-goal": 200}
    for bad, words in (("200,pick=5", "not one of the study's tasks"), ("multi-pick=1000", "no count for easy-pick"),
                       ("0", "positive whole counts"), ("multi-pick=x,5", "positive whole counts")):
        with pytest.raises(ValueError, match=words):
            O.parse_demos(bad, tasks)
    a = _parse(["--out", str(tmp_path / "study"), "--tasks", ",".join(tasks), "--demos", "200,multi-pick=1000"])
    s = runner.Study(a)
    commands = []
    monkeypatch.setattr(s, "run", lambda stage, cmd: commands.append(cmd))
    s.collect()
    assert [(c[1], c[c.index("--episodes") + 1]) for c in commands] == [("easy-pick", "200"), ("multi-pick", "1000"),
                                                                         ("multi-goal", "200")]
    assert "--demos 200,multi-pick=1000 " in O.reproduce_command(a)
    assert _parse(O.reproduce_command(a).split()[2:]).demos == a.demos  # the command round-trips
    assert "not one of the study's tasks" in _refused(["--demos", "200,pick=5"])


def test_shifted_scenes_get_their_own_episode_count_and_the_report_reads_both_calls(tmp_path, monkeypatch):
    out = tmp_path / "study"
    a = _parse(["--out", str(out), "--results", str(tmp_path / "r.md"), "--tasks", "easy-pick",
                           "--variants", "rgb,geosem", "--eval-episodes", "10", "--shifted-episodes", "4"])
    s = runner.Study(a)
    commands = []
    monkeypatch.setattr(s, "run", lambda stage, cmd: commands.append(cmd))
    s.evaluate()
    calls = [(c[c.index("--scene") + 1], c[c.index("--episodes") + 1], c[c.index("--out") + 1]) for c in commands]
    assert calls == [("base", "10", str(out / "eval")), ("b1,b2,d", "4", str(out / "eval-shifted"))]
    for folder, scenes, n in (("eval", ("base",), 10), ("eval-shifted", ("b1", "b2", "d"), 4)):
        records = [{"policy": str(out / "runs" / f"{v}-s0"), "task": "easy-pick", "variant": scene, "index": i,
                    "success": v == "geosem" and scene == "base", "reason": None}
                   for v in ("rgb", "geosem") for scene in scenes for i in range(n)]
        (out / folder).mkdir(parents=True)
        (out / folder / "eval_info.json").write_text(json.dumps({"episodes": records}))
    text = render_report(s)
    assert "10 episodes per task x scene cell (base); 4 episodes per task x scene cell (b1, b2, d)" in text
    # geosem: 10/10 on base, 0/12 on the shifted cells -> 10/22 over all cells
    assert "| geosem | v | v | v | 100.0 [" in text and "| 45.5 [" in text
    row = next(line for line in text.splitlines() if line.startswith("| easy-pick-b2 |"))
    assert "0.0 [0.0, 49.0]" in row  # 0 of 4
    assert "--shifted-episodes 4" in O.reproduce_command(a)
    same = runner.Study(_parse(["--out", str(out), "--eval-episodes", "10", "--shifted-episodes", "10"]))
    assert [g[2] for g in same.eval_groups()] == [out / "eval"]  # one call when the counts agree


FAKE_GEOSEM = """
import json, signal, sys, time
from pathlib import Path
args = sys.argv[1:]
here = Path(sys.argv[0]).parent
(here / "calls.jsonl").open("a").write(json.dumps(args) + "\\n")
def stop(*_):
    (here / "terminated.jsonl").open("a").write(json.dumps(args) + "\\n")
    sys.exit(130)
signal.signal(signal.SIGTERM, stop)
if args[0] == "train":  # honours --for-minutes like geosem train: stops at the first step after it
    time.sleep(min(float(args[args.index("--for-minutes") + 1]) * 60 + 0.2, 30) if "--for-minutes" in args else 0)
elif args[0] == "collect":
    sys.exit(3)
else:
    time.sleep(float(args[1]))
"""


@pytest.fixture()
def fake_geosem(tmp_path, monkeypatch):
    """A stand-in `geosem` that logs its calls: train honours --for-minutes, `eval N` runs N
    seconds (a SIGTERM is logged), collect fails with exit code 3. Returns (calls, terminated)."""
    fake = tmp_path / "bin" / "geosem.py"
    fake.parent.mkdir()
    fake.write_text(FAKE_GEOSEM)
    monkeypatch.setattr(runner, "geosem_exe", lambda: [sys.executable, str(fake)])

    def log(name):
        path = fake.with_name(name)
        return lambda: [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []

    return log("calls.jsonl"), log("terminated.jsonl")


def test_a_sitting_ends_at_its_hours_and_the_same_command_continues(tmp_path, monkeypatch, fake_geosem):
    calls, terminated = fake_geosem
    out = tmp_path / "study"
    runner.Study(_parse(["--out", str(out)])).run("eval", ["eval", "0"])  # an earlier sitting, no limit
    assert json.loads((out / "stages.json").read_text())["eval"]["commands"] == ["geosem eval 0"]
    s = runner.Study(_parse(["--out", str(out), "--hours", str(1.0 / 3600)]))  # one second
    assert s.stages["eval"]["commands"] == ["geosem eval 0"]  # this sitting continues the bookkeeping
    with pytest.raises(runner.PartOver):
        s.run("eval", ["eval", "60"])  # stopped by SIGTERM when the second is up
    assert terminated() == [["eval", "60"]] and calls() == [["eval", "0"], ["eval", "60"]]
    assert s.stages["eval"]["commands"] == ["geosem eval 0", "geosem eval 60"]  # the stopped one is recorded too
    assert json.loads((out / "stages.json").read_text()) == s.stages  # on disk before the sitting ends
    with pytest.raises(runner.PartOver):
        s.run("train", ["train", "x"])  # nothing starts once the time is spent
    assert len(calls()) == 2 and "train" not in s.stages
    s2 = runner.Study(_parse(["--out", str(out), "--hours", str(2.0 / 3600)]))
    assert s2.stages == s.stages  # the next sitting's bookkeeping continues this one's
    with pytest.raises(runner.PartOver):
        s2.run("train", ["train", "x"])  # told the time left, it stops at it
    last = calls()[-1]
    assert last[:2] == ["train", "x"] and last[2] == "--for-minutes" and 0 < float(last[3]) <= 2.06 / 60  # rounded up to 0.001 min
    assert terminated() == [["eval", "60"]]  # a training run stops by itself, at a step
    assert s2.stages["train"]["commands"] == ["geosem train x"]  # the limit is not part of the recorded command
    assert s2.stages["eval"] == s.stages["eval"]
    monkeypatch.setattr(runner.Study, "collect", lambda self: (_ for _ in ()).throw(runner.PartOver()))
    result = CliRunner().invoke(app, ["study", "--out", str(out), "--hours", "1", "--stage", "collect"])
    assert result.exit_code == runner.PART_OVER_EXIT == 75 and "run the same command again" in result.stdout


def test_a_failed_command_stops_the_study_in_one_line_and_a_rerun_tries_it_again(tmp_path, fake_geosem):
    calls, _ = fake_geosem
    out = tmp_path / "study"
    argv = ["study", "--out", str(out), "--tasks", "easy-pick,multi-pick", "--stage", "collect"]
    for attempt in (1, 2):
        result = CliRunner().invoke(app, argv)
        assert result.exit_code == 1 and "Traceback" not in result.stdout + result.stderr
        assert result.stderr.strip().splitlines() == [
            f"error: the study stopped: `geosem collect easy-pick --episodes 50 --workers 2 --seed 0 --resolution 64 "
            f"--out {out / 'data' / 'easy-pick.hdf5'}` exited with code 3 (its output is above)"]
        assert [c[:2] for c in calls()] == [["collect", "easy-pick"]] * attempt  # the next task never starts
    assert json.loads((out / "stages.json").read_text())["collect"]["commands"] == [
        f"geosem collect easy-pick --episodes 50 --workers 2 --seed 0 --resolution 64 --out {out / 'data' / 'easy-pick.hdf5'}"]


def test_an_alternative_trains_geosem_at_the_first_seed_and_is_read_against_the_default(tmp_path,
                                                                                        monkeypatch):
    out = tmp_path / "study"
    argv = ["--out", str(out), "--results", str(tmp_path / "r.md"), "--tasks", "easy-pick", "--variants",
            "rgb,geosem", "--seeds", "0,1", "--dense-gate", "none", "--alternative",
            "gate-linear:dense.gate=linear,dense.taps=[1,3]"]
    a = _parse(argv)
    assert a.alternatives == (("gate-linear", ("dense.gate=linear", "dense.taps=[1,3]")),)
    s = runner.Study(a)
    assert [(arm, seed) for arm, seed, _ in s.runs()] == [("rgb", 0), ("rgb", 1), ("geosem", 0), ("geosem", 1),
                                                          ("geosem-gate-linear", 0)]
    commands = []
    monkeypatch.setattr(s, "run", lambda stage, cmd: commands.append(cmd))
    s.train()
    alt = commands[-1]
    assert alt[alt.index("--variant") + 1] == "geosem" and alt[alt.index("--seed") + 1] == "0"
    assert alt[alt.index("--autoencoder") + 1] == str(out / "runs" / "rgb-s0")  # the seed's one stage 1
    assert alt[-2:] == ["dense.gate=linear", "dense.taps=[1,3]"] and "dense.gate=none" in alt  # the alternative wins
    assert "dense.gate=linear" not in commands[2]  # the default geosem keeps the study's choice
    assert "--alternative 'gate-linear:dense.gate=linear,dense.taps=[1,3]'" in O.reproduce_command(a)
    assert " --dense-gate none " in O.reproduce_command(a)
    assert _parse(shlex.split(O.reproduce_command(a))[2:]).alternatives == a.alternatives

    base = {("rgb", 0): 4, ("rgb", 1): 6, ("geosem", 0): 5, ("geosem", 1): 9, ("geosem-gate-linear", 0): 9}
    records = [{"policy": str(out / "runs" / f"{arm}-s{seed}"), "task": "easy-pick", "variant": "base", "index": i,
                "success": i < k, "reason": None if i < k else "timeout"}
               for (arm, seed), k in base.items() for i in range(10)]
    (out / "eval").mkdir(parents=True)
    (out / "eval" / "eval_info.json").write_text(json.dumps({"episodes": records}))
    (out / "probe").mkdir(parents=True)
    probe = {"checkpoints": [{"name": str(out / "runs" / name), "figure_layer": 2, "layers": {"2": _probe_layer(r, k)}}
                             for name, r, k in (("rgb-s0", 0.4, 0.6), ("rgb-s1", 0.6, 0.8), ("geosem-s0", 0.3, 0.7),
                                                ("geosem-s1", 0.3, 0.9), ("geosem-gate-linear-s0", 0.2, 0.5))]}
    (out / "probe" / "probe.json").write_text(json.dumps(probe))
    text = render_report(s)
    assert "| geosem-gate-linear | v | v | v | 90.0 [" in text  # Table A: its own row
    assert "- Alternative `geosem-gate-linear`: geosem with `dense.gate=linear` `dense.taps=[1,3]`, seed 0" in text
    # against the default at the same seed (5/10 -> 9/10), not against the pooled seeds (14/20)
    line = next(x for x in text.splitlines() if "geosem-gate-linear vs geosem at seed 0" in x and "base scenes" in x)
    assert "+40.0 points" in line
    assert any(x.startswith("- geosem-gate-linear vs geosem, base scenes:") for x in text.splitlines())
    # probes: every arm's mean and sd over its seeds (rgb AbsRel 0.4, 0.6 -> 0.500 +- 0.141)
    assert "| rgb | 2 | 0.500 +- 0.141 |" in text and "| geosem-gate-linear | 1 | 0.200 (one seed) |" in text
    assert "means over 2 seeds" in text and "AbsRel 0.300 vs rgb 0.500 (sd 0.000 / 0.141) (better)" in text
    for bad, words in ((["--alternative", "nocolon"], "wants NAME:KEY=VALUE"),
                       (["--alternative", "x:notakeyvalue"], "give its config overrides as KEY=VALUE"),
                       (["--variants", "rgb", "--alternative", "x:a=1"], "which --variants (rgb) leaves out"),
                       (["--alternative", "x:a=1", "--alternative", "x:b=2"], "names must differ")):
        assert words in _refused(bad)


def test_a_run_trained_in_several_sittings_reports_their_summed_wall_time(tmp_path):
    run = tmp_path / "geosem-s0"
    _run_folder(run, 32, 64.0)  # one sitting of 600 s
    with (run / "metrics.jsonl").open("a") as f:
        f.write("\n" + json.dumps({"stage": "summary", "wall_s": 300.0}))  # the resumed sitting
    cost = outputs.train_cost(run)
    assert cost["wall_s"] == 900.0 and cost["samples_per_s"] == 64.0 and cost["step_ms"] == 500.0
