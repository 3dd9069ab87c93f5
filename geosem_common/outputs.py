"""What every command that writes an output shares: one writer per output, and a full disk
reported in one sentence with nothing half-written left.

    with OutputLock(run_dir, "geosem train"):    # a second writer is refused, naming this PID
        write_atomic(run_dir / "config.json", text)   # .config.json.partial-PID, then renamed
        with disk_writes(path, needed=n, partial=tmp):  # ENOSPC/EDQUOT -> DiskFull; tmp removed
            ...

The lock is a file beside the output (`.NAME.lock`, holding "PID command") with an flock on it.
The kernel drops the flock when its process dies however it dies, so the lock of a killed
writer is simply taken over by the next one; the file only says who holds it. A process may
take the lock of an output it already holds (the CLI takes it before its checks, the library
again around its writes).
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import time
from pathlib import Path

from geosem_common.lifetime import partial_path, process_alive

try:
    import fcntl
except ImportError:  # not POSIX: the lock file alone, checked by its PID
    fcntl = None

FULL_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


# --------------------------------------------------------------------------------------------
# A full disk


def human_bytes(n: int | None) -> str:
    """1234567 -> '1.2 MB' (decimal units, as `df -H` and file managers show them)."""
    if n is None:
        return "an unknown amount"
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def free_space(path: str | Path) -> int | None:
    """Bytes this user may still write on the filesystem of `path` (its nearest existing folder)."""
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def full_disk_errno(e: BaseException | None) -> int | None:
    """ENOSPC or EDQUOT when `e` (or what it was raised from) is a write that found no space.

    safetensors raises its own error type and gives the OS error only in its message, as Rust's
    io::Error prints it: "... (os error 28)".
    """
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in FULL_DISK_ERRNOS:
            return e.errno
        if type(e).__name__ == "SafetensorError":
            m = re.search(r"\(os error (\d+)\)", str(e))
            if m and int(m.group(1)) in FULL_DISK_ERRNOS:
                return int(m.group(1))
        e = e.__cause__ or e.__context__
    return None


class DiskFull(Exception):
    """A write found no space left (or the user's quota spent); the message is one sentence:
    what was being written, the space it needed and had, and what is kept."""

    def __init__(self, path, needed: int | None = None, free: int | None = None, what: str | None = None,
                 kept: str | None = None, quota: bool = False):
        """free: the space left once the failed write's partial files are removed (by default
        measured now: raise it after removing them)."""
        if free is None:
            free = free_space(path)
        super().__init__(str(path), needed, free, what, kept, quota)  # picklable: workers raise it too
        self.path, self.needed, self.free, self.what, self.kept, self.quota = Path(path), needed, free, what, kept, quota

    def replace(self, **changes) -> "DiskFull":
        fields = dict(path=self.path, needed=self.needed, free=self.free, what=self.what, kept=self.kept,
                      quota=self.quota)
        return DiskFull(**{**fields, **changes})

    def __str__(self) -> str:
        head = "the disk quota is exceeded" if self.quota else "the disk is full"
        what = f" ({self.what})" if self.what else ""
        room = f"the disk has {human_bytes(self.free)} free"
        if self.needed:
            room = f"about {human_bytes(self.needed)} needed, {room}"
        return f"{head} writing {self.path}{what}: {room}; {self.kept or 'nothing of it was written'}"


def remove_quietly(path: str | Path) -> None:
    """Remove a file or folder that may not exist (what a failed write left)."""
    p = Path(path)
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


class disk_writes:
    """The block writes `path`: a write that finds the disk full raises DiskFull (the space
    `needed`, an int or a function giving it, `what` and `kept` in its sentence), and `partial`
    (the block's temporary file or folder) is removed on any failure. Other errors pass as they are.
    """

    def __init__(self, path, needed=None, what: str | None = None, kept: str | None = None, partial=None):
        self.path, self.needed, self.what, self.kept, self.partial = path, needed, what, kept, partial

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is None:
            return False
        if self.partial is not None:
            remove_quietly(self.partial)
        if isinstance(exc, DiskFull):
            return False
        code = full_disk_errno(exc)
        if code is None:
            return False
        needed = self.needed() if callable(self.needed) else self.needed
        raise DiskFull(self.path, needed, what=self.what, kept=self.kept, quota=code == errno.EDQUOT) from exc


def write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is written (a write may take fewer bytes than given)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def write_atomic(path: str | Path, data: str | bytes, fsync: bool = False, kept: str | None = None) -> Path:
    """Write `path` whole or not at all: into .NAME.partial-PID, then renamed over it. A full disk
    raises DiskFull and leaves `path` as it was."""
    path = Path(path)
    raw = data.encode() if isinstance(data, str) else bytes(data)
    tmp = partial_path(path)
    with disk_writes(path, needed=len(raw), kept=kept, partial=tmp):
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        try:
            write_all(fd, raw)
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------
# One writer per output


class OutputBusy(Exception):
    """Another live process writes this output; the message is one sentence naming its PID."""

    def __init__(self, path, pid: int | None, command: str | None):
        super().__init__(str(path), pid, command)
        self.path, self.pid, self.command = Path(path), pid, command

    def __str__(self) -> str:
        who = (f"{self.command or 'another process'} (PID {self.pid})" if self.pid is not None
               else "another process (its PID is not recorded)")
        return f"{self.path} is being written by {who}; wait for it to end, stop it, or write to another output"


def lock_path(path: str | Path) -> Path:
    """The lock file of an output file or folder: .NAME.lock beside it."""
    p = Path(os.path.abspath(path))
    return p.with_name(f".{p.name}.lock")


def _read_holder(fd: int, wait_s: float = 1.0) -> tuple[int | None, str | None]:
    """(PID, command) from a lock file; its holder writes them just after it takes the lock."""
    end = time.monotonic() + wait_s
    while True:
        text = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        pid, _, command = text.partition(" ")
        if pid.isdigit():
            return int(pid), command or None
        if time.monotonic() > end:
            return None, None
        time.sleep(0.05)


_HELD: dict[str, list] = {}  # lock file -> [fd, how many holds] of the locks this process holds


class OutputLock:
    """One writer per output: taken, it refuses every other process with OutputBusy until
    released (or its process dies). Use as a context manager, or acquire() and release()."""

    def __init__(self, path: str | Path, command: str = "geosem"):
        self.path, self.command = Path(path), command
        self.file = lock_path(path)
        self._made: list[Path] = []  # folders created to hold the lock file, removed with it
        self._holding = False

    def acquire(self) -> "OutputLock":
        key = str(self.file)
        if key in _HELD:
            _HELD[key][1] += 1
        else:
            _HELD[key] = [self._take(), 1]
        self._holding = True
        return self

    def _take(self) -> int:
        p = self.file.parent
        while not p.exists():
            self._made.append(p)
            p = p.parent
        self.file.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.file, os.O_RDWR | os.O_CREAT, 0o644)
            if not self._lock(fd):
                pid, command = _read_holder(fd)
                os.close(fd)
                raise OutputBusy(self.path, pid, command)
            try:  # the file may have been removed by its holder between our open and our lock
                if os.stat(self.file).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        try:
            os.ftruncate(fd, 0)
            write_all(fd, f"{os.getpid()} {self.command}\n".encode())
        except OSError as e:  # a full disk: the lock holds, only its note of who holds it is missing
            if e.errno not in FULL_DISK_ERRNOS:
                os.close(fd)
                raise
        return fd

    @staticmethod
    def _lock(fd: int) -> bool:
        """Take the flock; where flock is missing or refused by the filesystem, the lock is free
        when the PID it names no longer runs."""
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                return False
            except OSError:
                pass
        pid, _ = _read_holder(fd, wait_s=0.0)
        return pid is None or pid == os.getpid() or not process_alive(pid)

    def release(self) -> None:
        if not self._holding:
            return
        self._holding = False
        key = str(self.file)
        held = _HELD[key]
        held[1] -= 1
        if held[1]:
            return
        del _HELD[key]
        try:
            self.file.unlink()  # while still locked: the next writer makes a new file
        except FileNotFoundError:
            pass
        os.close(held[0])
        for folder in self._made:
            try:
                folder.rmdir()
            except OSError:
                break  # not empty: the command wrote there

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
