"""bench/eval_breakdown.py: closed-loop successes split by the target the instruction names."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent.parent / "bench"))

import eval_breakdown as B  # noqa: E402


def _episode(scene: str, instruction: str, success: bool) -> dict:
    return {"variant": scene, "instruction": instruction, "success": success}


def test_successes_are_split_by_the_named_colour_and_kind(tmp_path, capsys):
    episodes = [_episode("b1", "pick up the orange cube and put it in the bowl", False),
                _episode("b1", "pick up the orange cylinder and put it in the bowl", True),
                _episode("b1", "pick up the blue cube and put it in the bowl", True),
                _episode("base", "pick up the orange cube and put it in the bowl", True)]
    table = B.tally(episodes, None)
    assert table["b1"]["orange"] == [1, 2] and table["b1"]["blue"] == [1, 1]
    assert table["b1"]["cube"] == [1, 2] and table["b1"]["cylinder"] == [1, 1]
    assert table["base"]["orange"] == [1, 1] and "bowl" not in table["b1"]  # the target only, not the container
    assert set(B.tally(episodes, {"base"})) == {"base"}
    path = tmp_path / "eval_info.json"
    path.write_text(json.dumps({"episodes": episodes}))
    assert B.main([str(path), str(path), "--scenes", "b1"]) == 0
    out = capsys.readouterr().out
    assert "orange 1/2" in out and "pooled" in out and "orange 2/4" in out and "base" not in out


def test_an_unreadable_file_is_one_line_and_a_failure(tmp_path, capsys):
    bad = tmp_path / "eval_info.json"
    bad.write_text("{")
    assert B.main([str(bad)]) == 1
    assert "is not a readable eval_info.json" in capsys.readouterr().err
