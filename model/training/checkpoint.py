"""Checkpoint layout, atomic writes, the `last` pointer, export and loading (docs/architecture.md).

    RUN_DIR/checkpoints/step_NNNNNNN/   config.json, model.safetensors (EMA, incl. aux heads),
                                        autoencoder.safetensors, stats.json, training_state.pt,
                                        checksums.json
    RUN_DIR/checkpoints/last            text file naming the newest complete step folder
    RUN_DIR/export/                     config.json, model.safetensors (no aux heads),
                                        autoencoder.safetensors, stats.json, checksums.json

A step folder is written under a temporary name (step_NNNNNNN.partial-PID) and renamed when
complete, and `last` is replaced atomically afterwards, so an interrupted save never leaves a
folder that looks complete; a save that finds the disk full removes its temporary folder.
checksums.json, written inside the folder before that rename, holds the SHA-256 of each tensor
file (the weights and the training state); `load`, `summary` and `load_training_state` compare
them, so a flipped bit is refused instead of evaluated. A folder written before checksums existed
has no checksums.json and loads unverified.
`load` gives the weights under this version's tensor names (`rename_tensors`), whatever layout
wrote them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from geosem_common.outputs import disk_writes, remove_quietly, write_atomic
from geosem_common.schema import SchemaError
from model.network.config import ModelConfig

CONFIG = "config.json"
MODEL = "model.safetensors"
AUTOENCODER = "autoencoder.safetensors"
STATS = "stats.json"
TRAINING_STATE = "training_state.pt"
CHECKSUMS = "checksums.json"
LAST = "last"
REQUIRED = (CONFIG, MODEL, AUTOENCODER, STATS)
# The files checksums.json covers: the binary ones, which hold nearly every byte of a checkpoint
# and which nothing else checks (the JSON beside them is the folder's readable description:
# a damaged one fails to parse, and an edited one is the user's to make).
CHECKSUMMED = (MODEL, AUTOENCODER, TRAINING_STATE)


# Tensor-name prefixes of an earlier layout and their names now. The training-only waypoint
# head (pixel_waypoints without pixel_waypoint_input) was the WAM's own `waypoint_head`; the
# pixel pathway holds every waypoint head, so its names no longer depend on the flags.
RENAMED = {"waypoint_head.": "pixel_encoder.waypoint_head."}


def _renamed(name: str) -> str:
    for old, new in RENAMED.items():
        if name.startswith(old):
            return new + name[len(old):]
    return name


def rename_tensors(state: dict) -> dict:
    """A model state dict with every tensor name of an earlier layout (RENAMED) renamed to this
    version's, in the same order; a state dict of this layout comes back equal."""
    return {_renamed(name): tensor for name, tensor in state.items()}


class CheckpointError(SchemaError):
    """A checkpoint is missing, damaged or made for another layout; the message is one sentence.

    A SchemaError so that every `geosem` command reports it as a user error.
    """


def step_dir_name(step: int) -> str:
    return f"step_{step:07d}"


def is_partial(name: str) -> bool:
    """A folder or file a save fills before its rename: NAME.partial-PID or a partial_path
    .NAME.partial-PID (NAME.partial, NAME.tmp and NAME.tmp.npy of earlier versions)."""
    return re.search(r"\.partial(-\d+)?$|\.tmp(\.npy)?$|\.partial-\d+", name) is not None


