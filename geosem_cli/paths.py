"""Output paths checked before any work starts: a command that would fail to write its result
after minutes of work refuses at once, in one sentence, and creates nothing."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from geosem_cli.errors import UserError


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _can_create_in(folder: Path) -> str | None:
    """None when a file can be created in `folder` (tried for real: root passes every access
    check, but not /proc or a read-only mount), else why not."""
    try:
        fd, name = tempfile.mkstemp(prefix=".geosem-write-check-", dir=folder)
    except OSError as e:
        return e.strerror.lower() if e.strerror else type(e).__name__
    os.close(fd)
    os.unlink(name)
    return None


def check_output_file(path: Path, option: str, suffix: str | None = None) -> Path:
    """A file the command will write: its folder exists and takes new files; `suffix` if given."""
    path = Path(path)
    if suffix is not None and path.suffix != suffix:
        raise UserError(f"{option} must name a {suffix} file, got {path}")
    if path.is_dir():
        raise UserError(f"{option} {path} is a directory; expected a file path such as {path / ('out' + (suffix or ''))}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise UserError(f"cannot write {path}: the directory {parent} does not exist")
    if not parent.is_dir():
        raise UserError(f"cannot write {path}: {parent} is a file, not a directory")
    why = _can_create_in(parent)
    if why is not None:
        raise UserError(f"cannot write {path}: the directory {parent} does not take new files ({why})")
    return path


def check_output_dir(path: Path, option: str) -> Path:
    """A folder the command will fill (created with its parents when missing)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path} is a file; expected a folder")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise UserError(f"cannot create {path}: {base} is a file, not a directory")
    why = _can_create_in(base)
    if why is not None:
        raise UserError(f"cannot write into {path}: {base} does not take new files ({why})")
    return path
