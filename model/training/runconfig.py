"""The configuration of a training run: the network (ModelConfig), its optimization
(TrainConfig) and its data (paths and their Layout), as nested dataclasses.

    cfg = resolve_run_config(["demos.hdf5"], "geosem", "tiny", file_config, {"lr": 3e-4, "depth": 6},
                             recipe="pathway")          # a named recipe (model/training/recipes.py)
    cfg = add_layout(cfg)                                # check the datasets, record their layout
    cfg.to_dict()                                        # RUN_DIR/config.json
    cfg = resolve_for_resume(run_dir, [], None, None, {}, {"steps": 8000})   # the run's own config

Resolution order: the preset (model.network.config.PRESETS: network sizes and training defaults), the
variant's loss weights, the recipe's overrides (model.training.recipes.RECIPES; none without a
recipe), the `model` and `train` sections of a config file, then `key=value` overrides (`lr` and
`depth` find their section; `autoencoder.latent_channels` goes deeper).
Values are type-checked against the dataclass annotations (model/training/overrides.py), then the
dataclasses' own __post_init__ checks run once on the whole config.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from geosem_common import schema
from model.training import data as D
from model.training.augment import AugmentSpec
from model.network.config import GRAD_SURGERIES, PRESETS, ModelConfig, drop_removed, make_config
from model.training.overrides import ConfigError, check_section, leaves, set_path
from model.training.recipes import recipe_overrides


AE_WEIGHTS = ("none", "median", "objects")
# TrainConfig options a config.json of an earlier run may still hold, with the one value this
# version implements (model.network.config.drop_removed drops them on load, refuses other values).
REMOVED_TRAIN_OPTIONS = {"pathway_clip": 0.0}


@dataclass
class TrainConfig:
    """Everything about optimization and bookkeeping; the network lives in ModelConfig."""

    steps: int = 2000  # WAM optimizer steps
    ae_steps: int = 1000  # autoencoder optimizer steps (stage 1)
    batch_size: int = 32  # global batch (split across DDP ranks)
    ae_batch_size: int = 32
    # The autoencoder is fully convolutional: it trains on random square crops of the mosaics
    # (0 = whole mosaics). A 48 px crop costs 1/8 of a 96 x 192 mosaic per sample.
    ae_crop: int = 48
    # Stage 1's reconstruction loss weighs foreground pixels (1 + ae_weight_gain) times more, and
    # ae_focus of the crops are centred on a foreground pixel. Foreground: "median", pixels that
    # differ from the dataset's per-pixel median image (label-free); "objects", the pixels of the
    # manipulated objects from the recorded segmentation (stage 1 then sees object masks; the WAM
    # stage never does); "none", a plain pixel average (small objects are then mostly lost).
    ae_weight: str = "none"
    ae_weight_gain: float = 20.0
    ae_focus: float = 0.0
    lr: float = 1e-4  # reference default; presets may override (model.network.config.PRESETS)
    ae_lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.01
    warmup_frac: float = 0.05
    grad_clip: float = 1.0
    # > 0 (ours): the pixel pathway's lr (its waypoint head included), under the same warmup and
    # cosine; 0: the pathway trains at `lr` like the rest (model/training/schedule.py).
    pathway_lr: float = 0.0
    # Label-free augmentation of the current frame's pixels (model/training/augment.py; ours): colour
    # jitter of strength augment_color on a share augment_color_share of each batch, and a random
    # convolution on a share augment_conv; drawn from (seed, step), so the same for every variant.
    augment_color: float = 0.0
    augment_color_share: float = 1.0
    augment_conv: float = 0.0
    # A separate arm, since it reads the recorded segmentation: the share of each batch whose
    # background (empty background, table, mat) is replaced by a random texture.
    augment_background: float = 0.0
    augment_background_cells: int = 16  # the random textures' finest grid, cells per side
    augment_background_sharp: float = 0.0  # share of the textures thresholded to two full colours
    augment_background_camouflage: float = 0.0  # share of the textures with the objects' own colour in them
    augment_background_flat: float = 0.0  # share of the textures that are one uniform colour
    # True: the augmented pixels are a second stream beside the clean ones, read by the pathway's
    # waypoint loss only (SVEA); False: they replace the batch's pixels.
    augment_stream: bool = False
    # The share of the second stream recoloured, objects and the instruction's colour words by one
    # permutation of the colour names (model/training/recolor.py; a labelled arm: instance ids).
    augment_recolor: float = 0.0
    # The share of the samples without future frames whose current frame the experts (and the
    # pathway) read augmented, its stage-1 latent re-encoded (augment.py, "experts"; needs
    # augment_stream and model.loss.future_fraction < 1).
    augment_experts: float = 0.0
    ema_decay: float = 0.999
    seed: int = 0
    val_fraction: float = 0.1
    val_windows: int = 64  # held-out windows per validation
    log_every: int = 25
    val_every: int = 500
    ckpt_every: int = 500
    keep_checkpoints: int = 3
    num_threads: int = 0  # torch intra-op threads per process; 0 keeps torch's choice
    device: str = "cpu"
    # torch.compile the MoT blocks of the training step (inductor; model/training/train.py compile_blocks):
    # the same numbers as eager to float rounding, the same noise draws (tested); 1.08-1.11x per
    # geosem step on the CPU (docs/model.md); the first run of a config compiles for about a
    # minute, later ones reuse inductor's on-disk cache (the time is logged as "compile_s").
    compile: bool = False
    # bf16 autocast of the forward on a GPU ("bf16"); "none" keeps float32 (CPUs without bf16
    # matrix units gain nothing from it, but it runs there and stays close to float32, tested).
    amp: str = "none"
    # A finished run whose frozen stage-1 autoencoder and latent statistics this run reuses
    # instead of training its own (the paper's one frozen VAE for every variant); None trains one.
    autoencoder_from: str | None = None
    # The objectives' gradients on the shared video expert (model/training/gradconflict.py): every N-th
    # step, one extra backward per objective measures their norms and pairwise cosines (0: off;
    # the study uses 50); "pcgrad" projects conflicting gradients every step (Yu et al. 2020).
    grad_conflict_every: int = 0
    grad_surgery: str = "none"

    @property
    def augment(self) -> AugmentSpec:
        """The augmentation of the pixels (model/training/augment.py)."""
        return AugmentSpec(self.augment_color, self.augment_color_share, self.augment_conv, self.augment_background,
                           self.augment_background_cells, self.augment_stream, self.augment_background_sharp,
                           self.augment_background_camouflage, self.augment_recolor, self.augment_experts,
                           self.augment_background_flat)

    def __post_init__(self):
        self.betas = tuple(float(b) for b in self.betas)
        for name in ("steps", "batch_size", "ae_batch_size", "log_every", "val_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} ({getattr(self, name)}) must be >= 1")
        if self.ae_crop < 0:
            raise ValueError(f"ae_crop ({self.ae_crop}) must be >= 0 (0 trains on whole mosaics)")
        if self.amp not in ("none", "bf16"):
            raise ValueError(f"amp ({self.amp!r}) must be 'none' or 'bf16'")
        if self.ae_weight not in AE_WEIGHTS:
            raise ValueError(f"ae_weight ({self.ae_weight!r}) must be one of {', '.join(AE_WEIGHTS)}")
        if self.ae_weight_gain < 0 or not 0.0 <= self.ae_focus <= 1.0:
            raise ValueError(f"ae_weight_gain ({self.ae_weight_gain}) must be >= 0 and ae_focus ({self.ae_focus}) in [0, 1]")
        if self.ae_focus > 0 and self.ae_weight == "none":
            raise ValueError(f"ae_focus ({self.ae_focus}) centres crops on the foreground: it needs an ae_weight other than 'none'")
        if self.ae_steps < 0:
            raise ValueError(f"ae_steps ({self.ae_steps}) must be >= 0")
        if self.grad_conflict_every < 0:
            raise ValueError(f"grad_conflict_every ({self.grad_conflict_every}) must be >= 0 (0 turns the measurement off)")
        if self.grad_surgery not in GRAD_SURGERIES:
            raise ValueError(f"grad_surgery ({self.grad_surgery!r}) must be one of {', '.join(GRAD_SURGERIES)}")
        if not (self.lr > 0 and self.ae_lr > 0):
            raise ValueError(f"lr ({self.lr}) and ae_lr ({self.ae_lr}) must be > 0")
        if not 0.0 <= self.warmup_frac < 1.0:
            raise ValueError(f"warmup_frac ({self.warmup_frac}) must be in [0, 1)")
        if not all(0.0 <= b < 1.0 for b in self.betas) or len(self.betas) != 2:
            raise ValueError(f"betas ({self.betas}) must be two numbers in [0, 1)")
        if self.pathway_lr < 0:
            raise ValueError(f"pathway_lr ({self.pathway_lr}) must be >= 0 (0 trains the pathway at lr)")
        self.augment  # validates the augmentation's fields
        if self.grad_clip <= 0:
            raise ValueError(f"grad_clip ({self.grad_clip}) must be > 0")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay ({self.ema_decay}) must be in [0, 1)")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction ({self.val_fraction}) must be in [0, 1)")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay ({self.weight_decay}) must be >= 0")
        if self.val_windows < 1:
            raise ValueError(f"val_windows ({self.val_windows}) must be >= 1")
        if self.keep_checkpoints < 0:
            raise ValueError(f"keep_checkpoints ({self.keep_checkpoints}) must be >= 0 (0 keeps every checkpoint)")
        if self.num_threads < 0:
            raise ValueError(f"num_threads ({self.num_threads}) must be >= 0 (0 keeps torch's choice)")
        if not 0 <= self.seed < 2**32:  # numpy's seeds (the split's generator refuses a negative one)
            raise ValueError(f"seed ({self.seed}) must be in [0, 2**32)")


@dataclass
class Layout:
    """What the run's datasets hold; a checkpoint is refused by a harness with another layout."""

    cameras: tuple[str, ...]
    resolution: tuple[int, int]
    action_dim: int
    state_dim: int
    control_hz: float
    schema_version: int
    episodes: int
    # How the data's images reach the network: model.image_size may differ from the resolution
    # (the tiny preset's 96 px on the study's 64 px data). None in configs written before it.
    image_resize: str | None = None


