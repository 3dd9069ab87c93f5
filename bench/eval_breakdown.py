"""Closed-loop successes per scene, split by what the instruction names: the target's colour and
its kind (read from the words, against the scene's palette and object kinds).

    python bench/eval_breakdown.py runs/ep-suite-s0/eval/eval_info.json [more eval_info.json ...]
    python bench/eval_breakdown.py runs/*/eval/eval_info.json --scenes b1,b2

Prints, per file and scene, successes / episodes for each colour and each kind, and with several
files, the same pooled over them. The names of a multi-object instruction are all counted (for
multi-goal each goal's object and container), so use it on single-target tasks to read a cell.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.scene import COLORS  # noqa: E402

KINDS = ("cube", "cylinder", "cup", "bowl", "ball")


def names_of(instruction: str) -> tuple[list[str], list[str]]:
    """The palette colours and the object kinds an instruction names, in order."""
    words = instruction.lower().replace(",", " ").split()
    return [w for w in words if w in COLORS], [w for w in words if w.rstrip("s") in KINDS]


def tally(episodes: list[dict], scenes: set[str] | None) -> dict[str, dict[str, list[int]]]:
    """scene -> "colour" or "kind" name -> [successes, episodes]."""
    out: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for e in episodes:
        scene = e.get("variant", e.get("scene", "?"))
        if scenes and scene not in scenes:
            continue
        colours, kinds = names_of(e.get("instruction", ""))
        for name in colours[:1] + [k.rstrip("s") for k in kinds[:1]]:
            out[scene][name][0] += int(bool(e["success"]))
            out[scene][name][1] += 1
    return out


def show(title: str, table: dict[str, dict[str, list[int]]]) -> None:
    print(title)
    for scene in sorted(table):
        cells = table[scene]
        colours = [f"{n} {cells[n][0]}/{cells[n][1]}" for n in sorted(cells) if n in COLORS]
        kinds = [f"{n} {cells[n][0]}/{cells[n][1]}" for n in sorted(cells) if n in KINDS]
        print(f"  {scene:6s} " + ", ".join(colours) + ("  |  " + ", ".join(kinds) if kinds else ""))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", type=Path, help="eval_info.json files (geosem eval's)")
    p.add_argument("--scenes", default="", help="comma-separated scenes to keep (default: all)")
    args = p.parse_args(argv)
    scenes = {s for s in args.scenes.split(",") if s} or None
    pooled: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for path in args.files:
        try:
            episodes = json.loads(path.read_text())["episodes"]
        except (OSError, ValueError, KeyError) as e:
            print(f"error: {path} is not a readable eval_info.json ({e})", file=sys.stderr)
            return 1
        table = tally(episodes, scenes)
        show(str(path), table)
        for scene, cells in table.items():
            for name, (k, n) in cells.items():
                pooled[scene][name][0] += k
                pooled[scene][name][1] += n
    if len(args.files) > 1:
        show("pooled", pooled)
    return 0


if __name__ == "__main__":
    sys.exit(main())
