"""How long the processes of a command live, and what a killed one leaves behind.

    with sigterm_as_interrupt():          # `kill PID` unwinds like Ctrl-C: finally blocks run
        for ...:
            raise_if_interrupted()        # once per iteration of a long loop (see below)
    with interrupts_deferred():           # a loop that waits inside a library's locks
        while ...: raise_if_interrupted(); wait(timeout)
    watch_parent(parent_pid)              # in a worker: exit as soon as the parent is gone
    tmp = partial_path(out)               # .out.partial-<pid>, renamed into place when complete
    remove_stale_partials(out)            # partial files of writers that no longer run
    remove_stale_partials_in(folder)      # the same for every output in a folder

A worker blocked on its task queue never notices that its parent was killed (it holds its own
copy of the queue's write end, so it never reads end-of-file), and a writer killed with SIGKILL
runs no cleanup. The first is handled by each worker watching its parent, the second by the next
writer of the same output, which removes the partial files of processes that are gone.

A signal handler runs wherever the main thread happens to be. When that is a weakref callback or
a `__del__` (h5py and torch run many), Python prints and drops the KeyboardInterrupt it raises,
and the command would carry on as if never told to stop. So the handler also records the signal,
and long loops call raise_if_interrupted(), which raises it again if it was lost.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

# How often a worker checks that its parent still runs (s): well inside the 5 s a killed
# command's processes may outlive it, and a negligible cost (one getppid per period).
PARENT_POLL_S = 0.25


_pending = threading.Event()  # a SIGTERM whose KeyboardInterrupt no handler has caught yet


def _raise_interrupt(signum, frame):
    _pending.set()
    raise KeyboardInterrupt


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if a SIGTERM came and its interrupt was lost on the way."""
    if _pending.is_set():
        _pending.clear()
        raise KeyboardInterrupt


def _defer_interrupt(signum, frame):
    _pending.set()


@contextlib.contextmanager
def interrupts_deferred():
    """Within the block, Ctrl-C and SIGTERM only mark an interrupt as pending, and the block's
    loop raises it with raise_if_interrupted() (a loop that waits with a timeout).

    For a loop that waits inside a library's locks, as multiprocessing.Pool's result iterator
    does: a KeyboardInterrupt raised in there can leave a lock held, and the pool's terminate()
    then waits on it forever. Outside the main thread the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _defer_interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    raise_if_interrupted()  # one that came after the loop's last look


def interrupt_handled() -> None:
    """Call where a KeyboardInterrupt is caught and acted on: it is no longer pending."""
    _pending.clear()


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM raises KeyboardInterrupt in the main thread, as Ctrl-C does.

    Outside the main thread (where signal handlers cannot be set) the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    hook = sys.unraisablehook

    def quiet(unraisable):
        # Python drops an interrupt raised in a weakref callback or __del__ and prints it with a
        # traceback; one of ours is still pending (raise_if_interrupted raises it), so say nothing.
        if not (isinstance(unraisable.exc_value, KeyboardInterrupt) and _pending.is_set()):
            hook(unraisable)

    sys.unraisablehook = quiet
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        sys.unraisablehook = hook
        _pending.clear()


def _watch(parent_pid: int, period_s: float) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)  # the parent is gone (we were re-parented): nothing left to work for
        time.sleep(period_s)


def watch_parent(parent_pid: int, period_s: float = PARENT_POLL_S) -> None:
    """Exit this process within `period_s` of its parent's death, however the parent died.

    Call it first in a worker's initializer with the parent's pid (os.getpid() in the parent):
    a parent that died before the worker started is then noticed too.
    """
    threading.Thread(target=_watch, args=(int(parent_pid), period_s), daemon=True,
                     name="watch-parent").start()


def partial_path(path: str | Path, pid: int | None = None) -> Path:
    """The hidden file a writer fills before renaming it to `path`: .NAME.partial-PID."""
    path = Path(path)
    return path.with_name(f".{path.name}.partial-{os.getpid() if pid is None else pid}")


def process_alive(pid: int) -> bool:
    """Whether a process with this PID exists (under any user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, under another user
    return True


def remove_stale_partials(path: str | Path) -> list[Path]:
    """Remove the partial files of `path` whose writer process is gone; returns what was removed.

    A live writer's file (another collection into the same path, still running) is left alone.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    removed = []
    prefix = f".{path.name}.partial-"
    try:
        candidates = list(parent.glob(f"{glob.escape(prefix)}*"))
    except OSError:
        return removed
    for p in candidates:
        pid = p.name[len(prefix):]
        if pid.isdigit():
            _remove_if_orphaned(p, int(pid), removed)
    return removed


def _remove_if_orphaned(p: Path, pid: int, removed: list[Path]) -> None:
    """Remove the partial file or folder `p` written by `pid` when that process is gone (and is
    not this one), appending it to `removed`."""
    if pid == os.getpid() or process_alive(pid):
        return
    try:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(p)
    except FileNotFoundError:
        pass  # another cleaner was faster


_PARTIAL_PID = re.compile(r"\.partial-(\d+)")


def remove_stale_partials_in(folder: str | Path) -> list[Path]:
    """Remove every file of `folder` named .partial-PID (anywhere in its name, as a video's
    .NAME.partial-PID.mp4) whose writer process is gone; returns what was removed."""
    removed = []
    try:
        candidates = list(Path(folder).iterdir())
    except OSError:
        return removed
    for p in candidates:
        m = _PARTIAL_PID.search(p.name)
        if m is not None:
            _remove_if_orphaned(p, int(m.group(1)), removed)
    return removed
