"""What a training run reports as it goes: RUN_DIR/metrics.jsonl, and the error that stops it."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from geosem_common.outputs import disk_writes, write_all, write_atomic


class NonFiniteLoss(RuntimeError):
    """The loss became NaN or inf; the message names the step and the last good checkpoint."""


@dataclass
class MetricsLog:
    """One JSON record per line, each stamped with the seconds since the log was opened; a log
    without a path (other DDP ranks, tests) writes nothing."""

    path: Path | None

    t0: float = field(default_factory=time.time)

    def write(self, record: dict) -> None:
        """Append one line, whole or not at all: a full disk raises DiskFull and leaves the file
        as it was before the line (cut back to its size before)."""
        if self.path is None:
            return
        line = (json.dumps({**record, "elapsed_s": round(time.time() - self.t0, 3)}) + "\n").encode()
        with disk_writes(self.path, needed=len(line)):
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            try:
                start = os.fstat(fd).st_size
                try:
                    write_all(fd, line)
                except OSError:
                    os.ftruncate(fd, start)
                    raise
            finally:
                os.close(fd)

    def rewind(self, resumed_step: int | None, stage1_done: bool) -> int:
        """Before a resume: keep only the records of what the resume does not redo; returns
        how many were dropped.

        A resume continues from its last checkpoint (resumed_step; None before the first one)
        and retrains stage 1 unless it had finished, so the records written after those points
        would otherwise appear twice. A line cut short by a killed process is dropped as well.
        """
        if self.path is None or not self.path.is_file():
            return 0
        kept, dropped = [], 0
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                dropped += 1
                continue
            if keep_on_resume(record, resumed_step, stage1_done):
                kept.append(line)
            else:
                dropped += 1
        if dropped:
            write_atomic(self.path, "".join(line + "\n" for line in kept))
        return dropped


def keep_on_resume(record: dict, resumed_step: int | None, stage1_done: bool) -> bool:
    """Whether a metrics record stays when a run resumes from resumed_step (None: no checkpoint)."""
    if record.get("stage") == "autoencoder":
        return stage1_done
    return resumed_step is not None and int(record.get("step", 0)) <= resumed_step