def state_nbytes(obj) -> int:
    """The bytes of the tensors in a (nested) state dict: about the space saving it takes."""
    if torch.is_tensor(obj):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(state_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(state_nbytes(v) for v in obj)
    return 0


def _file_mode() -> int:
    """The mode open() gives a new file under this process's umask (0644 under the usual 022)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def save_tensors(tensors: dict, path: Path) -> None:
    """A safetensors file (its full disk is a SafetensorError that `full_disk_errno` reads)."""
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path))
    # safetensors creates its files 0600; the weights are as readable as the JSON beside them
    os.chmod(path, _file_mode())


def _save_folder(folder: Path, config: dict, model_sd: dict, ae_sd: dict, stats: dict, extra=None) -> None:
    """Write a complete checkpoint folder atomically (temp folder + rename), its checksums last; a full disk raises
    DiskFull with the folder's size and leaves no temp folder."""
    folder = Path(folder)
    tmp = folder.with_name(f"{folder.name}.partial-{os.getpid()}")
    remove_quietly(tmp)
    with disk_writes(folder, needed=lambda: state_nbytes([model_sd, ae_sd, extra]), partial=tmp):
        tmp.mkdir(parents=True)
        (tmp / CONFIG).write_text(json.dumps(config, indent=2))
        (tmp / STATS).write_text(json.dumps(stats, indent=2))
        save_tensors(model_sd, tmp / MODEL)
        save_tensors(ae_sd, tmp / AUTOENCODER)
        if extra is not None:
            with open(tmp / TRAINING_STATE, "wb") as f:  # to a path, torch reports a full disk as a bare RuntimeError
                torch.save(extra, f)
        write_checksums(tmp)
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)


def save_step(
    run_dir: Path,
    step: int,
    config: dict,
    model_sd: dict,
    ae_sd: dict,
    stats: dict,
    training_state: dict,
    keep: int = 3,
) -> Path:
    """Write checkpoints/step_NNNNNNN, point `last` at it and keep the newest `keep` folders."""
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    folder = root / step_dir_name(step)
    _save_folder(folder, config, model_sd, ae_sd, stats, extra=training_state)
    write_atomic(root / LAST, folder.name + "\n")
    steps = sorted(p for p in root.glob("step_*") if p.is_dir() and not is_partial(p.name))
    for old in steps[:-keep] if keep > 0 else []:
        if old != folder:
            shutil.rmtree(old, ignore_errors=True)
    return folder


# --------------------------------------------------------------------------------------------
# Checksums


def sha256_file(path: Path) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checksums(folder: Path) -> None:
    """checksums.json of a checkpoint folder being written: the SHA-256 of each CHECKSUMMED file in it."""
    folder = Path(folder)
    sums = {name: sha256_file(folder / name) for name in CHECKSUMMED if (folder / name).is_file()}
    (folder / CHECKSUMS).write_text(json.dumps({"sha256": sums}, indent=2))


def _recorded_checksums(folder: Path) -> dict[str, str] | None:
    """name -> SHA-256 from checksums.json; None for a folder written before checksums existed."""
    path = Path(folder) / CHECKSUMS
    if not path.is_file():
        return None
    try:
        sums = json.loads(path.read_text())["sha256"]
        if not isinstance(sums, dict):
            raise TypeError
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        raise CheckpointError(f"checkpoint {folder} has a damaged {CHECKSUMS}, so its weights cannot be verified; "
                              f"delete that file to load them unverified, or use another step folder") from None
    return sums


def verify_checksums(folder: Path, names=CHECKSUMMED) -> None:
    """Compare the files `names` of a checkpoint folder with checksums.json (a folder without one
    passes: it was written before checksums existed); a difference is a one-sentence CheckpointError."""
    folder = Path(folder)
    sums = _recorded_checksums(folder)
    if sums is None:
        return
    for name in names:
        if name not in sums or not (folder / name).is_file():
            continue  # a file the folder lacks is refused by whoever needs it
        if sha256_file(folder / name) != sums[name]:
            if name == TRAINING_STATE:  # read by a resume, which starts from checkpoints/last
                what = "training state"
                fix = f"to resume from an earlier step folder, write its name into {folder.parent / LAST}"
            else:
                what, fix = "weights", "use another step folder or copy the checkpoint again from its source"
            raise CheckpointError(f"checkpoint {folder} has damaged {what}: {name} does not match the SHA-256 that "
                                  f"{CHECKSUMS} recorded when it was saved; {fix}")


