"""SIGTERM handled like Ctrl-C, even when Python drops the interrupt it raises; interrupts held
back while a loop waits inside a library's locks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import weakref
from pathlib import Path

import pytest

from geosem_common.lifetime import interrupt_handled, interrupts_deferred, raise_if_interrupted, sigterm_as_interrupt
from geosem_common.schema import validate


class _Thing:
    pass


def _lose_a_sigterm() -> None:
    """Send SIGTERM from inside a weakref callback: its handler runs there, and Python prints and
    drops the KeyboardInterrupt it raises (as when the signal lands in h5py's or torch's)."""
    def callback(_):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10_000):  # the handler runs at one of these bytecodes, inside the callback
            pass

    thing = _Thing()
    ref = weakref.ref(thing, callback)
    del thing  # runs the callback now
    assert ref() is None


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_sigterm_whose_interrupt_was_dropped_is_raised_by_the_next_check():
    with sigterm_as_interrupt():
        _lose_a_sigterm()
        with pytest.raises(KeyboardInterrupt):
            raise_if_interrupted()
        raise_if_interrupted()  # raised once only


def test_a_dropped_sigterm_prints_nothing_and_other_unraisables_still_reach_the_hook(monkeypatch):
    seen = []
    monkeypatch.setattr("sys.unraisablehook", seen.append)
    with sigterm_as_interrupt():
        _lose_a_sigterm()
        assert seen == []  # no "Exception ignored ... Traceback" on the user's terminal
        with pytest.raises(KeyboardInterrupt):
            raise_if_interrupted()

        class Noisy:
            def __del__(self):
                raise ValueError("not an interrupt")

        Noisy()
        assert [type(u.exc_value) for u in seen] == [ValueError]
    assert sys.unraisablehook == seen.append  # restored after the block


def test_an_interrupt_that_arrived_is_not_raised_twice():
    with sigterm_as_interrupt():
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):
                pass
        interrupt_handled()
        raise_if_interrupted()


def test_nothing_is_pending_after_the_block():
    with pytest.raises(KeyboardInterrupt):
        with sigterm_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):
                pass
    raise_if_interrupted()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_deferred_interrupt_waits_for_the_loops_check(signum):
    before = signal.getsignal(signum)  # the default, or SIG_IGN under a shell's background job
    with pytest.raises(KeyboardInterrupt):
        with interrupts_deferred():
            os.kill(os.getpid(), signum)
            for _ in range(10_000):  # the handler has run by now, and raised nothing
                pass
            reached = True
            raise_if_interrupted()
            reached_after = True
    assert reached and "reached_after" not in locals()
    assert signal.getsignal(signum) == before  # the handlers are restored
    raise_if_interrupted()  # nothing left pending


def test_an_interrupt_after_the_loops_last_check_is_raised_when_the_block_ends():
    with pytest.raises(KeyboardInterrupt):
        with interrupts_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10_000):
                pass
    raise_if_interrupted()


SIGNAL_IN_A_WRITE = r"""
import os, signal, sys
import numpy as np
sys.path.insert(0, sys.argv[2])
from fakes import synthetic_episode
from geosem_common import schema
from geosem_common.lifetime import sigterm_as_interrupt
from sim import recording

state = {"armed": False, "signalled": 0}
write = recording._SpaceGuard.write

def write_then_signal(self, data):
    if state["armed"]:  # HDF5 calls this; the handler runs here, inside its write
        state["armed"] = False
        state["signalled"] += 1
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(10_000):
            pass
    return write(self, data)

recording._SpaceGuard.write = write_then_signal
rng = np.random.default_rng(0)
writer = recording.DatasetWriter(sys.argv[1], 16, schema.CAMERAS)
writer.add(synthetic_episode(0, 6, 16, rng))
with sigterm_as_interrupt():
    try:
        state["armed"] = True
        writer.add(synthetic_episode(1, 6, 16, rng))
        print("not interrupted")
    except KeyboardInterrupt:
        print(f"interrupted after {writer.count} episodes, {state['signalled']} signal")
writer.close()
"""


def test_a_sigterm_inside_an_hdf5_write_waits_until_the_episode_is_written(tmp_path):
    """The HDF5 library calls the writer's file object from C: an interrupt raised in there is a
    failed write to it, and closing the file afterwards crashed the process (exit -11)."""
    out = tmp_path / "d.hdf5"
    tests = str(Path(__file__).parent)
    done = subprocess.run([sys.executable, "-c", SIGNAL_IN_A_WRITE, str(out), tests], capture_output=True,
                          text=True, timeout=120, cwd=Path(tests).parent)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "interrupted after 2 episodes, 1 signal"
    assert "Exception ignored" not in done.stderr and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert len(validate(out).episodes) == 2
