"""Two faults of a user's machine: a disk that fills while a command writes, and a second
command writing the same output.

The full disk is a real one: a small tmpfs mounted for the test and filled by a hook at a known
point of the command (after its first episode, checkpoint or record), so the command meets ENOSPC
from the kernel in the middle of its work, through every library it writes with (HDF5,
safetensors, torch, plain files). Mounting needs root; without it those tests are skipped, and
the ones at the end still run: they make the writers' own system calls fail with ENOSPC.

The second writer is a real second process holding the output's lock; killing it with SIGKILL
leaves its lock file behind, which the next command takes over.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fakes import TINY_MODEL, TINY_TRAIN, synthetic_episode, write_dataset
from geosem_cli.main import app
from geosem_common.outputs import DiskFull, OutputBusy, OutputLock, lock_path, write_atomic

ROOT = Path(__file__).resolve().parents[1]
FILLER = ".filler"


class Disk:
    """A mounted tmpfs at `root` that fill() leaves without a free byte and free() empties again."""

    def __init__(self, root: Path):
        self.root = root

    def fill(self) -> None:
        fd = os.open(self.root / FILLER, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        try:
            free = shutil.disk_usage(self.root).free
            if free:
                os.posix_fallocate(fd, os.fstat(fd).st_size, free)
            while True:  # what fallocate left, a page at a time
                os.write(fd, b"\0" * 4096)
        except OSError as e:
            assert e.errno == errno.ENOSPC, e
        finally:
            os.close(fd)
        assert shutil.disk_usage(self.root).free == 0

    def free(self) -> None:
        (self.root / FILLER).unlink()

    def files(self) -> set[str]:
        """Every file and folder on the disk but the filler, as paths relative to the root."""
        return {str(p.relative_to(self.root)) for p in self.root.rglob("*") if p.name != FILLER}


@pytest.fixture
def disk(tmp_path):
    root = tmp_path / "disk"
    root.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root; the simulated full-disk tests below run instead")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(root)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield Disk(root)
    finally:
        subprocess.run(["umount", "-l", str(root)], check=False)


def geosem(*args) -> tuple[int, list[str], str]:
    """Run `geosem ARGS` in this process: (exit code, stderr lines, stdout)."""
    result = CliRunner().invoke(app, [str(a) for a in args])
    lines = result.stderr.replace("\r", "\n").strip().splitlines()
    assert "Traceback" not in result.stdout + result.stderr, result.stderr
    return result.exit_code, lines, result.stdout


def one_sentence(lines: list[str]) -> str:
    """The command's last line: `error: ` and one sentence (progress bars may come before it)."""
    last = lines[-1]
    assert last.startswith("error: ") and last.count(". ") == 0 and "\n" not in last, lines
    return last


def after_first_call(monkeypatch, owner, name: str, then) -> None:
    """owner.name runs `then()` once, after its first call returns."""
    original = getattr(owner, name)
    calls = []

    def wrapped(*args, **kwargs):
        out = original(*args, **kwargs)
        if not calls:
            calls.append(1)
            then()
        return out

    monkeypatch.setattr(owner, name, wrapped)


# --------------------------------------------------------------------------------------------
# A full disk, for real


def test_collect_on_a_disk_that_fills_stops_in_one_sentence_and_leaves_no_file(disk, monkeypatch):
    import sim.recording

    out = disk.root / "x.hdf5"
    after_first_call(monkeypatch, sim.recording.DatasetWriter, "add", disk.fill)  # the first episode fits
    code, lines, _ = geosem("collect", "easy-pick", "--episodes", 3, "--resolution", 16, "--out", out)
    line = one_sentence(lines)
    assert code == 2
    assert line.startswith(f"error: the disk is full writing {out} (3 episodes of about ")
    assert re.search(r"\): about [\d.]+ [kM]?B needed, the disk has [\d.]+ [kM]?B free; nothing was written \(free "
                     r"some space, or collect to another disk\)$", line), line
    assert disk.files() == set()  # no partial file, no lock file


def test_collect_append_on_a_full_disk_leaves_the_dataset_as_it_was(disk):
    data = write_dataset(disk.root / "d.hdf5")
    before = data.read_bytes()
    disk.fill()
    code, lines, _ = geosem("collect", "easy-pick", "--episodes", 1, "--resolution", 16, "--out", data, "--append")
    line = one_sentence(lines)
    assert code == 2 and line.startswith(f"error: the disk is full writing {data} (a copy to append to): about ")
    assert line.endswith(f"{data} is unchanged (free some space and run it again)")
    assert data.read_bytes() == before and disk.files() == {"d.hdf5"}


@pytest.fixture
def train_inputs(tmp_path):
    """A dataset (off the small disk) and the tiny model's config: 4 steps, a checkpoint every 2."""
    data = write_dataset(tmp_path / "d.hdf5", episodes=4, length=12, res=32)
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({"model": TINY_MODEL, "train": {**TINY_TRAIN, "steps": 4, "ae_steps": 2,
                                                                 "ckpt_every": 2, "val_every": 1000}}))
    return data, config