def export(step_folder: Path, out: Path, drop_prefixes: tuple[str, ...]) -> Path:
    """A deployable copy of a step folder: no training state, no tensors under drop_prefixes."""
    ck = load(step_folder)
    model_sd = {k: v for k, v in ck.model.items() if not k.startswith(drop_prefixes)}
    config = dict(ck.config)
    config["exported_from"] = str(Path(ck.folder).resolve())
    _save_folder(Path(out), config, model_sd, ck.autoencoder, ck.stats)
    return Path(out)


def remove_partial_folders(run_dir: Path) -> list[Path]:
    """Remove what saves interrupted by a kill left in a run folder (step_N.partial-PID,
    export.partial-PID, .NAME.partial-PID files, the .partial and .tmp names of earlier versions);
    a resume calls it, holding the run folder's lock, before it writes anything."""
    run_dir = Path(run_dir)
    found = [p for folder in (run_dir, run_dir / "checkpoints", run_dir / "cache") if folder.is_dir()
             for p in folder.iterdir() if is_partial(p.name)]
    for p in found:
        remove_quietly(p)
    return found


def last_step_folder(run_dir: Path) -> Path | None:
    """The folder `checkpoints/last` names, or None when the run has no checkpoint yet."""
    pointer = Path(run_dir) / "checkpoints" / LAST
    if not pointer.is_file():
        return None
    folder = pointer.parent / pointer.read_text().strip()
    if not folder.is_dir():
        raise CheckpointError(f"{pointer} names {folder.name}, which does not exist (damaged run folder?)")
    return folder


def resolve(path: Path) -> Path:
    """A run folder (its `last`, else its export), a step folder or an export folder -> the folder."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if is_partial(path.name):
        raise CheckpointError(f"{path} is a checkpoint whose save was cut short; give the run folder or a "
                              "complete step folder")
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a file; expected a run folder, a step folder or an export folder")
    if (path / MODEL).is_file() or ((path / CONFIG).is_file() and (path / STATS).is_file()):
        return path
    last = last_step_folder(path)
    if last is not None:
        return last
    if (path / "export" / MODEL).is_file():
        return path / "export"
    raise CheckpointError(
        f"{path} is neither a run folder with checkpoints/last, a step folder nor an export folder"
    )


def file_fingerprint(path: Path, full_hash_below: int = 512 << 20) -> str:
    """Content hash for files under 512 MiB (every CPU preset), size + mtime above (the 5B preset's
    weights would take a minute to hash on every call)."""
    st = Path(path).stat()
    if st.st_size <= full_hash_below:
        return sha256_file(path)
    return f"{st.st_size}:{st.st_mtime_ns}"


def fingerprint(path: Path) -> str:
    """What a checkpoint is, whatever path names it: a hash of its config, weights and statistics.

    A run folder, its `last` step folder and that folder under another spelling give the same
    fingerprint; the same path after more training gives another.
    """
    folder = resolve(path)
    parts = [f"{name}={file_fingerprint(folder / name) if (folder / name).is_file() else 'missing'}"
             for name in REQUIRED]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:20]


@dataclass(frozen=True)
class Summary:
    """What a caller checks before it loads a checkpoint's weights (read from its config.json)."""

    folder: Path
    fingerprint: str
    resolution: int  # camera images it was trained on (square, pixels)
    chunk_size: int
    variant: str
    preset: str
    step: int | None  # None for an export
    waypoint_input: bool = False  # a pixel pathway whose waypoint head feeds the experts (grasp_hold)


def step_of(folder: Path) -> int | None:
    name = Path(folder).name
    digits = name[len("step_"):]
    return int(digits) if name.startswith("step_") and digits.isdigit() else None


