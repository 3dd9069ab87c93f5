"""eval_info.json keys its episodes by what a policy is (a checkpoint's content fingerprint), not by
the path it was given as: another checkpoint at a recorded path is refused unless rerun, the same
checkpoint under another spelling reuses its episodes, and older files stay readable."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from fakes import write_checkpoint, write_dataset
from sim.evaluation.config import EvalConfig
from sim.evaluation.evaluate import evaluate
from sim.evaluation.log import EvalResumeError

TASK = "easy-pick"


class Hold:
    """Keeps the TCP where it is, and notes the seed of every episode it plays: a cheap policy for
    the bookkeeping under test, which tells what really ran."""

    def __init__(self, played: list):
        self.played = played

    def reset(self, seed=None):
        self.played.append(seed)

    def act(self, obs):
        return np.concatenate([obs["ee_pos"], obs["ee_rot6d"], [0.0]]).astype(np.float32)[None]


def config(**kw):
    return EvalConfig(tasks=(TASK,), scenes=("base",), episodes=2, resolution=16, max_steps=2, **kw)


def info(path, fingerprint):
    return {"kind": "checkpoint", "path": f"/abs/{path}", "fingerprint": fingerprint}


def run(out, label, fingerprint, path="runs/a", **kw):
    """The evaluation's result, and the seeds of the episodes it really played."""
    played: list = []
    result = evaluate(config(), {label: functools.partial(Hold, played)}, out,
                      policy_info={label: info(path, fingerprint)}, progress=False, **kw)
    return result, played


def test_a_changed_checkpoint_is_refused_then_rerun_when_asked(tmp_path):
    first, played = run(tmp_path, "runs/a", "f1")
    assert len(first.records) == 2 and {r.fingerprint for r in first.records} == {"f1"}
    assert sorted(played) == sorted(r.seed for r in first.records)
    with pytest.raises(EvalResumeError, match="the checkpoint at runs/a is not the one .* holds episodes of "
                                              r"\(fingerprint f1 there, f2 now\); pass --rerun"):
        run(tmp_path, "runs/a", "f2")
    again, replayed = run(tmp_path, "runs/a", "f2", rerun=True)
    saved = json.loads((tmp_path / "eval_info.json").read_text())
    assert {e["fingerprint"] for e in saved["episodes"]} == {"f2"} and len(saved["episodes"]) == 2
    assert sorted(replayed) == sorted(played)  # both episodes really played again
    assert saved["policies"]["runs/a"]["fingerprint"] == "f2"


def test_the_same_checkpoint_under_another_spelling_reuses_its_episodes(tmp_path):
    first, _ = run(tmp_path, "runs/a", "f1")
    second, played = run(tmp_path, "./runs/a/", "f1", path="runs/a/checkpoints/step_0000001")
    assert played == [] and len(second.records) == 2  # none played again: the stored ones are reused
    assert [r.seed for r in second.records] == [r.seed for r in first.records]
    assert {r.policy for r in second.records} == {"./runs/a/"}  # shown under the name given now
    assert "./runs/a/" in second.table


def test_an_older_file_without_fingerprints_stays_readable(tmp_path):
    run(tmp_path, "runs/a", "f1")
    path = tmp_path / "eval_info.json"
    saved = json.loads(path.read_text())
    for e in saved["episodes"]:
        del e["fingerprint"]
    for p in saved["policies"].values():
        del p["fingerprint"]
    path.write_text(json.dumps(saved))
    # a checkpoint recorded without a fingerprint cannot be trusted to be the one given now ...
    with pytest.raises(EvalResumeError, match="without a fingerprint"):
        run(tmp_path, "runs/a", "f1")
    # ... but the file reads, and another policy adds its episodes beside the old ones
    result = evaluate(config(), {"runs/b": functools.partial(Hold, [])}, tmp_path,
                      policy_info={"runs/b": info("runs/b", "g1")}, progress=False)
    assert len(result.records) == 2
    assert len(json.loads(path.read_text())["episodes"]) == 4


def test_the_cli_evaluates_a_checkpoint_spelled_twice_once(tmp_path):
    from geosem_cli.eval import inspect_checkpoints

    run_dir = write_checkpoint(tmp_path / "run", write_dataset(tmp_path / "d.hdf5"))
    step = run_dir / "checkpoints" / "step_0000001"
    found, notes = inspect_checkpoints([str(run_dir), str(step), str(run_dir) + "/"], "cpu")
    assert list(found) == [str(run_dir)]
    assert len(notes) == 2 and all("is the same checkpoint as" in n for n in notes)