def _train(data, config, out, *more):
    import torch

    torch.set_num_threads(1)
    args = [data] if data is not None else []
    return geosem("train", *args, "--out", out, "--recipe", "paper", "--config", config, "--no-progress", *more)


def test_train_on_a_disk_that_fills_keeps_its_complete_checkpoint_and_resumes(disk, train_inputs, monkeypatch):
    from model.training import checkpoint as ckpt

    data, config = train_inputs
    run = disk.root / "run"
    after_first_call(monkeypatch, ckpt, "save_step", disk.fill)  # step 2's checkpoint fits, nothing after it
    code, lines, _ = _train(data, config, run)
    line = one_sentence(lines)
    assert code == 2 and line.startswith(f"error: the disk is full writing {run}/")
    assert line.endswith(f"the run is kept at its last complete checkpoint step_0000002; free some space, then "
                         f"`geosem train --out {run} --resume` continues it")
    left = disk.files()
    assert not [p for p in left if ckpt.is_partial(Path(p).name)], left  # nothing half-written
    assert lock_path(run).name not in left
    assert ckpt.last_step_folder(run).name == "step_0000002"
    ckpt.load(run)  # the kept checkpoint loads
    [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]  # no line cut short

    disk.free()
    monkeypatch.undo()
    code, lines, text = _train(None, config, run, "--resume")
    assert code == 0, lines
    assert ckpt.last_step_folder(run).name == "step_0000004" and (run / "export" / ckpt.MODEL).is_file()


def test_train_on_a_full_disk_before_anything_finished_leaves_no_run_folder(disk, train_inputs):
    data, config = train_inputs
    run = disk.root / "run"
    disk.fill()
    code, lines, _ = _train(data, config, run)
    line = one_sentence(lines)
    assert code == 2 and line.startswith(f"error: the disk is full writing {run}/config.json")
    assert line.endswith(f"nothing was finished, so {run} is removed; free some space and run it again")
    assert disk.files() == set()


EVAL = ("eval", "--policy", "expert", "--task", "easy-pick", "--episodes", 3, "--max-steps", 3,
        "--resolution", 16, "--no-progress")


def test_eval_on_a_disk_that_fills_keeps_the_episodes_recorded_and_continues(disk, monkeypatch):
    from sim.evaluation.log import EvalLog

    out = disk.root / "E"
    after_first_call(monkeypatch, EvalLog, "write", disk.fill)  # the first episode's record fits
    code, lines, _ = geosem(*EVAL, "--out", out)
    line = one_sentence(lines)
    assert code == 2 and line.startswith(f"error: the disk is full writing {out}/eval_info.json: about ")
    assert line.endswith("the 1 episode recorded before is kept in it; free some space and run it again with the "
                         "same output folder to continue")
    assert disk.files() == {"E", "E/eval_info.json"}  # no eval_info.json.tmp, no lock file
    assert len(json.loads((out / "eval_info.json").read_text())["episodes"]) == 1

    disk.free()
    monkeypatch.undo()
    code, lines, _ = geosem(*EVAL, "--out", out)
    assert code == 0, lines
    assert len(json.loads((out / "eval_info.json").read_text())["episodes"]) == 3


# --------------------------------------------------------------------------------------------
# Two writers

HOLD = ("import sys; from geosem_common.outputs import OutputLock; OutputLock(sys.argv[1], sys.argv[2]).acquire(); "
        "print('held', flush=True); sys.stdin.read()")