def describe_resize(resolution, image_size) -> str:
    """One line for Layout.image_resize, with model.network.preprocess.resize_images' methods."""
    (h, w), (H, W) = tuple(resolution), tuple(image_size)
    if (h, w) == (H, W):
        return f"none: the data's {h}x{w} images are model.image_size"
    how = "downsampled (area)" if h >= H and w >= W else "upsampled (bilinear)"
    return f"{how} from the data's {h}x{w} to model.image_size {H}x{W} per camera"


@dataclass
class RunConfig:
    """RUN_DIR/config.json as dataclasses. `layout` is None until add_layout has seen the data."""

    variant: str
    preset: str
    data: list[str]  # absolute dataset paths
    model: ModelConfig
    train: TrainConfig
    layout: Layout | None = None
    # The recipe the run was resolved with (model/training/recipes.py). None: no recipe, the
    # config's keys alone say what it trains (a library call without one, a config written
    # before recipes); such a config.json has no "recipe" key.
    recipe: str | None = None

    @classmethod
    def defaults(cls, data_paths, variant: str, preset: str) -> RunConfig:
        """The preset's network with the variant's loss weights and the preset's training defaults."""
        try:
            model = make_config(preset, variant)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        return cls(variant, preset, [str(Path(p).resolve()) for p in data_paths], model,
                   TrainConfig(**PRESETS[preset].train))

    def to_dict(self) -> dict:
        """The JSON layout of RUN_DIR/config.json (the key order too)."""
        out = {"variant": self.variant, "preset": self.preset}
        if self.recipe is not None:
            out["recipe"] = self.recipe
        out.update({"data": list(self.data), "model": self.model.to_dict(), "train": asdict(self.train)})
        if self.layout is not None:
            layout = asdict(self.layout)
            if layout["image_resize"] is None:  # a config written before the field keeps its keys
                del layout["image_resize"]
            out["layout"] = layout
        return out

    @classmethod
    def from_dict(cls, d: dict) -> RunConfig:
        """Type-check and validate a config dict; keys other than the fields' are not kept."""
        try:
            check_section(d["model"], ModelConfig, "model")
            check_section(d["train"], TrainConfig, "train")
            model = ModelConfig.from_dict(d["model"])
            section = drop_removed(d["train"], REMOVED_TRAIN_OPTIONS, "train")
            unknown = sorted(set(section) - {f.name for f in fields(TrainConfig)})
            if unknown:
                raise ValueError(f"train config has unknown fields {unknown}")
            train = TrainConfig(**section)
            recipe = d.get("recipe")
            if recipe is not None and not isinstance(recipe, str):
                raise ValueError(f"recipe={recipe!r} must be a recipe's name or null")
            objectives = model.loss.objectives
            if train.grad_surgery != "none" and len(objectives) < 2:
                raise ValueError(f"grad_surgery {train.grad_surgery!r} needs two or more objectives, but variant "
                                 f"{d['variant']} trains {', '.join(objectives)} alone")
            if train.pathway_lr > 0 and not model.pixel_widths:
                raise ValueError("pathway_lr needs the pixel pathway (pixel_widths)")
            if train.augment_experts > 0 and (model.loss.future_fraction == 1 or not model.pixel_widths):
                raise ValueError("augment_experts augments the samples without future frames: it needs the pixel "
                                 "pathway and model.loss.future_fraction < 1")
            layout = Layout(**d["layout"]) if d.get("layout") else None
            return cls(d["variant"], d["preset"], list(d["data"]), model, train, layout, recipe)
        except KeyError as e:
            raise ConfigError(f"the run config has no {e.args[0]!r} entry") from None
        except (TypeError, ValueError) as e:
            raise ConfigError(str(e)) from None


