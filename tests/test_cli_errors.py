"""Every bad input a user can give `geosem`, as one table: each case exits 2 with exactly one line
on stderr (no progress bar, no library's loading message), no traceback anywhere, and no file
left behind. Output paths are refused before any work starts; the datasets and the checkpoint
the cases read are real files in the real layouts (tests/fakes.py), made in a second."""

from __future__ import annotations

import json
import os
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fakes import flip_a_chunk, write_checkpoint, write_dataset
from geosem_cli.main import app

UNWRITABLE = "/proc/geosem-cannot-write-here"  # exists as a folder, takes no new file, even as root

# (command line, a fragment of the one error line). {name} is a file or folder of the workspace.
CASES = [
    # --- the command itself, and click's own parsing (one line too) ---
    ("bogus", "No such command 'bogus'"),
    ("dataset bogus {data}", "No such command 'bogus'"),
    ("collect --episodes", "requires an argument"),
    # --- collect ---
    ("collect", "name a task"),
    ("collect fly-away --out x.hdf5", "unknown task"),
    ("collect pick-everything --out x.hdf5", "expected one of easy-pick, multi-pick, multi-goal, pick-pour"),
    ("collect easy-pick --out x.hdf5 --scene b9", "unknown scene 'b9'; expected one of base, b1, b2, d"),
    ("collect easy-pick --out x.hdf5 --workers -1", "workers (-1) must be positive"),
    ("collect easy-pick --out x.hdf5 --resolution 0", "resolution (0) must be between"),
    ("collect easy-pick", "--out is required"),
    ("collect easy-pick --out {dir}", "is a directory"),
    ("collect easy-pick --out " + UNWRITABLE + ".hdf5", "does not take new files"),
    ("collect easy-pick --out {txt}/x.hdf5", "is a file, not a directory"),
    ("collect easy-pick --out missing/x.hdf5", "the directory missing does not exist"),
    ("collect easy-pick --out x.hdf5 --episodes 0", "episodes (0) must be positive"),
    ("collect easy-pick --out x.hdf5 --episodes -3", "episodes (-3) must be positive"),
    ("collect easy-pick --out x.hdf5 --workers 0", "workers (0) must be positive"),
    ("collect easy-pick --out x.hdf5 --resolution 8", "resolution (8) must be between 16 and 512"),
    ("collect easy-pick --out x.hdf5 --resolution 10000", "resolution (10000) must be between"),
    ("collect easy-pick --out x.hdf5 --scene z", "unknown scene"),
    ("collect easy-pick --out x.hdf5 --overwrite --append", "exclude each other"),
    ("collect easy-pick --out {data}", "already exists"),
    ("collect easy-pick --out x.hdf5 --append", "--append needs an existing dataset"),
    ("collect easy-pick --out {txt} --append", "not a readable HDF5 file"),
    ("collect easy-pick --out {d24} --append --resolution 16", "has resolution [24, 24]"),
    ("collect easy-pick --out {nohdf} --append", "not a readable HDF5 file"),
    ("collect easy-pick --out {v1} --append --resolution 16", "schema version 1"),
    ("collect easy-pick --out x.hdf5 --episodes abc", "Invalid value for '--episodes'"),
    ("collect easy-pick --out x.hdf5 --workers x", "Invalid value for '--workers'"),
    ("collect easy-pick --out x.hdf5 --resolution 1.5", "Invalid value for '--resolution'"),
    ("collect easy-pick --out x.hdf5 --bogus", "No such option: --bogus"),
    # --- dataset info / check / view ---
    ("dataset info missing.hdf5", "does not exist"),
    ("dataset info {dir}", "is a directory; expected a file"),
    ("dataset info {txt}", "not a readable HDF5 file"),
    ("dataset info {empty}", "not a readable HDF5 file"),
    ("dataset info {nodata}", "has no /data group"),
    ("dataset info {incomplete}", "missing attributes ['total_steps']"),
    ("dataset info {noeps}", "holds no episodes"),
    ("dataset info {v9}", "schema version 9"),
    ("dataset info {classes}", "class table"),
    ("dataset info {noaction}", "lacks actions, dones or obs"),
    ("dataset info {shortaction}", "demo_0/actions has shape"),
    ("dataset info {flatdepth}", "third_depth has shape"),
    ("dataset info {flipseg}", "cannot be read"),
    ("dataset info {data} --instructions abc", "Invalid value for '--instructions'"),
    ("dataset check {flip}", "has 1 damaged chunk"),
    ("dataset check missing.hdf5", "does not exist"),
    ("dataset check {dir}", "is a directory"),
    ("dataset check {txt}", "not a readable HDF5 file"),
    ("dataset check {noeps}", "holds no episodes"),
    ("dataset view {data} --rrd x.txt", "--rrd must name a .rrd file"),
    ("dataset view {data}", "Missing option '--rrd'"),
    ("dataset view {data} --rrd missing/x.rrd", "the directory missing does not exist"),
    ("dataset view {data} --rrd " + UNWRITABLE + ".rrd", "does not take new files"),
    ("dataset view {data} --rrd {txt}/x.rrd", "is a file, not a directory"),
    ("dataset view {data} --rrd {rrddir}", "is a directory"),
    ("dataset view {data} --episode 99 --rrd a.rrd", "--episode must be between 0 and 2"),
    ("dataset view {data} --episode -1 --rrd a.rrd", "--episode must be between 0 and 2"),
    ("dataset view {flip} --episode 1 --rrd a.rrd", "demo_1 cannot be read"),
    ("dataset view missing.hdf5 --rrd a.rrd", "does not exist"),
    ("dataset view {dir} --rrd a.rrd", "is a directory; expected a file"),
    ("dataset view {txt} --rrd a.rrd", "not a readable HDF5 file"),
    ("dataset view {data} --episode x --rrd a.rrd", "Invalid value for '--episode'"),
    # --- train ---
    ("train --out r", "no dataset given"),
    ("train missing.hdf5 --out r", "does not exist"),
    ("train a=b.hdf5 --out r", "a=b.hdf5 does not exist"),
    ("train {data} --out r lr=abc", "lr='abc' must be a number"),
    ("train {data} --out r lr=", "lr='' must be a number"),
    ("train {data} --out r steps=abc", "steps='abc' must be an integer"),
    ("train {data} --out r depth=[1,2]", "depth=[1, 2] must be an integer"),
    ("train {data} --out r bogus=1", "unknown config key 'bogus'"),
    ("train {data} --out r learning_rate=1", "unknown config key 'learning_rate'"),
    ("train {data} --out r batch_size=0", "batch_size (0) must be >= 1"),
    ("train {data} {hz20} --out r", "has control_hz 20.0"),
    ("train {data} --out r train.bogus=1", "unknown config key 'train.bogus'"),
    ("train {data} --out r model.autoencoder.bogus=3", "has no field 'bogus'"),
    ("train {data} --out r bogus.key=1", "unknown config key 'bogus.key'"),
    ("train {data} --out r lr=-1", "must be > 0"),
    ("train {data} --out r steps=0", "steps (0) must be >= 1"),
    ("train {data} --out r image_size=[1,2,3]", "image_size=[1, 2, 3] must be"),
    ("train {data} --out r num_threads=abc", "num_threads='abc' must be an integer"),
    ("train {data} --out r betas=[2,0.9]", "betas"),
    ("train {data} --out r val_fraction=1.5", "val_fraction (1.5) must be in [0, 1)"),
    ("train {data} --out r ema_decay=1", "ema_decay (1) must be in [0, 1)"),
    ("train {data} --out r --steps 0", "steps (0) must be >= 1"),
    ("train {data} --out r --batch-size 0", "batch_size (0) must be >= 1"),
    ("train {data} --out r --ae-steps -1", "ae_steps (-1) must be >= 0"),
    ("train {data} --out r --for-minutes 0", "--for-minutes must be a positive number of minutes"),
    ("train {data} --out r --variant bogus", "Invalid value for '--variant'"),
    ("train {data} --out r --preset huge", "Invalid value for '--preset'"),
    ("train {data} --out r --steps abc", "Invalid value for '--steps'"),
    ("train {data} --out r --device cuda", "needs a CUDA GPU"),
    ("train {data} --out r --device cuda:3", "needs a CUDA GPU"),
    ("train {data} --out r --device tpu", "device"),
    ("train {data} --out {txt}", "is a file; expected a folder"),
    ("train {data} --out " + UNWRITABLE, "does not take new files"),
    ("train {data} --out {txt}/r", "is a file, not a directory"),
    ("train {data} --out r --resume --overwrite", "contradict each other"),
    ("train --out r --resume", "nothing to resume"),
    ("train {data} --out {run}", "already exists; use --resume"),
    ("train {data} --out {notrun} --overwrite", "is not a geosem run folder"),
    ("train {data} --out r --config missing.json", "cannot read the config file"),
    ("train {data} --out r --config {badjson}", "cannot read the config file"),
    ("train {data} --out r --config {listjson}", "must hold a JSON object"),
    ("train {data} --out r --config {sectionjson}", "train section must be a JSON object"),
    ("train {txt} --out r", "not a readable HDF5 file"),
    ("train {dir} --out r", "is a directory; expected a file"),
    ("train {data} {d24} --out r", "resolution"),
    ("train {nodepth} --out r --variant geo", "has no depth observations"),
    ("train {data} --out r --autoencoder missing", "is not a folder"),
    ("train {data} --out r --autoencoder {dir}", "has no autoencoder.safetensors"),
    ("train {data} --out r --bogus", "No such option: --bogus"),
    ("train {data} --out r --grad-surgery mgda", "Invalid value for '--grad-surgery'"),
    ("train {data} --out r --grad-conflict-every -1", "grad_conflict_every (-1) must be >= 0"),
    ("train {data} --out r --grad-conflict-every x", "Invalid value for '--grad-conflict-every'"),
    ("train {data} --out r grad_surgery=mgda", "grad_surgery ('mgda') must be one of none, pcgrad"),
    ("train {data} --out r --variant plain --grad-surgery pcgrad", "needs two or more objectives"),
    # --- inspect ---
    ("inspect", "Missing argument 'run'"),
    ("inspect missing", "missing does not exist; expected a run folder"),
    ("inspect {txt}", "is a file; expected a run folder"),
    ("inspect {dir}", "is not a geosem run folder"),
    ("inspect {run}", "has no gradient-conflict records"),
    ("inspect {nogc}", "has no gradient-conflict records"),
    ("inspect {gcrun} --out x.txt", "--out must name a .png file"),
    ("inspect {gcrun} --out missing/x.png", "the directory missing does not exist"),
    ("inspect {gcrun} --out " + UNWRITABLE + ".png", "does not take new files"),
    # --- eval ---
    ("eval --task easy-pick", "nothing to evaluate"),
    ("eval --policy bogus --task easy-pick", "--policy must be 'expert'"),
    ("eval --policy expert", "Missing option '--task'"),
    ("eval --policy expert --task fly-away", "unknown task"),
    ("eval --policy expert --task ''", "at least one task is needed"),
    ("eval --policy expert --task easy-pick --scene z", "unknown scene"),
    ("eval --policy expert --task easy-pick --episodes 0", "episodes (0) must be >= 1"),
    ("eval --policy expert --task easy-pick --episodes abc", "Invalid value for '--episodes'"),
    ("eval --policy expert --task easy-pick --workers 0", "workers (0) must be >= 1"),
    ("eval --policy expert --task easy-pick --n-action-steps 0", "n_action_steps (0) must be >= 1"),
    ("eval --policy expert --task easy-pick --videos 2", "--videos needs --out"),
    ("eval --policy expert --task easy-pick --videos -1 --out e", "videos (-1) must be >= 0"),
    ("eval --policy expert --task easy-pick --resolution 8", "resolution (8) must be between"),
    ("eval --policy expert --task easy-pick --max-steps 0", "max_steps (0) must be >= 1"),
    ("eval --policy expert --task easy-pick --threads 0", "--threads must be >= 1"),
    ("eval --policy expert --task easy-pick --out {txt}", "is a file; expected a folder"),
    ("eval --policy expert --task easy-pick --out " + UNWRITABLE, "does not take new files"),
    ("eval --policy expert --task easy-pick --out {txt}/e", "is a file, not a directory"),
    ("eval --policy expert --task easy-pick --out {evbad}", "not readable JSON"),
    ("eval --policy expert --task easy-pick --out {evproto}", "another protocol (seed=7 there but 0 now)"),
    ("eval --policy expert --task easy-pick --out {evversion}", "format version 9"),
    ("eval {run} --task easy-pick --out {evchanged}", "is not the one"),
    ("eval {run} --task easy-pick --out {evold}", "without a fingerprint"),
    ("eval missing --task easy-pick", "does not exist"),
    ("eval {partial} --task easy-pick", "whose save was cut short"),
    ("eval {txt} --task easy-pick", "is a file; expected a run folder"),
    ("eval {dir} --task easy-pick", "is neither a run folder"),
    ("eval {run} --task easy-pick --device cuda", "needs a CUDA GPU"),
    ("eval {run} --task easy-pick --device bogus", "device"),
    ("eval {run} --task easy-pick --resolution 24", "--resolution 24 differs from the checkpoint's 16"),
    ("eval {run} {run24} --task easy-pick", "different resolutions [16, 24]"),
    ("eval {run} --task easy-pick --n-action-steps 999", "999"),
    ("eval {run} --task fly-away", "unknown task"),
    ("eval {run} --task easy-pick --episodes 0", "episodes (0) must be >= 1"),
    # --- probe ---
    ("probe {run} --data {d24} --out p", "was trained on 16x16 images"),
    ("probe {run} --data missing.hdf5 --out p", "does not exist"),
    ("probe {run} --data {dir} --out p", "is a directory; expected a file"),
    ("probe {run} --data {data} --out {txt}", "is a file; expected a folder"),
    ("probe {run} --data {data} --out " + UNWRITABLE, "does not take new files"),
    ("probe {run} --data {data} --out {txt}/p", "is a file, not a directory"),
    ("probe missing --data {data} --out p", "does not exist"),
    ("probe {partial} --data {data} --out p", "whose save was cut short"),
    ("probe {run} --data {data} --out p --layer abc", "--layer must be a block index"),
    ("probe {run} --data {data} --out p --layer mid", "'middle' or 'all', got 'mid'"),
    ("probe {run} --data {data} --out p --layer 99", "layer 99 is out of range"),
    ("probe {run} --data {data} --out p --samples 1", "samples (1) must be >= 2"),
    ("probe {run} --data {data} --out p --heldout 1.5", "heldout_fraction (1.5) must be in (0, 1)"),
    ("probe {run} --data {data} --out p --probe bogus", "bogus"),
    ("probe {run} --data {data} --out p --depth-height 2", "height (2) must be >= 4"),
    ("probe {run} --data {data} --out p --embed bogus", "bogus"),
    ("probe {run} --data {data} --out p --device cuda", "needs a CUDA GPU"),
    ("probe {run} --data {data} --out p --threads -1", "--threads must be >= 0"),
    ("probe {run} --data {data} --out p --cache {txt}", "is a file; expected a folder"),
    ("probe {run} --out p", "Missing option '--data'"),
    ("probe {run} --data {nodepthseg} --out p", "neither depth nor segmentation"),
    # --- deploy-sim ---
    ("deploy-sim --task easy-pick", "give exactly one of CHECKPOINT or --policy expert"),
    ("deploy-sim {run} --policy expert --task easy-pick", "give exactly one"),
    ("deploy-sim --policy bogus --task easy-pick", "--policy must be 'expert'"),
    ("deploy-sim --policy expert", "Missing option '--task'"),
    ("deploy-sim --policy expert --task fly-away", "unknown task"),
    ("deploy-sim --policy expert --task easy-pick --scene z", "unknown scene"),
    ("deploy-sim --policy expert --task easy-pick --n-action-steps 0", "--n-action-steps must be >= 1"),
    ("deploy-sim --policy expert --task easy-pick --threads 0", "--threads must be >= 1"),
    ("deploy-sim --policy expert --task easy-pick --max-steps 0", "--max-steps must be >= 1"),
    ("deploy-sim --policy expert --task easy-pick --resolution 8", "resolution (8) must be between"),
    ("deploy-sim --policy expert --task easy-pick --rrd x.txt", "--rrd must name a .rrd file"),
    ("deploy-sim --policy expert --task easy-pick --rrd " + UNWRITABLE + ".rrd", "does not take new files"),
    ("deploy-sim --policy expert --task easy-pick --rrd missing/x.rrd", "the directory missing does not exist"),
    ("deploy-sim --policy expert --task easy-pick --rrd {txt}/x.rrd", "is a file, not a directory"),
    ("deploy-sim --policy expert --task easy-pick --rrd {rrddir}", "is a directory"),
    ("deploy-sim missing --task easy-pick", "does not exist"),
    ("deploy-sim {partial} --task easy-pick", "whose save was cut short"),
    ("deploy-sim {run} --task easy-pick --device cuda", "needs a CUDA GPU"),
    ("deploy-sim {run} --task easy-pick --resolution 24", "--resolution 24 differs from the checkpoint's 16"),
    ("deploy-sim {run} --task easy-pick --n-action-steps 999", "999"),
    ("deploy-sim {dir} --task easy-pick", "is neither a run folder"),
    # --- disk/locks: an output another process is writing (its lock held, see `busy_outputs`) ---
    ("collect easy-pick --out {busydata}", "busy.hdf5 is being written by geosem collect (PID "),
    ("train {data} --out {busyrun}", "busyrun is being written by geosem train (PID "),
    ("train --out {busyrun} --resume", "busyrun is being written by geosem train (PID "),
    ("eval --policy expert --task easy-pick --out {busyeval}", "busyeval is being written by geosem eval (PID "),
]


