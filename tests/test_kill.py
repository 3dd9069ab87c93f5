"""A killed command leaves nothing running and nothing behind: real SIGKILL and SIGTERM sent to
`geosem collect` with worker processes, then the next run into the same file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from geosem_common.lifetime import partial_path, remove_stale_partials
from geosem_common.schema import validate

pytestmark = pytest.mark.slow  # each case starts a CLI and two spawned workers (tens of seconds)

GRACE_S = 5.0  # how long a process of a killed run may outlive it


def children(pid: int) -> set[int]:
    """Every descendant of pid now (read from /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def alive(pids) -> set[int]:
    def running(p):
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return False
        return state != "Z"

    return {p for p in pids if running(p)}


def wait_until(predicate, timeout_s: float, period_s: float = 0.1) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


def geosem(*args) -> list[str]:
    return [sys.executable, "-m", "geosem_cli.main", *args]


def collect_args(out: Path, episodes: int) -> list[str]:
    return geosem("collect", "easy-pick", "--episodes", str(episodes), "--workers", "2", "--resolution", "24",
                  "--out", str(out))


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killed_collect_leaves_no_process_and_no_partial_file(tmp_path, sig):
    out = tmp_path / "X.hdf5"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(collect_args(out, 500), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # kill it while its two workers run episodes and the partial file is being filled
    assert wait_until(lambda: len(children(proc.pid)) >= 2 and partial_path(out, proc.pid).exists(), 120)
    time.sleep(1.0)
    family = children(proc.pid)
    proc.send_signal(sig)
    proc.wait(60)
    stderr = proc.stderr.read().decode()
    assert wait_until(lambda: not alive(family), GRACE_S), f"still running: {alive(family)}"
    if sig == signal.SIGTERM:  # handled like Ctrl-C: one line, its own cleanup, exit 130
        assert proc.returncode == 130 and "Traceback" not in stderr
        assert stderr.replace("\r", "\n").strip().splitlines()[-1] == "interrupted"
        assert not partial_path(out, proc.pid).exists()
    assert not out.exists()
    # the next run into the same file removes what a dead writer left and leaves only its output
    done = subprocess.run(collect_args(out, 2), env=env, capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X.hdf5"]
    assert len(validate(out).episodes) == 2


def test_stale_partials_of_dead_writers_are_removed_and_live_ones_kept(tmp_path):
    out = tmp_path / "d.hdf5"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = partial_path(out, dead.pid)
    live = partial_path(out, os.getppid())  # a running process: its writer may still be at work
    other = partial_path(tmp_path / "e.hdf5", dead.pid)  # another output's file is not ours
    for p in (stale, live, other):
        p.write_bytes(b"x")
    assert remove_stale_partials(out) == [stale]
    assert live.exists() and other.exists() and not stale.exists()


PARENT = """
import os, subprocess, sys, time
child = "import time; from geosem_common.lifetime import watch_parent; watch_parent(%d); time.sleep(600)"
c = subprocess.Popen([sys.executable, "-c", child % os.getpid()])
print(c.pid, flush=True)
time.sleep(600)
"""


def test_a_worker_exits_when_its_parent_dies():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE)
    child = int(parent.stdout.readline())
    assert alive({child})
    parent.kill()
    parent.wait()
    assert wait_until(lambda: not alive({child}), GRACE_S)


IGNORES_SIGTERM = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print(flush=True); time.sleep(600)"


def test_a_command_that_hangs_after_the_signal_counts_as_surviving_and_is_killed(monkeypatch):
    sys.path.insert(0, str(Path(__file__).parent.parent / "bench"))
    import kill_points

    monkeypatch.setattr(kill_points, "HANG_S", 1.0)
    survivors, code = kill_points.kill_at([sys.executable, "-c", IGNORES_SIGTERM], 1.0, signal.SIGTERM)
    assert survivors == 1 and code is None


def test_one_random_kill_per_long_job_leaves_no_process_and_no_corrupt_output(tmp_path, tiny_dataset, tiny_run,
                                                                             monkeypatch):
    """The light version of bench/kill_points.py (10 points per job there): train, eval and
    deploy-sim each killed once at a random point, then checked and continued. The dataset train
    reads and the checkpoint deploy-sim serves are the session's (tests/conftest.py), not
    collected and trained again by the script."""
    sys.path.insert(0, str(Path(__file__).parent.parent / "bench"))
    import kill_points

    monkeypatch.setattr(kill_points, "prepare", lambda work, needed: {"data": tiny_dataset, "checkpoint": tiny_run[0]})
    figures = kill_points.main(["--points", "1", "--jobs", "train,eval,deploy-sim", "--seed", "1",
                                "--workdir", str(tmp_path)])
    assert set(figures) == {"train", "eval", "deploy-sim"}
    for name, t in figures.items():
        assert t["surviving"] == 0 and t["corrupt"] == 0, (name, t)