def qualify_key(key: str) -> list[str]:
    """`lr` -> [train, lr]; `depth` -> [model, depth]; `autoencoder.latent_channels` -> [model, ...]."""
    parts = key.split(".")
    if parts[0] in ("train", "model"):
        section, rest = parts[0], parts[1:]
    elif parts[0] in {f.name for f in fields(TrainConfig)}:
        section, rest = "train", parts
    elif parts[0] in {f.name for f in fields(ModelConfig)}:
        section, rest = "model", parts
    else:
        raise ConfigError(f"unknown config key {key!r}: expected a TrainConfig or ModelConfig field "
                          "(e.g. lr=3e-4, depth=6, autoencoder.latent_channels=16)")
    known = {f.name for f in fields(TrainConfig if section == "train" else ModelConfig)}
    if not rest or rest[0] not in known:
        raise ConfigError(f"unknown config key {key!r}: {section} has no field {rest[0] if rest else ''!r}")
    return [section] + rest


def _apply(tree: dict, file_config: dict | None, overrides: dict | None, recipe: str | None = None) -> dict:
    """The recipe's overrides set into the config dict (dotted keys), then the `model` and
    `train` sections of a config file merged field by field, then the overrides set; other
    sections of the file are not read."""
    tree = json.loads(json.dumps(tree))  # a copy: overrides never edit the caller's dicts
    try:
        layer = recipe_overrides(recipe)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    for key, value in layer.items():
        set_path(tree, RunConfig, qualify_key(key), value, key)
    for section in ("model", "train"):
        part = (file_config or {}).get(section, {})
        if not isinstance(part, dict):
            raise ConfigError(f"the config file's {section} section must be a JSON object, got {part!r}")
        for key, value in leaves(json.loads(json.dumps(part)), f"{section}."):
            set_path(tree, RunConfig, key.split("."), value, key)
    for key, value in (overrides or {}).items():
        set_path(tree, RunConfig, qualify_key(key), value, key)
    return tree


