"""Output paths checked before any work starts: a command that would fail to write its result
after minutes of work refuses at once, in one sentence, and creates nothing."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from geosem_cli.errors import UserError


# Room kept free under the file system's limits. A writer fills a temporary name first, up to 17
# bytes longer than the name it renames to (.NAME.partial-PID, a PID of up to 7 digits): 24 are
# kept. The paths `train` writes inside its run folder are up to 56 bytes long
# (checkpoints/step_NNNNNNN.partial/autoencoder.safetensors): 128 are kept.
TEMP_NAME_ROOM = 24
INSIDE_FOLDER_ROOM = 128


def _exists(p: Path) -> bool:
    """Path.exists, where a path the file system cannot even look up (too long) does not exist."""
    try:
        os.stat(p)
    except OSError:
        return False
    return True


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not _exists(p) and p != p.parent:
        p = p.parent
    return p


def _limit(folder: Path, name: str, default: int) -> int:
    try:
        return os.pathconf(folder, name)
    except (OSError, ValueError):
        return default


def _short(text: str, keep: int = 24) -> str:
    return text if len(text) <= 2 * keep else f"{text[:keep]}...{text[-keep:]}"


def check_path_length(path: Path, option: str, inside: int = 0) -> None:
    """Refuse a path the file system could not create: a name to be made over the limit of its
    file system (NAME_MAX, less the room for a writer's temporary name), or the whole absolute
    path, with `inside` characters more for what the command writes under it, over PATH_MAX."""
    absolute = Path(os.path.abspath(path))
    base = _nearest_existing(absolute)
    name_max = _limit(base, "PC_NAME_MAX", 255) - TEMP_NAME_ROOM
    for part in absolute.parts[len(base.parts):]:  # the names this command would create
        n = len(os.fsencode(part))
        if n > name_max:
            raise UserError(f"{option}: the name {_short(part)} is {n} bytes long, more than "
                            f"the {name_max} a name may have in {base} (its file system's limit, less room for the "
                            "temporary name written first); choose a shorter name")
    path_max = _limit(base, "PC_PATH_MAX", 4096)
    n = len(os.fsencode(str(absolute)))
    if n + inside >= path_max:
        room = f", with {inside} more for the files written inside it" if inside else ""
        raise UserError(f"{option} {_short(str(path))}: the path is {n} bytes long{room}, over this system's limit of "
                        f"{path_max}; choose a shorter path")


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
    check_path_length(path, option)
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
    check_path_length(path, option, inside=INSIDE_FOLDER_ROOM)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path} is a file; expected a folder")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise UserError(f"cannot create {path}: {base} is a file, not a directory")
    why = _can_create_in(base)
    if why is not None:
        raise UserError(f"cannot write into {path}: {base} does not take new files ({why})")
    return path
