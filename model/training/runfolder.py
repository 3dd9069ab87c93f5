"""A run folder's one writer, and what a full disk leaves of it.

    with hold_run_folder(run_dir, dist):          # rank 0 locks RUN_DIR; every rank is refused alike
        ...
    except DiskFull as e:
        raise after_full_disk(e, run_dir, fresh)  # what is kept, said in the error; a fresh run
                                                  # with nothing finished leaves no folder
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

import torch.distributed as tdist

from geosem_common.outputs import DiskFull, OutputBusy, OutputLock
from model.training import checkpoint as ckpt
from model.training.autoencoder_stage import AUTOENCODER_FILE
from model.training.distributed import Dist


@contextlib.contextmanager
def hold_run_folder(run_dir: Path, dist: Dist):
    """Rank 0 holds RUN_DIR's lock for the block (re-entrant in one process); when another
    process holds it, every rank raises the same OutputBusy (the others learn it from rank 0,
    instead of waiting for it at the next barrier)."""
    lock = OutputLock(run_dir, "geosem train")
    refused = None
    if dist.main:
        try:
            lock.acquire()
        except OutputBusy as e:
            refused = e
    if dist.enabled:
        box = [None if refused is None else (refused.pid, refused.command)]
        tdist.broadcast_object_list(box, src=0)
        if box[0] is not None and refused is None:
            refused = OutputBusy(run_dir, *box[0])
    if refused is not None:
        raise refused
    try:
        yield
    finally:
        lock.release()  # a no-op on the ranks that never took it


def after_full_disk(e: DiskFull, run_dir: Path, fresh: bool) -> DiskFull:
    """The error of a run stopped by a full disk, saying what of the run is kept.

    Every writer has already removed what it had not finished (ckpt.remove_partial_folders is a
    second sweep). A fresh run (its folder new or emptied by --overwrite) that finished neither a
    checkpoint nor its autoencoder stage leaves no folder: there is nothing a resume would skip.
    """
    run_dir = Path(run_dir)
    if run_dir.is_dir():
        ckpt.remove_partial_folders(run_dir)
    again = f"free some space, then `geosem train --out {run_dir} --resume` continues it"
    try:
        last = ckpt.last_step_folder(run_dir) if run_dir.is_dir() else None
    except ckpt.CheckpointError:
        last = None
    if last is not None:
        return e.replace(kept=f"the run is kept at its last complete checkpoint {last.name}; {again}")
    if (run_dir / AUTOENCODER_FILE).is_file():
        return e.replace(kept=f"the run is kept with its finished autoencoder stage and no checkpoint yet; {again}")
    if fresh:
        shutil.rmtree(run_dir, ignore_errors=True)
        return e.replace(kept=f"nothing was finished, so {run_dir} is removed; free some space and run it again")
    return e.replace(kept=f"no checkpoint was written yet; {again}")


def remove_unstarted_run(out: Path, existed: bool) -> None:
    """Remove what a new run wrote into `out` before it failed, unless it already holds a
    checkpoint or a finished stage 1 (work to keep); an empty folder the user made is kept."""
    if not out.is_dir() or (out / "checkpoints").exists() or (out / AUTOENCODER_FILE).exists():
        return
    if not existed:
        shutil.rmtree(out, ignore_errors=True)
        return
    for p in out.iterdir():
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