def hold(path: Path, command: str) -> subprocess.Popen:
    """Another process holding the lock of `path`, as the command named would."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(path), command], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, env=env)
    assert proc.stdout.readline().strip() == b"held"
    return proc


def kill(proc: subprocess.Popen) -> None:
    """SIGKILL: the holder runs no cleanup, its lock file stays with its PID."""
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)


def test_a_second_train_into_one_run_folder_is_refused_with_the_first_ones_pid(tmp_path, train_inputs,
                                                                               monkeypatch):
    from model.training import train as T

    data, config = train_inputs
    run = tmp_path / "run"
    holder = hold(run, "geosem train")
    try:
        code, lines, _ = _train(data, config, run)
        assert code == 2 and lines == [f"error: {run} is being written by geosem train (PID {holder.pid}); "
                                       "wait for it to end, stop it, or write to another output"]
        assert not run.exists()
    finally:
        kill(holder)
    assert lock_path(run).read_text().split()[0] == str(holder.pid)  # a stale lock, of a dead process

    def first_write(out, config, resume=False, progress=True, time_limit_s=None):  # T.run up to its first write
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config.to_dict()))
        return T.TrainSummary(out, 0, None, {}, {}, 0.0, 0.0, None, None, [], config)

    monkeypatch.setattr(T, "run", first_write)
    code, lines, _ = _train(data, config, run)
    assert code == 0, lines  # taken over
    assert (run / "config.json").is_file() and not lock_path(run).exists()


def test_a_second_eval_into_one_folder_is_refused_and_a_killed_ones_lock_taken_over(tmp_path):
    out = tmp_path / "E"
    holder = hold(out, "geosem eval")
    try:
        code, lines, _ = geosem(*EVAL, "--out", out)
        assert code == 2 and lines == [f"error: {out} is being written by geosem eval (PID {holder.pid}); "
                                       "wait for it to end, stop it, or write to another output"]
        assert not out.exists()
    finally:
        kill(holder)
    code, lines, _ = geosem(*EVAL, "--out", out)
    assert code == 0, lines
    assert len(json.loads((out / "eval_info.json").read_text())["episodes"]) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["E"]  # the stale lock is gone with its taker's


def test_the_lock_is_reentrant_in_one_process_and_released_with_its_last_hold(tmp_path):
    out = tmp_path / "o"
    with OutputLock(out, "geosem eval"):
        with OutputLock(out, "geosem eval"):  # the CLI, then the library
            pass
        assert lock_path(out).exists()
        holder_check = subprocess.run([sys.executable, "-c", HOLD, str(out), "x"], capture_output=True, text=True,
                                      env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert "OutputBusy" in holder_check.stderr and f"PID {os.getpid()}" in holder_check.stderr
    assert not lock_path(out).exists()


# --------------------------------------------------------------------------------------------
# A full disk, simulated: the writers' system calls fail with ENOSPC after a budget of bytes


class Budget:
    """A stand-in for os.write / os.pwrite that takes `left` more bytes, then raises ENOSPC."""

    def __init__(self, real, left: int):
        self.real, self.left = real, left

    def __call__(self, fd, data, *offset):
        data = bytes(data)
        if self.left <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self.real(fd, data[: self.left], *offset)
        self.left -= n
        return n


def test_a_dataset_writer_that_runs_out_of_space_raises_diskfull_and_leaves_nothing(tmp_path, monkeypatch):
    from sim.recording import DatasetWriter

    out = tmp_path / "x.hdf5"
    rng = np.random.default_rng(0)
    monkeypatch.setattr(os, "pwrite", Budget(os.pwrite, 200_000))  # HDF5 writes through os.pwrite here
    with pytest.raises(DiskFull) as caught:
        with DatasetWriter(out, 16, ("third", "wrist")) as w:
            for i in range(40):
                w.add(synthetic_episode(i, 6, 16, rng))
            w.close()
    assert caught.value.path == out and 0 < w.count < 40  # stopped at the episode that found no space
    assert "nothing was written" in str(caught.value)
    assert sorted(tmp_path.iterdir()) == []


def test_an_atomic_write_and_a_metrics_line_leave_the_file_as_it_was_on_a_full_disk(tmp_path, monkeypatch):
    from model.training.runlog import MetricsLog

    path = tmp_path / "config.json"
    path.write_text("old")
    log = MetricsLog(tmp_path / "metrics.jsonl")
    log.write({"step": 1})
    before = log.path.read_bytes()
    real_write = os.write
    monkeypatch.setattr(os, "write", Budget(real_write, 5))  # a few bytes fit, the rest does not
    with pytest.raises(DiskFull, match=f"the disk is full writing {path}: about 20 B needed"):
        write_atomic(path, "x" * 20)
    monkeypatch.setattr(os, "write", Budget(real_write, 5))
    with pytest.raises(DiskFull, match="metrics.jsonl"):
        log.write({"step": 2, "loss": 1.0})
    monkeypatch.undo()
    assert path.read_text() == "old" and log.path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "metrics.jsonl"]


def test_the_libraries_full_disk_errors_are_recognised_and_no_other():
    from safetensors import SafetensorError

    from geosem_common.outputs import full_disk_errno

    assert full_disk_errno(SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)"))
    assert full_disk_errno(OSError(errno.EDQUOT, "Disk quota exceeded")) == errno.EDQUOT
    try:  # torch.save into a file whose write failed: its RuntimeError comes from the OSError
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError:
            raise RuntimeError("unexpected pos 704 vs 598")
    except RuntimeError as e:
        assert full_disk_errno(e) == errno.ENOSPC
    assert full_disk_errno(SafetensorError("Error while deserializing header: (os error 2)")) is None
    assert full_disk_errno(OSError(errno.EIO, "Input/output error")) is None
    assert full_disk_errno(PermissionError(errno.EACCES, "Permission denied")) is None


def test_a_full_disk_error_survives_the_trip_from_a_worker_process():
    import pickle

    e = DiskFull("/data/E/videos/a.mp4", needed=None, free=0, what="40 frames", kept="k")
    back = pickle.loads(pickle.dumps(e))
    assert str(back) == str(e) == "the disk is full writing /data/E/videos/a.mp4 (40 frames): the disk has 0 B free; k"
    busy = pickle.loads(pickle.dumps(OutputBusy("/r", 12, "geosem train")))
    assert "geosem train (PID 12)" in str(busy)