def summary(path: Path) -> Summary:
    """A checkpoint's fingerprint and the settings a harness must match, without its weights."""
    folder = resolve(path)
    verify_checksums(folder, (MODEL, AUTOENCODER))
    config = read_config(folder)
    cfg = model_config(config, folder)
    check_layout(config, cfg.cameras, cfg.action_dim, cfg.state_dim)
    resolution = int(config.get("layout", {}).get("resolution", cfg.image_size)[0])
    return Summary(folder, fingerprint(folder), resolution, int(cfg.chunk_size),
                   str(config.get("variant", cfg.variant)), str(config.get("preset", cfg.preset)), step_of(folder),
                   bool(cfg.pixel_waypoint_input))


@dataclass
class Checkpoint:
    folder: Path
    config: dict
    model: dict  # name -> tensor
    autoencoder: dict
    stats: dict
    has_training_state: bool


def load(path: Path, map_location: str = "cpu") -> Checkpoint:
    """Load any checkpoint form; a missing or unreadable file is a one-sentence CheckpointError."""
    folder = resolve(path)
    missing = [name for name in REQUIRED if not (folder / name).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint {folder} is missing {', '.join(missing)}")
    try:
        config = json.loads((folder / CONFIG).read_text())
        stats = json.loads((folder / STATS).read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"checkpoint {folder} has an unreadable JSON file ({e.msg})") from None
    verify_checksums(folder, (MODEL, AUTOENCODER))
    try:
        model_sd = load_file(str(folder / MODEL), device=map_location)
        ae_sd = load_file(str(folder / AUTOENCODER), device=map_location)
    except Exception as e:  # safetensors raises its own error types for truncated headers
        raise CheckpointError(f"checkpoint {folder} has damaged weights ({type(e).__name__}: {e})") from None
    return Checkpoint(folder, config, rename_tensors(model_sd), ae_sd, stats, (folder / TRAINING_STATE).is_file())


def load_training_state(folder: Path) -> dict:
    """training_state.pt of a step folder. One written with tensors under RENAMED's old names is
    refused: its optimizer state lists the parameters in that layout's order, which this model's
    order does not follow (its weights still load through `load`)."""
    path = Path(folder) / TRAINING_STATE
    if not path.is_file():
        raise CheckpointError(f"{folder} has no {TRAINING_STATE}: an export cannot be resumed")
    verify_checksums(folder, (TRAINING_STATE,))
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise CheckpointError(f"{path} is damaged ({type(e).__name__})") from None
    old = [name for name in state.get("model", {}) if name.startswith(tuple(RENAMED))]
    if old:
        raise CheckpointError(f"{path} keeps the training-only waypoint head under its earlier name ({old[0]}), "
                              "so its optimizer state does not fit this version and the run cannot be resumed; "
                              "its checkpoints still load for eval, probe and export")
    return state


def read_config(folder: Path) -> dict:
    """A checkpoint folder's config.json (the run config it was trained with), without its weights."""
    try:
        return json.loads((Path(folder) / CONFIG).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {folder} has no readable {CONFIG} ({e})") from None


def model_config(config: dict, folder: Path) -> ModelConfig:
    """The ModelConfig a run config (config.json of a run or checkpoint folder) describes: the one
    reader of the "model" section for everything that loads a trained network."""
    if "model" not in config:
        raise CheckpointError(f"{Path(folder) / CONFIG} has no model section: not a geosem checkpoint")
    try:
        return ModelConfig.from_dict(config["model"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{Path(folder) / CONFIG} holds a model config this version cannot read ({e})") from None


def check_layout(config: dict, cameras, action_dim: int, state_dim: int) -> None:
    """Refuse a checkpoint trained for another camera set, action or state size."""
    layout = config.get("layout", {})
    want = {"cameras": list(cameras), "action_dim": int(action_dim), "state_dim": int(state_dim)}
    diff = [f"{k} {layout.get(k)} (needed {v})" for k, v in want.items() if layout.get(k) != v]
    if diff:
        raise CheckpointError(f"this checkpoint was trained for another layout: {'; '.join(diff)}")
