"""SIGTERM handled like Ctrl-C, even when Python drops the interrupt it raises; interrupts held
back while a loop waits inside a library's locks."""

from __future__ import annotations

import os
import signal
import weakref

import pytest

from geosem_common.lifetime import interrupt_handled, interrupts_deferred, raise_if_interrupted, sigterm_as_interrupt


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
    import sys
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
