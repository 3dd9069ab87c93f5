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
    ("eval --policy expert --task easy-pick --grasp-hold -1", "grasp_hold (-1.0) must be >= 0 m"),
    ("eval {run} --task easy-pick --grasp-hold 0.05", "has no waypoint head feeding its experts"),
    ("eval --policy expert --task easy-pick --grasp-hold 0.06 --grasp-hold-from 0.05", "must be beyond a grasp_hold > 0"),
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
    ("deploy-sim --policy expert --task easy-pick --grasp-hold -0.1", "--grasp-hold must be >= 0 m"),
    ("deploy-sim {run} --task easy-pick --grasp-hold 0.05", "has no waypoint head feeding its experts"),
    ("deploy-sim --policy expert --task easy-pick --grasp-hold-from 0.1", "must be beyond a --grasp-hold > 0"),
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
    # ==== integrity and bounds: every file these read is made by
    # integrity_files() below, so this block stands on its own ====
    # --- a checkpoint whose weights differ from the checksums saved with them ---
    ("eval {flipped} --task easy-pick", "has damaged weights: model.safetensors does not match the SHA-256"),
    ("eval {flippedexport} --task easy-pick", "has damaged weights: model.safetensors does not match"),
    ("eval {flippedae} --task easy-pick", "has damaged weights: autoencoder.safetensors does not match"),
    ("eval {badsums} --task easy-pick", "has a damaged checksums.json"),
    ("deploy-sim {flipped} --task easy-pick", "has damaged weights: model.safetensors does not match"),
    ("deploy-sim {flippedexport} --task easy-pick", "has damaged weights: model.safetensors"),
    ("probe {flipped} --data {data} --out p", "has damaged weights: model.safetensors does not match"),
    ("probe {run} {flippedexport} --data {data} --out p", "has damaged weights: model.safetensors"),
    # --- masks that list an episode the file does not hold; --episode I is demo_I ---
    ("dataset check {dangling}", "/mask/train lists demo_1, which the file does not hold"),
    ("dataset check {danglingvalid}", "/mask/valid lists demo_2, which the file does not hold"),
    ("dataset view {dangling} --episode 1 --rrd a.rrd", "has no demo_1 (removed after collection?)"),
    ("dataset view {dangling} --episode 3 --rrd a.rrd", "--episode must be between 0 and 2"),
    ("dataset view {danglingvalid} --episode 2 --rrd a.rrd", "--episode must be between 0 and 1"),
    ("collect easy-pick --out {dangling} --append --resolution 16", "lacks demo_1 among its episodes (removed after"),
    # --- a run folder whose config.json is damaged ---
    ("train --out {truncconfig} --resume", "config.json is damaged (Unterminated string starting at: line 3"),
    ("train {data} --out {truncconfig} --resume", "so the run cannot be resumed; copy the one its newest checkpoint"),
    ("train --out {truncnockpt} --resume", "the run has no checkpoint that keeps a copy"),
    ("train --out {listconfig} --resume", "does not hold a run config"),
    ("train --out {binconfig} --resume", "is damaged (not UTF-8 text)"),
    # --- numeric overrides: finite, in range ---
    ("train {data} --out r lr=1e999", "lr=inf must be a finite number"),
    ("train {data} --out r lr=Infinity", "lr=inf must be a finite number"),
    ("train {data} --out r lr=-Infinity", "lr=-inf must be a finite number"),
    ("train {data} --out r train.lr=NaN", "train.lr=nan must be a finite number"),
    ("train {data} --out r ae_lr=1e999", "ae_lr=inf must be a finite number"),
    ("train {data} --out r weight_decay=1e400", "weight_decay=inf must be a finite number"),
    ("train {data} --out r weight_decay=-0.1", "weight_decay (-0.1) must be >= 0"),
    ("train {data} --out r grad_clip=Infinity", "grad_clip=inf must be a finite number"),
    ("train {data} --out r betas=[0.9,1e999]", "betas=[0.9, inf] must hold finite numbers"),
    ("train {data} --out r ae_weight_gain=1e999", "ae_weight_gain=inf must be a finite number"),
    ("train {data} --out r loss.rgb=1e999", "loss.rgb=inf must be a finite number"),
    ("train {data} --out r flow.video_shift=Infinity", "flow.video_shift=inf must be a finite number"),
    ("train {data} --out r pixel_waypoints=1e999", "pixel_waypoints=inf must be a finite number"),
    ("train {data} --out r steps=100000000000000000000", "steps=100000000000000000000 is out of range"),
    ("train {data} --out r batch_size=100000000000000000000", "batch_size=100000000000000000000 is out of range"),
    ("train {data} --out r image_size=[64,100000000000000000000]", "is out of range"),
    ("train {data} --out r seed=-1", "seed (-1) must be in [0, 2**32)"),
    ("train {data} --out r --seed 4294967296", "seed (4294967296) must be in [0, 2**32)"),
    ("train {data} --out r val_windows=0", "val_windows (0) must be >= 1"),
    ("train {data} --out r keep_checkpoints=-1", "keep_checkpoints (-1) must be >= 0"),
    ("train {data} --out r num_threads=-2", "num_threads (-2) must be >= 0"),
    ("train {data} --out r patch_size=0", "patch_size (0) must be positive"),
    ("train {data} --out r image_size=100000", "image_size (100000, 100000) must be between 1 and 4096 pixels"),
    ("train {data} --out r --recipe paper image_size=0", "image_size (0, 0) must be between 1 and 4096"),
    ("train {data} --out r aux_size=[0,0]", "aux_size (0, 0) must be between 1 and"),
    ("train {data} --out r --config {infconfig}", "train.lr=inf must be a finite number"),
    # --- paths over the file system's limits: one sentence, nothing created ---
    ("collect easy-pick --out {longname}.hdf5", "bytes long, more than the 231 a name may have"),
    ("collect easy-pick --out {longpath}/x.hdf5", "bytes long, over this system's limit of 4096"),
    ("collect easy-pick --out {longname}.hdf5 --append", "bytes long, more than the 231"),
    ("train {data} --out {longname}", "--out: the name aaaaaaaaaaaaaaaaaaaaaaaa...aaaaaaaa"),
    ("train {data} --out {longpath}", "with 128 more for the files written inside it"),
    ("train {data} --out r/{longname}/x", "the name aaaaaaaaaaaaaaaaaaaaaaaa"),
    ("eval --policy expert --task easy-pick --out {longname}", "bytes long, more than the 231"),
    ("eval --policy expert --task easy-pick --out {longpath}", "over this system's limit of 4096"),
    ("probe {run} --data {data} --out {longname}", "bytes long, more than the 231"),
    ("probe {run} --data {data} --out p --cache {longpath}", "over this system's limit of 4096"),
    ("dataset view {data} --rrd {longname}.rrd", "bytes long, more than the 231"),
    ("deploy-sim --policy expert --task easy-pick --rrd {longname}.rrd", "bytes long, more than the 231"),
    ("inspect {gcrun} --out {longname}.png", "bytes long, more than the 231"),
    ("dataset info {longname}.hdf5", "is too long for the file system (305 bytes, its longest name 305"),
    ("dataset check {longpath}/x.hdf5", "is too long for the file system"),
    ("train {longname}.hdf5 --out r", "is too long for the file system"),
    ("train {data} --out r --autoencoder {longname}", "is too long for the file system"),
    ("train --out {longname} --resume", "bytes long, more than the 231"),
    ("eval {longname} --task easy-pick", "is too long for the file system"),
    ("probe {longname} --data {data} --out p", "is too long for the file system"),
    ("probe {run} --data {longname}.hdf5 --out p", "is too long for the file system"),
    ("deploy-sim {longname} --task easy-pick", "is too long for the file system"),
    ("inspect {longname}", "is too long for the file system"),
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
    files.update(integrity_files(ws, data, files["run"]))
    cwd = ws / "cwd"
    cwd.mkdir()
    files = {k: str(v) for k, v in files.items()}
    files["longname"] = "a" * 300  # over NAME_MAX (255) as one name
    files["longpath"] = "/".join(["b" * 200] * 25)  # over PATH_MAX (4096) in names that fit
    return ws, cwd, files


