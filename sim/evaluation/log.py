"""eval_info.json: the records of one output folder, rewritten atomically after every episode.

One record per episode and the aggregates. A rerun with the same output folder skips the episodes
already recorded, so an interrupted evaluation continues where it stopped; a folder evaluated
under another protocol (seed, n_action_steps, resolution, max_steps) is refused, and so is a
checkpoint whose content changed since its episodes were recorded (unless asked to rerun it).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

from geosem_common.lifetime import remove_stale_partials, remove_stale_partials_in
from geosem_common.outputs import write_atomic
from sim.evaluation.config import EpisodeJob, EvalConfig, is_planned
from sim.evaluation.episode import EpisodeRecord
from sim.evaluation.stats import summarize

EVAL_INFO = "eval_info.json"
EVAL_INFO_VERSION = 1
# The file's names for what the code calls scenes (format version 1).
_CONFIG_ON_DISK = {"scenes": "variants"}

# What eval_info.json's "policies" section keeps of a policy when it has it ("variant": the model variant).
# Protocol settings added later, and their value for a file written before they existed.
PROTOCOL_DEFAULTS = {"grasp_hold": 0.0, "grasp_hold_from": 0.0}
POLICY_FIELDS = ("chunk_size", "n_action_steps", "resolution", "variant", "preset", "step")


class EvalResumeError(ValueError):
    """An output folder holds an evaluation made with another protocol; the message says which."""


def describe_policy(policy, path: str | None, fingerprint: str | None = None, **known) -> dict:
    """A policy's entry in the "policies" section: its kind, path, fingerprint (a checkpoint's
    content hash; "expert" for the scripted expert) and POLICY_FIELDS it has (`known` values
    first, then the policy's attributes)."""
    info = {"kind": "checkpoint" if path else "expert"}
    if path:
        info["path"] = str(Path(path).resolve())
    info["fingerprint"] = fingerprint if path else "expert"
    for name in POLICY_FIELDS:
        value = known.get(name, getattr(policy, name, None))
        if isinstance(value, (int, float, str, bool)):
            info[name] = value
    return info


def config_to_json(config: EvalConfig) -> dict:
    return {_CONFIG_ON_DISK.get(k, k): v for k, v in asdict(config).items()}


def record_order(r: EpisodeRecord):
    return (r.policy, r.task, r.scene, r.index)


def identity(label: str, info: dict) -> str:
    """What a policy's records are keyed by: its fingerprint, else (older files) its label."""
    return info.get("fingerprint") or label


class EvalLog:
    """The records of one output folder, kept on disk in eval_info.json after every change.

    Records are keyed by the policy's fingerprint (a checkpoint's content, see describe_policy),
    not by the path it was given as: the same checkpoint spelled two ways shares its records, and
    another checkpoint at a path evaluated before is refused (or, with rerun, evaluated again).
    """

    def __init__(self, out: Path | None, config: EvalConfig, policy_info: dict[str, dict], rerun: bool = False):
        self.out = Path(out) if out is not None else None
        self.config = config
        self.policy_info = dict(policy_info)
        self.rerun = rerun
        self.ids = {label: identity(label, info) for label, info in self.policy_info.items()}
        self.records: dict[tuple, EpisodeRecord] = {}
        self.flushed = 0  # how many records eval_info.json holds
        if self.out is not None and (self.out / EVAL_INFO).exists():
            self._load()
            self.flushed = len(self.records)

    def remove_leftovers(self) -> None:
        """Remove what writes cut short by a kill left (the writer of the folder calls it, holding
        its lock): eval_info.json's partial files, and the videos' of workers that are gone."""
        if self.out is None:
            return
        remove_stale_partials(self.path)
        (self.out / (EVAL_INFO + ".tmp")).unlink(missing_ok=True)  # the name of earlier versions
        if (self.out / "videos").is_dir():
            remove_stale_partials_in(self.out / "videos")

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
        old = {**PROTOCOL_DEFAULTS, **data.get("protocol", {})}
        new = self.config.protocol()
        diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
        if diff:
            what = ", ".join(f"{k}={a} there but {b} now" for k, (a, b) in diff.items())
            raise EvalResumeError(f"{self.out} holds an evaluation with another protocol ({what}); use another --out")
        theirs = data.get("policies", {})
        stale = self._changed(theirs)
        mine = set(self.ids.values())
        relabel = {}  # their identity -> our label, for a policy given under another spelling now
        for label, ident in self.ids.items():
            relabel.setdefault(ident, label)
        for label, info in theirs.items():
            ident = identity(label, info)
            if ident not in stale and ident not in mine:
                self.policy_info.setdefault(label, info)  # an earlier call's policy: kept as it was
        for r in data.get("episodes", []):
            rec = EpisodeRecord.from_json(r)
            if rec.fingerprint is None:  # an older file: the policy's entry says what it was
                rec.fingerprint = theirs.get(rec.policy, {}).get("fingerprint")
            ident = rec.fingerprint or rec.policy
            if ident in stale:
                continue  # a rerun replaces the episodes of a checkpoint that changed
            rec.policy = relabel.get(ident, rec.policy)
            self.records[rec.key()] = rec

    def _changed(self, theirs: dict[str, dict]) -> set[str]:
        """Identities in the file of checkpoints whose path now holds other content: refused
        in one sentence, or (rerun) returned so that their records are dropped."""
        stale = set()
        for label, info in self.policy_info.items():
            path, ident = info.get("path"), self.ids[label]
            for their_label, their in theirs.items():
                their_ident = identity(their_label, their)
                if path is None or their.get("path") != path or their_ident == ident:
                    continue
                if not self.rerun:
                    was = (f"fingerprint {their_ident[:12]} there, {ident[:12]} now" if their.get("fingerprint")
                           else "it was evaluated without a fingerprint, by an older geosem")
                    raise EvalResumeError(
                        f"the checkpoint at {label} is not the one {self.out} holds episodes of ({was}); pass "
                        f"--rerun to evaluate it again there, or use another --out")
                stale.add(their_ident)
        return stale

    def key(self, job: EpisodeJob) -> tuple:
        return (self.ids.get(job.policy, job.policy), job.task, job.scene, job.seed)

    def done(self, job: EpisodeJob) -> bool:
        return self.key(job) in self.records

    def add(self, record: EpisodeRecord) -> None:
        record.fingerprint = self.ids.get(record.policy, record.fingerprint)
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
        # atomic on POSIX: readers see the old or the new file, and so does a full disk
        n = self.flushed
        kept = (f"the {n} episode{'s' * (n != 1)} recorded before {'are' if n != 1 else 'is'} kept in it" if n
                else "no episode was recorded")
        write_atomic(self.path, json.dumps(data, indent=1), fsync=True, kept=kept)
        self.flushed = len(self.records)

    def selected(self, config: EvalConfig, labels: Iterable[str]) -> list[EpisodeRecord]:
        """The records this call asked for (a folder may also hold earlier, wider evaluations)."""
        ids = {self.ids.get(label, label) for label in labels}
        return [r for (ident, *_), r in self.records.items()
                if ident in ids and is_planned(config, r.task, r.scene, r.index, r.seed)]


def check_resume(out: Path | None, config: EvalConfig, policy_info: dict[str, dict], rerun: bool = False) -> None:
    """Raise EvalResumeError now, before any policy loads, when `out` cannot be continued with
    this config and these policies (what evaluate() would refuse)."""
    if out is not None and (Path(out) / EVAL_INFO).exists():
        EvalLog(out, config, policy_info, rerun=rerun)