def resolve_run_config(data_paths, variant: str, preset: str, file_config: dict | None = None,
                       overrides: dict | None = None, recipe: str | None = None) -> RunConfig:
    """The validated config of a new run (without its data layout): preset and variant, then the
    recipe's overrides (None: no recipe layer, the dataclasses' and the preset's defaults), then
    the file's sections, then the overrides. The config records the recipe's name."""
    tree = {**RunConfig.defaults(data_paths, variant, preset).to_dict(), "recipe": recipe}
    return RunConfig.from_dict(_apply(tree, file_config, overrides, recipe))


# Config keys a resume may change: they extend or re-pace the run without changing what it learns
# (the gradient-conflict measurement never changes a parameter; the surgery does, so it stays).
RESUMABLE_KEYS = {"train.steps", "train.log_every", "train.val_every", "train.ckpt_every",
                  "train.keep_checkpoints", "train.num_threads", "train.device", "train.compile",
                  "train.grad_conflict_every"}


def config_differences(old: dict, new: dict, ignore=RESUMABLE_KEYS) -> list[str]:
    """Dotted keys whose values differ between two run configs (lists and tuples compare equal)."""
    a = dict(leaves(json.loads(json.dumps(old))))
    b = dict(leaves(json.loads(json.dumps(new))))
    return sorted(k for k in set(a) | set(b) if k not in ignore and a.get(k) != b.get(k))


