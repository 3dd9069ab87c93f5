"""eval_info.json: the records of one output folder, rewritten atomically after every episode.

One record per episode and the aggregates. A rerun with the same output folder skips the episodes
already recorded, so an interrupted evaluation continues where it stopped; a folder evaluated
under another protocol (seed, n_action_steps, resolution, max_steps) is refused.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

from sim.evaluation.config import EpisodeJob, EvalConfig, plan_jobs
from sim.evaluation.episode import EpisodeRecord
from sim.evaluation.stats import summarize

EVAL_INFO = "eval_info.json"
EVAL_INFO_VERSION = 1
# The file's names for what the code calls scenes (format version 1).
_CONFIG_ON_DISK = {"scenes": "variants"}

# What eval_info.json's "policies" section keeps of a policy when it has it ("variant": the model variant).
POLICY_FIELDS = ("chunk_size", "n_action_steps", "resolution", "variant", "preset", "step")


class EvalResumeError(ValueError):
    """An output folder holds an evaluation made with another protocol; the message says which."""


def describe_policy(policy, path: str | None, **known) -> dict:
    """A policy's entry in the "policies" section: its kind, path, and POLICY_FIELDS it has
    (`known` values first, then the policy's attributes)."""
    info = {"kind": "checkpoint" if path else "expert"}
    if path:
        info["path"] = str(Path(path).resolve())
    for name in POLICY_FIELDS:
        value = known.get(name, getattr(policy, name, None))
        if isinstance(value, (int, float, str, bool)):
            info[name] = value
    return info


def config_to_json(config: EvalConfig) -> dict:
    return {_CONFIG_ON_DISK.get(k, k): v for k, v in asdict(config).items()}


def record_order(r: EpisodeRecord):
    return (r.policy, r.task, r.scene, r.index)


class EvalLog:
    """The records of one output folder, kept on disk in eval_info.json after every change."""

    def __init__(self, out: Path | None, config: EvalConfig, policy_info: dict[str, dict]):
        self.out = Path(out) if out is not None else None
        self.config = config
        self.policy_info = dict(policy_info)
        self.records: dict[tuple, EpisodeRecord] = {}
        if self.out is not None and (self.out / EVAL_INFO).exists():
            self._load()

    @property
    def path(self) -> Path | None:
        return self.out / EVAL_INFO if self.out is not None else None

    def _load(self) -> None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise EvalResumeError(f"{self.path} exists but is not readable JSON ({e}); remove it or use another --out")
        if data.get("version") != EVAL_INFO_VERSION:
            raise EvalResumeError(
                f"{self.path} has format version {data.get('version')}, expected {EVAL_INFO_VERSION}; use another --out"
            )
        old = data.get("protocol", {})
        new = self.config.protocol()
        diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
        if diff:
            what = ", ".join(f"{k}={a} there but {b} now" for k, (a, b) in diff.items())
            raise EvalResumeError(f"{self.out} holds an evaluation with another protocol ({what}); use another --out")
        for label, info in data.get("policies", {}).items():
            self.policy_info.setdefault(label, info)
        for r in data.get("episodes", []):
            rec = EpisodeRecord.from_json(r)
            self.records[rec.key()] = rec

    def done(self, job: EpisodeJob) -> bool:
        return job.key() in self.records

    def add(self, record: EpisodeRecord) -> None:
        self.records[record.key()] = record
        self.write()

    def write(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        data = {
            "version": EVAL_INFO_VERSION,
            "protocol": self.config.protocol(),
            "config": config_to_json(self.config),
            "policies": self.policy_info,
            "aggregates": summarize(self.records.values()),
            "episodes": [r.to_json() for r in sorted(self.records.values(), key=record_order)],
        }
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)  # atomic on POSIX: readers see the old or the new file

    def selected(self, config: EvalConfig, labels: Iterable[str]) -> list[EpisodeRecord]:
        """The records this call asked for (a folder may also hold earlier, wider evaluations)."""
        wanted = {j.key() for j in plan_jobs(config, labels)}
        return [r for k, r in self.records.items() if k in wanted]