def integrity_files(ws: Path, data: Path, run: Path) -> dict[str, Path]:
    """The files of the integrity-and-bounds block: checkpoints with a flipped byte, masks that
    list a removed episode, run folders with a damaged config.json."""
    import shutil

    from model.training import checkpoint as ckpt

    def flip_byte(path: Path) -> None:
        raw = bytearray(path.read_bytes())
        raw[len(raw) // 2] ^= 0x01  # inside the tensor data, past the header: safetensors reads it
        path.write_bytes(bytes(raw))

    files = {}
    step = ckpt.last_step_folder(run).name
    for name, weights in (("flipped", ckpt.MODEL), ("flippedae", ckpt.AUTOENCODER)):
        files[name] = ws / name
        shutil.copytree(run, files[name])
        flip_byte(files[name] / "checkpoints" / step / weights)
    files["flippedexport"] = ckpt.export(run / "checkpoints" / step, ws / "flippedexport", ())
    flip_byte(files["flippedexport"] / ckpt.MODEL)
    files["badsums"] = ws / "badsums"
    shutil.copytree(run / "checkpoints" / step, files["badsums"])
    (files["badsums"] / ckpt.CHECKSUMS).write_text('{"sha256": ')
    # /mask/train lists demo_0 and demo_1, /mask/valid demo_2 (schema.split_masks(3))
    files["dangling"] = _edit(data, ws / "dangling.hdf5", lambda f: f["data"].__delitem__("demo_1"))
    files["danglingvalid"] = _edit(data, ws / "danglingvalid.hdf5", lambda f: f["data"].__delitem__("demo_2"))
    text = (run / "config.json").read_text()
    cut = text[: text.index('"preset"') + 3]  # cut short inside a string
    for name, content in (("truncconfig", cut), ("listconfig", "[1, 2]"),
                          ("binconfig", b"\xff\xfe{"), ("truncnockpt", cut)):
        files[name] = ws / name
        if name == "truncnockpt":
            files[name].mkdir()
        else:
            shutil.copytree(run, files[name])
        (files[name] / "config.json").write_bytes(content if isinstance(content, bytes) else content.encode())
    files["infconfig"] = ws / "inf.json"
    files["infconfig"].write_text('{"train": {"lr": Infinity}}')  # what Python's json writes for inf
    return files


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
    assert len(CASES) >= 160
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


# --- faults found after the work starts, and bounds that warn instead of refusing ---


def test_a_damaged_dataset_chunk_stops_train_in_one_sentence_and_leaves_no_folder(workspace, monkeypatch):
    """The chunk `dataset check` names fails while train loads the frames (the file validates):
    one sentence naming the file and the episode, and the new run's folder is gone again, so the
    next plain run is not refused; a folder the user made is kept, empty as it was."""
    ws, cwd, files = workspace
    monkeypatch.chdir(cwd)
    (cwd / "mine").mkdir()
    before = _tree(ws)
    for out in ("r", "mine"):
        result = CliRunner().invoke(app, ["train", files["flip"], "--out", out, "--no-progress"])
        err_lines = result.stderr.strip().splitlines()
        assert result.exit_code == 2, (result.stdout, result.stderr, result.exception)
        assert len(err_lines) == 1 and "Traceback" not in result.stdout + result.stderr, result.stderr
        assert err_lines[0].startswith(f"error: {files['flip']}: demo_1 cannot be read"), err_lines[0]
        assert f"`geosem dataset check {files['flip']}` lists the damaged chunks" in err_lines[0]
        assert _tree(ws) == before, _tree(ws) ^ before
    (cwd / "mine").rmdir()


def test_workers_beyond_the_cores_are_capped_with_a_one_line_warning(workspace, monkeypatch):
    from types import SimpleNamespace

    import geosem_cli.collect
    import geosem_cli.eval
    import geosem_cli.limits

    ws, cwd, files = workspace
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(geosem_cli.limits, "available_cores", lambda: 2)
    ran = []

    def collect_run(config):
        ran.append(config.workers)
        return SimpleNamespace(kept=1, steps=6, failed=0, episodes_per_s=1.0, frames_per_s=6.0, path=config.out,
                               per_task={})

    def evaluate(config, factories, out, **kwargs):
        ran.append(config.workers)
        return SimpleNamespace(table="table", records=[], path=None, interrupted=False)

    monkeypatch.setattr(geosem_cli.collect, "_run", collect_run)
    monkeypatch.setattr(geosem_cli.eval, "evaluate", evaluate)
    for line, warned in (("collect easy-pick -n 1 --out x.hdf5 --workers 999", True),
                         ("collect easy-pick -n 1 --out x.hdf5 --workers 2", False),
                         ("eval --policy expert --task easy-pick --episodes 1 --workers 999", True),
                         ("eval --policy expert --task easy-pick --episodes 1 --workers 2", False)):
        result = CliRunner().invoke(app, shlex.split(line))
        assert result.exit_code == 0, (line, result.stdout, result.stderr, result.exception)
        assert ran.pop() == 2, line
        warning = "warning: --workers 999 is more than the 2 cores this process may run on; running 2 workers"
        assert result.stderr.strip().splitlines() == ([warning] if warned else []), (line, result.stderr)
