"""A summary of a dataset file (what `geosem dataset info` prints): episodes, steps, tasks,
instructions and the semantic class histogram."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from geosem_common.schema import SchemaError, masks_without_episode, read_masks, validate


def summarize(path: Path, max_frames: int = 2000) -> dict:
    """Episodes, steps, instructions and the class histogram (pixel share per class).

    The histogram reads every k-th frame so that it stays fast on a large file (at most
    max_frames frames per camera), so a damaged chunk elsewhere goes unseen: check_chunks reads
    them all. Tasks are counted per "task/scene".
    """
    import h5py  # heavy, loaded where used (as geosem_common.schema does)

    info = validate(path)
    names = info.class_names
    counts = np.zeros(len(names), np.int64)
    instructions: dict[str, int] = {}
    tasks: dict[str, int] = {}
    successes = 0
    total = sum(info.lengths)
    stride = max(1, total // max_frames)
    with h5py.File(path, "r") as f:
        for name in info.episodes:
            g = f["data"][name]
            text = str(g.attrs["instruction"])
            instructions[text] = instructions.get(text, 0) + 1
            key = f"{g.attrs['task']}/{g.attrs['variant']}"  # the file format's name for the scene
            tasks[key] = tasks.get(key, 0) + 1
            successes += bool(g.attrs["success"])
            if info.has_seg:
                for cam in info.cameras:
                    try:
                        seg = g["obs"][f"{cam}_seg"][::stride]
                    except OSError as e:
                        raise SchemaError(f"{path}: {name}/obs/{cam}_seg cannot be read ({e}); "
                                          f"`geosem dataset check {path}` lists the damaged chunks") from None
                    counts += np.bincount(seg.reshape(-1), minlength=len(names))[: len(names)]
        attrs = dict(f["data"].attrs)
        try:
            masks = read_masks(f)
        except OSError as e:
            raise SchemaError(f"{path}: /mask cannot be read ({e}); `geosem dataset check {path}` lists the damaged "
                              "chunks") from None
    present = set(info.episodes)
    share = counts / max(counts.sum(), 1)
    return {
        "path": str(path),
        "episodes": len(info.episodes),
        "steps": int(total),
        "mean_length": float(np.mean(info.lengths)),
        "successes": successes,
        "cameras": list(info.cameras),
        "resolution": list(info.resolution),
        "control_hz": info.control_hz,
        "suite": info.suite,
        "tasks": tasks,
        "instructions": instructions,
        "class_share": {n: float(s) for n, s in zip(names, share)} if info.has_seg else None,
        "action_convention": str(attrs.get("action_convention", "")),
        "intrinsics": json.loads(attrs["intrinsics"]),
        # the episodes each filter key (/mask/train, /mask/valid) lists that the file holds, and
        # those it lists that it does not (an episode deleted after collection)
        "splits": {key: sum(n in present for n in names) for key, names in masks.items()},
        "splits_missing": masks_without_episode(masks, info.episodes),
    }


def check_chunks(path: Path) -> dict:
    """Read every chunk of every array of a dataset file; what `geosem dataset check` reports.

    Returns {"arrays": n, "chunks": n, "bytes": n, "damaged": [(array, chunk index, error)],
    "masks_missing": {filter key: names it lists that are not episodes of the file}}.
    A chunk is damaged when it cannot be decompressed or fails its checksum (files written by
    `geosem collect` carry one per chunk; older files only fail when decompression does).
    """
    import h5py

    info = validate(path)
    report = {"arrays": 0, "chunks": 0, "bytes": 0, "damaged": [], "masks_missing": {}}

    def read(name: str, obj) -> None:
        if not isinstance(obj, h5py.Dataset):
            return
        report["arrays"] += 1
        slices = list(obj.iter_chunks()) if obj.chunks is not None else [()]
        for i, where in enumerate(slices):
            try:
                report["bytes"] += obj[where].nbytes
            except OSError as e:
                report["damaged"].append((name, i, str(e).split("(", 1)[-1].rstrip(")") or str(e)))
            report["chunks"] += 1

    with h5py.File(path, "r") as f:
        f.visititems(read)
        try:
            report["masks_missing"] = masks_without_episode(read_masks(f), info.episodes)
        except OSError:
            pass  # a damaged mask is one of the damaged chunks, reported as such
    return report
