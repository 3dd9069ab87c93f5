"""What a training run reports as it goes: RUN_DIR/metrics.jsonl, and the error that stops it."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path


class NonFiniteLoss(RuntimeError):
    """The loss became NaN or inf; the message names the step and the last good checkpoint."""


@dataclass
class MetricsLog:
    """One JSON record per line, each stamped with the seconds since the log was opened; a log
    without a path (other DDP ranks, tests) writes nothing."""

    path: Path | None

    t0: float = field(default_factory=time.time)

    def write(self, record: dict) -> None:
        if self.path is None:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({**record, "elapsed_s": round(time.time() - self.t0, 3)}) + "\n")