def _edit(src: Path, dst: Path, change) -> Path:
    import h5py

    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        change(f)
    return dst


def _eval_info(folder: Path, seed: int = 0, resolution: int = 96, policies=None, version: int = 1) -> Path:
    folder.mkdir()
    protocol = {"seed": seed, "n_action_steps": None, "resolution": resolution, "max_steps": None}
    (folder / "eval_info.json").write_text(json.dumps({"version": version, "protocol": protocol,
                                                       "policies": policies or {}, "episodes": []}))
    return folder


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """The files the cases read, and an empty working directory for the relative paths."""
    import h5py
    import numpy as np

    ws = tmp_path_factory.mktemp("cli-errors")
    files = {"dir": ws / "folder", "txt": ws / "notes.txt", "empty": ws / "empty.hdf5", "nohdf": ws / "text.hdf5"}
    files["dir"].mkdir()
    files["txt"].write_text("not a dataset\n")
    files["empty"].write_bytes(b"")
    files["nohdf"].write_text("not HDF5 either\n")
    data = files["data"] = write_dataset(ws / "data.hdf5")
    files["d24"] = write_dataset(ws / "d24.hdf5", res=24)
    files["flip"] = flip_a_chunk(data, ws / "flip.hdf5")
    files["flipseg"] = flip_a_chunk(data, ws / "flipseg.hdf5", key="data/demo_0/obs/wrist_seg", chunk=1)
    with h5py.File(ws / "nodata.hdf5", "w") as f:
        f.create_group("other")
    files["nodata"] = ws / "nodata.hdf5"
    files["incomplete"] = _edit(data, ws / "incomplete.hdf5", lambda f: f["data"].attrs.__delitem__("total_steps"))

    def no_episodes(f):
        for name in list(f["data"]):
            del f["data"][name]

    files["noeps"] = _edit(data, ws / "noeps.hdf5", no_episodes)
    files["hz20"] = _edit(data, ws / "hz20.hdf5", lambda f: f["data"].attrs.__setitem__("control_hz", 20.0))
    files["v9"] = _edit(data, ws / "v9.hdf5", lambda f: f["data"].attrs.__setitem__("schema_version", 9))
    files["classes"] = _edit(data, ws / "classes.hdf5",
                             lambda f: f["data"].attrs.__setitem__("class_names", json.dumps(["a", "b"])))
    files["noaction"] = _edit(data, ws / "noaction.hdf5", lambda f: f["data/demo_1"].__delitem__("actions"))

    def short_actions(f):
        del f["data/demo_0/actions"]
        f["data/demo_0"].create_dataset("actions", data=np.zeros((2, 10), np.float32))

    files["shortaction"] = _edit(data, ws / "shortaction.hdf5", short_actions)

    def flat_depth(f):
        del f["data/demo_0/obs/third_depth"]
        f["data/demo_0/obs"].create_dataset("third_depth", data=np.zeros((6, 16, 16, 2), np.float32))

    files["flatdepth"] = _edit(data, ws / "flatdepth.hdf5", flat_depth)

    def drop(*modalities):
        def change(f):
            for name in f["data"]:
                for cam in ("third", "wrist"):
                    for m in modalities:
                        del f[f"data/{name}/obs/{cam}_{m}"]
        return change

    files["nodepth"] = _edit(data, ws / "nodepth.hdf5", drop("depth"))
    files["nodepthseg"] = _edit(data, ws / "nodepthseg.hdf5", drop("depth", "seg"))

    def version_1(f):
        f["data"].attrs["schema_version"] = 1

    files["v1"] = _edit(data, ws / "v1.hdf5", version_1)
    files["run"] = write_checkpoint(ws / "run", data)
    files["run24"] = write_checkpoint(ws / "run24", files["d24"])
    partial = ws / "run" / "checkpoints" / "step_0000001.partial"
    partial.mkdir()
    files["partial"] = partial
    files["notrun"] = ws / "notrun"
    files["notrun"].mkdir()
    (files["notrun"] / "thesis.tex").write_text("keep me\n")
    files["rrddir"] = ws / "rec.rrd"
    files["rrddir"].mkdir()
    files["badjson"] = ws / "bad.json"
    files["badjson"].write_text("{not json")
    files["listjson"] = ws / "list.json"
    files["listjson"].write_text("[1, 2]")
    files["sectionjson"] = ws / "section.json"
    files["sectionjson"].write_text(json.dumps({"train": 5}))
    files["evbad"] = ws / "evbad"
    files["evbad"].mkdir()
    (files["evbad"] / "eval_info.json").write_text("{not json")
    files["evproto"] = _eval_info(ws / "evproto", seed=7)
    files["evversion"] = _eval_info(ws / "evversion", version=9)
    run_path = str(files["run"].resolve())
    files["evchanged"] = _eval_info(ws / "evchanged", resolution=16, policies={
        str(files["run"]): {"kind": "checkpoint", "path": run_path, "fingerprint": "0123456789abcdef0123"}})
    files["evold"] = _eval_info(ws / "evold", resolution=16, policies={
        str(files["run"]): {"kind": "checkpoint", "path": run_path}})
    # run folders with metrics but no gradient-conflict record, and with one (geosem inspect)
    for name, lines in (("nogc", [{"stage": "wam", "step": 1, "loss": 1.0}]),
                        ("gcrun", [{"stage": "grad_conflict", "step": 1, "objectives": ["act", "rgb"],
                                    "trunk": {"norm": {"act": 1.0, "rgb": 1.0}, "cos": {"act-rgb": -0.5}},
                                    "blocks": [{"norm": {"act": 1.0, "rgb": 1.0}, "cos": {"act-rgb": -0.5}}]}])):
        files[name] = ws / name
        files[name].mkdir()
        (files[name] / "config.json").write_text("{}")
        (files[name] / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    cwd = ws / "cwd"
    cwd.mkdir()
    return ws, cwd, {k: str(v) for k, v in files.items()}


# --- disk/locks ---
HOLD = ("import sys; from geosem_common.outputs import OutputLock\n"
        "for path, command in zip(sys.argv[1::2], sys.argv[2::2]): OutputLock(path, command).acquire()\n"
        "print('held', flush=True); sys.stdin.read()")


@pytest.fixture(scope="module", autouse=True)
def busy_outputs(workspace):
    """Outputs of the workspace whose locks another live process holds, as a running collect,
    train and eval would (tests/test_faults_disk_locks.py runs the real two-writer cases)."""
    import subprocess
    import sys

    ws, _, files = workspace
    files.update(busydata=str(ws / "busy.hdf5"), busyrun=str(ws / "busyrun"), busyeval=str(ws / "busyeval"))
    args = [files["busydata"], "geosem collect", files["busyrun"], "geosem train", files["busyeval"], "geosem eval"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    holder = subprocess.Popen([sys.executable, "-c", HOLD, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              env=env)
    assert holder.stdout.readline().strip() == b"held"
    yield holder
    holder.stdin.close()
    holder.wait(10)


def _tree(root: Path) -> set[str]:
    out = set()
    for folder, dirs, names in os.walk(root):
        for n in dirs + names:
            out.add(os.path.relpath(os.path.join(folder, n), root))
    return out


def test_the_table_is_large_and_its_cases_distinct():
    assert len(CASES) >= 120
    assert len({c for c, _ in CASES}) == len(CASES)


def _reached(*args, **kwargs):
    raise RuntimeError("the work started: this input was not refused")


@pytest.fixture
def no_work(monkeypatch):
    """Where each command's real work starts: a case that gets there fails at once (instead of
    training or running episodes for minutes)."""
    import model.probe.report
    import model.training.train
    import sim.collect
    import sim.policy_server
    from geosem_cli import deploy_sim, eval as eval_cli

    monkeypatch.setattr(sim.collect, "_records", _reached)
    monkeypatch.setattr(model.training.train, "run", _reached)
    monkeypatch.setattr(eval_cli, "load_policies", _reached)
    monkeypatch.setattr(eval_cli, "evaluate", _reached)
    monkeypatch.setattr(model.probe.report, "_probe_checkpoint", _reached)
    monkeypatch.setattr(sim.policy_server.PolicyServer, "start", _reached)
    monkeypatch.setattr(deploy_sim, "run_deploy", _reached)


@pytest.mark.parametrize("line,expected", CASES, ids=[c for c, _ in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(workspace, monkeypatch, no_work, line, expected):
    ws, cwd, files = workspace
    monkeypatch.chdir(cwd)
    before = _tree(ws)
    result = CliRunner().invoke(app, shlex.split(line.format(**files)))
    err_lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr, result.exception)
    assert "Traceback" not in result.stdout + result.stderr
    assert len(err_lines) == 1 and err_lines[0].startswith("error: "), result.stderr
    assert expected in err_lines[0], err_lines[0]
    assert _tree(ws) == before, _tree(ws) ^ before