def read_run_config(path: Path) -> dict:
    """RUN_DIR/config.json as a dict; a damaged one is a one-sentence ConfigError that says where
    the run keeps a copy of it (each checkpoint holds the config it was saved with)."""
    path = Path(path)
    try:
        saved = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        where = (f" ({e.msg}: line {e.lineno} column {e.colno})" if isinstance(e, json.JSONDecodeError)
                 else " (not UTF-8 text)")
        raise ConfigError(f"{path} is damaged{where}, so the run cannot be resumed; {_config_copy(path)}") from None
    except OSError as e:
        raise ConfigError(f"cannot read {path} ({e.strerror or e}), so the run cannot be resumed") from None
    if not isinstance(saved, dict) or not all(k in saved for k in ("variant", "preset", "data", "model", "train")):
        raise ConfigError(f"{path} does not hold a run config (variant, preset, data, model and train), so the run "
                          f"cannot be resumed; {_config_copy(path)}")
    return saved


def _config_copy(path: Path) -> str:
    """What to do about a damaged RUN_DIR/config.json: copy the newest checkpoint's over it."""
    copies = sorted(path.parent.glob("checkpoints/step_*/config.json"))
    copies = [c for c in copies if not c.parent.name.endswith(".partial")]
    if not copies:
        return "the run has no checkpoint that keeps a copy, so start it again with --overwrite"
    return f"copy the one its newest checkpoint keeps ({copies[-1]}) over it and resume again"


def resolve_for_resume(run_dir: Path, data_paths=(), variant: str | None = None, preset: str | None = None,
                       file_config: dict | None = None, overrides: dict | None = None,
                       recipe: str | None = None) -> RunConfig:
    """The run's own config (its recipe's overrides already in it) with the new options applied;
    refuse changes that alter what it learns, and another recipe than the run's."""
    saved_path = Path(run_dir) / "config.json"
    if not saved_path.is_file():
        raise ConfigError(f"nothing to resume: {run_dir} has no config.json")
    saved = read_run_config(saved_path)
    if data_paths and [str(Path(p).resolve()) for p in data_paths] != saved["data"]:
        raise ConfigError(f"--resume with other datasets ({list(data_paths)}) than the run was trained on "
                          f"({saved['data']})")
    for name, value in (("variant", variant), ("preset", preset)):
        if value is not None and value != saved[name]:
            raise ConfigError(f"--resume with {name} {value!r}, but the run was trained with {saved[name]!r}")
    if recipe is not None and recipe != saved.get("recipe"):
        trained = f"recipe {saved['recipe']!r}" if saved.get("recipe") is not None else "no recipe"
        raise ConfigError(f"--resume with recipe {recipe!r}, but the run was trained with {trained}")
    new = RunConfig.from_dict({**_apply(saved, file_config, overrides), "layout": saved.get("layout", {})})
    # a config written before a field existed holds that field's default (which keeps the old behaviour)
    saved_full = RunConfig.from_dict({**saved, "layout": saved.get("layout", {})}).to_dict()
    diff = config_differences(saved_full, new.to_dict())
    if diff:
        raise ConfigError(f"cannot resume with a different config: {', '.join(diff)} differ from {saved_path}")
    return new


def add_layout(cfg: RunConfig) -> RunConfig:
    """Validate the datasets against the variant and record the data layout in the config."""
    infos = D.validate_datasets(cfg.data, require=D.required_modalities(*D.variant_needs(cfg.model)))
    if tuple(infos[0].cameras) != tuple(cfg.model.cameras):
        raise schema.SchemaError(
            f"{infos[0].path} has cameras {list(infos[0].cameras)}, but the model expects {list(cfg.model.cameras)}"
        )
    first = infos[0]
    suite = schema.SUITES[first.suite]
    if suite.name != cfg.model.suite:  # the data's suite sets the action and the state the model reads
        keys = suite.state_keys if cfg.model.state_keys == schema.SUITES[cfg.model.suite].state_keys else cfg.model.state_keys
        try:
            cfg = dataclasses.replace(cfg, model=dataclasses.replace(
                cfg.model, suite=suite.name, action_dim=suite.action_dim, state_dim=suite.state_dim, state_keys=keys))
        except ValueError as e:
            raise ConfigError(f"{first.path} holds {suite.name} episodes: {e}") from None
    layout = Layout(
        cameras=tuple(first.cameras),
        resolution=tuple(first.resolution),
        action_dim=suite.action_dim,
        state_dim=suite.state_dim,
        control_hz=first.control_hz,
        schema_version=first.schema_version,
        episodes=int(sum(len(i.episodes) for i in infos)),
        image_resize=describe_resize(first.resolution, cfg.model.image_size),
    )
    return dataclasses.replace(cfg, layout=layout)
