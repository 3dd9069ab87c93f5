"""Configuration of the GeoSem-WAM network: one dataclass per component, named presets, variants.

    cfg = make_config("tiny", "geosem")                       # the default CPU model
    cfg = make_config("small", "rgb", chunk_size=32)          # overrides by field name
    cfg = make_config("wan2.2-5b", "geosem")                  # the paper's sizes (GPU / meta device)

Overrides go to ModelConfig fields; `autoencoder`, `flow` and `dense` take a dict of their own
fields, `loss` a variant name or a dict of weights. PRESETS is the one registry of named sizes:
each preset holds the network's sizes and the training defaults that go with them
(model/training/runconfig.py applies those to TrainConfig); it lives in model/network/presets.py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from geosem_common.schema import ACTION_DIM, CAMERAS, CLASS_NAMES, DEFAULT_RESOLUTION, STATE_DIM, STATE_KEYS, SUITES

from .pixel_options import PIXEL_BACKBONES, PIXEL_FUSE, check_pixel_pathway  # noqa: F401 (re-exported)
from .presets import DEFAULT_PRESET, PRESETS

MAX_SIDE = 4096  # of image_size and aux_size: 8x the largest image the renderer makes (schema.MAX_RESOLUTION)


def _pair(v, name: str) -> tuple[int, int]:
    pair = (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))
    if not all(1 <= n <= MAX_SIDE for n in pair):  # 100000 would ask for 10^10 pixels per camera
        raise ValueError(f"{name} {pair} must be between 1 and {MAX_SIDE} pixels per side")
    return pair


@dataclass
class AutoencoderConfig:
    """Convolutional image autoencoder standing in for the frozen Wan VAE (no weights here).

    Wan2.2's VAE compresses 16x spatially into 48 channels; ours compresses by `downsample`
    (a power of two, one stride-2 stage per factor 2) into `latent_channels`.
    """

    latent_channels: int = 8
    downsample: int = 8
    widths: tuple[int, ...] = (16, 32, 64)  # one width per stride-2 stage, encoder order
    image_channels: int = 3

    def __post_init__(self):
        self.widths = tuple(int(w) for w in self.widths)
        n = self.downsample.bit_length() - 1
        if self.downsample < 2 or 2**n != self.downsample:
            raise ValueError(f"autoencoder downsample ({self.downsample}) must be a power of two >= 2")
        if len(self.widths) != n:
            raise ValueError(f"autoencoder widths {self.widths} must have one entry per stride-2 stage "
                             f"({n} for downsample {self.downsample})")
        if self.latent_channels < 1 or min(self.widths) < 1:
            raise ValueError(f"autoencoder latent_channels ({self.latent_channels}) and widths {self.widths} "
                             "must be positive")


@dataclass
class LossWeights:
    """lambda_rgb, lambda_geo, lambda_sem, lambda_act of the paper's unified objective (Eq. L).

    A zero weight switches the term off entirely: it is not computed, its head is not built, and
    with rgb = geo = sem = 0 no future frame enters the network at all (the `plain` baseline).
    """

    rgb: float = 1.0
    geo: float = 1.0
    sem: float = 1.0
    act: float = 1.0
    # The fraction of each batch whose future frames enter the network (ours; 1 = all, as the
    # paper): the video and dense losses average over those, the action loss over all (actions
    # never attend to future frames, so it is exactly the same; docs/model.md).
    future_fraction: float = 1.0

    def __post_init__(self):
        for name in ("rgb", "geo", "sem", "act"):
            v = float(getattr(self, name))
            if v < 0:
                raise ValueError(f"loss weight lambda_{name} ({v}) must be >= 0")
            setattr(self, name, v)
        self.future_fraction = float(self.future_fraction)
        if not 0.0 < self.future_fraction <= 1.0:
            raise ValueError(f"loss.future_fraction ({self.future_fraction}) must be in (0, 1]")
        if self.act == 0:
            raise ValueError("loss weight lambda_act (0.0) must be > 0: the model is a policy")

    def future_samples(self, batch: int) -> int:
        """How many of a batch's samples, the first ones, carry the future frames (when a future loss is on)."""
        return batch if self.future_fraction == 1 else max(1, round(self.future_fraction * batch))

    @property
    def uses_future(self) -> bool:
        """Whether future frames are needed (video loss or an auxiliary head is on)."""
        return self.rgb > 0 or self.geo > 0 or self.sem > 0

    @property
    def objectives(self) -> tuple[str, ...]:
        """The terms that are on, action first (the order of model/training/gradconflict.py's records)."""
        return tuple(k for k in ("act", "rgb", "geo", "sem") if getattr(self, k) > 0)


# (lambda_rgb, lambda_geo, lambda_sem, lambda_act). rgb is the Fast-WAM baseline; plain is the
# no-world-model baseline (Fast-WAM's "no video co-training" ablation).
VARIANTS: dict[str, tuple[float, float, float, float]] = {
    "rgb": (1.0, 0.0, 0.0, 1.0),
    "geo": (1.0, 1.0, 0.0, 1.0),
    "sem": (1.0, 0.0, 1.0, 1.0),
    "geosem": (1.0, 1.0, 1.0, 1.0),
    "plain": (0.0, 0.0, 0.0, 1.0),
}


DEFAULT_VARIANT = "geosem"


def variant_weights(variant: str) -> LossWeights:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    return LossWeights(*VARIANTS[variant])


@dataclass
class FlowConfig:
    """Rectified flow: x_s = (1 - s) x + s eps, target v = eps - x (the reference design)."""

    video_shift: float = 5.0  # shifted-uniform noise levels, shift 5 in the reference code
    action_shift: float = 5.0
    sample_steps: int = 10  # Euler steps at inference (reference: 10, no guidance)
    sample_shift: float = 5.0  # the inference schedule uses the same shift (reference scheduler)
    bell_weight: bool = True  # the reference's per-sample bell-curve loss weight, on the video loss
    # The same weight on the action loss (the reference applies it to both). Off by default (ours):
    # it is zero at s = 1 and small near it, where the chunk can only come from the observation,
    # and the sampler's first steps, which set where the chunk goes, run there. With it on, the
    # tiny policies learn the reach from the state alone and ignore the images (docs/history.md).
    action_bell_weight: bool = False

    def __post_init__(self):
        for name in ("video_shift", "action_shift", "sample_shift"):
            if getattr(self, name) <= 0:
                raise ValueError(f"flow {name} ({getattr(self, name)}) must be > 0")
        if self.sample_steps < 1:
            raise ValueError(f"flow sample_steps ({self.sample_steps}) must be >= 1")


DENSE_GATES = ("none", "linear", "threshold")
# TrainConfig.grad_surgery: how the objectives' gradients combine (model/training/gradconflict.py).
GRAD_SURGERIES = ("none", "pcgrad")
STATE_INPUTS = ("context", "token", "none")
# Options a config.json of an earlier run may still hold, each with the one value this version
# implements (what every run that left the option alone has): ModelConfig.from_dict drops such
# a key and refuses any other value (docs/model.md, Inputs: "measured and not kept").
REMOVED_MODEL_OPTIONS = {"pixel_tokens": "keypoints", "pixel_input": "context", "pixel_jitter": 0.0}


def drop_removed(section: dict, removed: dict, name: str) -> dict:
    """`section` (a config dict) without the `removed` options it holds at their kept value; a
    ValueError names one that is set to anything else."""
    for key, kept in removed.items():
        if key in section and section[key] != kept:
            raise ValueError(f"the config sets {name}.{key}={section[key]!r}, an option this version does not "
                             f"have (it implements {kept!r} only)")
    return {k: v for k, v in section.items() if k not in removed}


@dataclass
class DenseHeadConfig:
    """DPT-style auxiliary heads (training only).

    taps: indices (0-based) of the MoT blocks whose video tokens feed the head; empty means four
    evenly spaced blocks, ((i+1)*L)//4 - 1, as DPT taps ViT-L at blocks 5, 11, 17, 23 of 24.
    features: channel width of the reassembled volumes and of the fusion path.
    """

    taps: tuple[int, ...] = ()
    features: int = 16
    reassemble_channels: tuple[int, ...] = (16, 32, 48, 64)  # per tap, fine to coarse (DPT: 96..768)
    # Which noise levels the dense losses supervise (ours): the heads read the future tokens at the
    # sampled noise level s (median 0.83 at shift 5). "none": every sample, as the paper's loss
    # reads; "linear": each weighted by 1 - s; "threshold": only s < gate_threshold. Weighted means.
    gate: str = "none"
    gate_threshold: float = 0.5
    # The geometry head's output offset (ours): False, none (the paper's head); True, a fixed
    # per-pixel offset at the training windows' mean depth, set when a run starts, so that the
    # head predicts the residual on what the fixed scene already tells (validation's prior).
    depth_prior_offset: bool = False

    def __post_init__(self):
        self.taps = tuple(int(t) for t in self.taps)
        self.reassemble_channels = tuple(int(c) for c in self.reassemble_channels)
        if self.features < 1:
            raise ValueError(f"dense features ({self.features}) must be positive")
        if self.gate not in DENSE_GATES:
            raise ValueError(f"dense gate ({self.gate!r}) must be one of {', '.join(DENSE_GATES)}")
        if not 0.0 < self.gate_threshold <= 1.0:
            raise ValueError(f"dense gate_threshold ({self.gate_threshold}) must be in (0, 1]")

    def gate_weight(self, s):
        """Per-sample weight (B,) of the dense losses at video noise levels s (B,)."""
        if self.gate == "linear":
            return 1.0 - s
        if self.gate == "threshold":
            return (s < self.gate_threshold).to(s.dtype)
        return None


@dataclass
class ModelConfig:
    """The whole network. Image sizes are per camera (H, W); cameras are side by side."""

    preset: str = "tiny"
    cameras: tuple[str, ...] = CAMERAS
    image_size: tuple[int, int] = (DEFAULT_RESOLUTION, DEFAULT_RESOLUTION)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    patch_size: int = 2
    # video expert
    depth: int = 4
    video_dim: int = 128
    video_ffn: int = 512
    # action expert: same depth and head layout, narrower (the reference design)
    action_dim_model: int = 64
    action_ffn: int = 256
    heads: int = 4
    head_dim: int = 32
    # conditioning
    text_dim: int = 384  # MiniLM-L6 hidden size
    # How the robot state reaches the experts. "context" (the reference code's path): one more
    # context token after the instruction's, read by both experts' cross-attention in every block.
    # "token": one more token of the video expert's current-frame group (shared self-attention).
    # "none": not an input (ours: the policy cannot continue its trajectory from its own pose).
    state_input: str = "context"
    # Probability, per training sample, that the state's embedding is replaced by a learnt null
    # embedding (ours): the state then cannot stand in for the images (model/network/layers.py).
    state_dropout: float = 0.0
    # The parts of the state the model reads (ours; schema.STATE_KEYS order is the default, all
    # of it). E.g. ("gripper_opening",): whether the gripper is closed, the phase of the task,
    # without the arm pose from which the policy could continue its trajectory blind.
    state_keys: tuple[str, ...] = STATE_KEYS
    # A pixel pathway (model/network/pixel_encoder.py; ours, not the paper's): per camera, a small conv
    # encoder (one width per stride-2 stage) and `pixel_keypoints` spatial-softmax keypoints,
    # one context token per camera, trained by the WAM's losses; () = off, the current frame
    # enters only as the frozen latent (the paper).
    pixel_widths: tuple[int, ...] = ()
    pixel_keypoints: int = 32
    pixel_shift: int = 0  # random-shift augmentation of the pathway's input in training, pixels
    # Weight of the pathway's waypoint loss (model/network/waypoints.py; ours): a head on the keypoints
    # (`pixel_encoder.waypoint_head`) regresses the episode's next grasp and release positions
    # (from the demo's actions). 0 = off.
    pixel_waypoints: float = 0.0
    pixel_detach: bool = False  # whether only the waypoint loss trains the pathway's convolutions and keypoints (ours)
    # Whether the waypoint head's prediction is also an input (ours): one more context token, a
    # linear map of the prediction; the head then belongs to the deployed model.
    pixel_waypoint_input: bool = False
    # Whether the waypoint head also regresses the orientation (rot6d) at the place point (_rot), and
    # the hand's yaw at the grasp folded by a quarter turn (_yaw) (ours; waypoints.py).
    pixel_waypoint_rot: bool = False
    pixel_waypoint_yaw: bool = False
    # Whether the action chunk's positions are offsets from the predicted waypoint (ours): the grasp
    # point while the gripper is open, the place point once closed (model/network/waypoints.py); the
    # prediction adds it back. Needs pixel_waypoint_input.
    pixel_relative: bool = False
    # Whether the pathway's convolutions are FiLM-conditioned on the instruction (ours; pixel_encoder.py).
    pixel_film: bool = False
    # >0: FiLM reads the instruction's clause of the grasp phase, up to this many (ours; pixel_encoder.py).
    pixel_film_phases: int = 0
    # A route from the world model into the pathway (ours): the pathway's last feature maps,
    # pooled to the token grid, are added to the video expert's current-frame tokens ("add", a
    # zero-initialised map) or replace the frozen latent's there ("replace"). The future video,
    # depth and segmentation losses then train the convolutions the keypoints read; inference is
    # still one cached pass. "none": the two meet only in the experts' cross-attention.
    pixel_fuse: str = "none"
    # The share of the world model's gradient that the fuse passes on into the pathway's convolutions.
    pixel_fuse_grad: float = 1.0
    # The weight of the pathway's own segmentation loss (ours; a labelled arm: it reads the recorded
    # segmentation): per camera, a 1x1 map of its last feature maps to the current frame's background,
    # object and robot, upsampled to the image (model/network/pixel_encoder.py). 0: off.
    pixel_seg: float = 0.0
    # Whether the keypoints attend only where that head sees the object or the robot (ours; needs
    # pixel_seg): its detached log p(not background) joins every keypoint map's logits; then deployed.
    pixel_seg_gate: bool = False
    # The pathway's per-camera features (ours): "conv", its own stride-2 convolutions (pixel_widths);
    # "efficientnet-lite0", EfficientNet-Lite0's early ImageNet stages, fine-tuned, or "-frozen" (pretrained.py).
    pixel_backbone: str = "conv"
    pixel_depth: bool = False  # whether the pathway also reads depth (ours; an RGB-D arm, pixel_encoder.py)
    # Whether the grasp point is triangulated (ours): each camera's keypoints give where it sees
    # the point, and the calibrated cameras' rays through them meet at it (model/network/cameras.py).
    # Needs pixel_waypoint_input and the TCP pose in the state.
    pixel_waypoint_rays: bool = False
    # The TCP height the experts read (ours): "absolute", as recorded; "waypoint", its height above the
    # predicted reference point (grasp while open, place once closed; the rays read the recorded state).
    state_height: str = "absolute"
    time_freq_dim: int = 256  # sinusoidal timestep features (Wan: 256)
    rope_theta: float = 10000.0
    # data layout: the suite (schema.SUITES) the datasets come from sets the action's and the state's
    suite: str = "geosem"
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM
    chunk_size: int = 16  # H actions per chunk
    future_frames: int = 2  # K future latent frames
    frame_stride: int = 8  # future frame k is observation t + k * frame_stride
    # auxiliary targets
    num_classes: int = len(CLASS_NAMES)
    aux_size: tuple[int, int] = (48, 96)  # (Ho, Wo) of the whole mosaic for depth / seg targets
    dense: DenseHeadConfig = field(default_factory=DenseHeadConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    variant: str = "geosem"

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        self.image_size = _pair(self.image_size, "image_size")
        self.aux_size = _pair(self.aux_size, "aux_size")
        for name, section in (("autoencoder", AutoencoderConfig), ("dense", DenseHeadConfig), ("flow", FlowConfig),
                              ("loss", LossWeights)):
            if isinstance(getattr(self, name), dict):  # a nested section given as a dict (a config.json)
                setattr(self, name, section(**getattr(self, name)))
        self.pixel_widths = tuple(int(c) for c in self.pixel_widths)
        if not 0.0 <= self.state_dropout < 1.0:
            raise ValueError(f"state_dropout ({self.state_dropout}) must be in [0, 1)")
        if self.state_dropout > 0 and self.state_input == "none":
            raise ValueError("state_dropout needs a state input (state_input is 'none')")
        self.state_keys = tuple(self.state_keys)
        if self.suite not in SUITES:
            raise ValueError(f"suite ({self.suite!r}) must be one of {', '.join(SUITES)}")
        keys = SUITES[self.suite].state_keys
        unknown = [k for k in self.state_keys if k not in keys]
        if unknown or not self.state_keys or len(set(self.state_keys)) != len(self.state_keys):
            raise ValueError(f"state_keys {list(self.state_keys)} must name distinct parts of the state: "
                             f"{', '.join(keys)}")
        if self.state_keys != keys and self.state_input == "none":
            raise ValueError("state_keys needs a state input (state_input is 'none')")
        check_pixel_pathway(self)
        if self.state_input not in STATE_INPUTS:
            raise ValueError(f"state_input ({self.state_input!r}) must be one of {', '.join(STATE_INPUTS)}")
        if not self.cameras:
            raise ValueError("cameras () must name at least one camera")
        for name in ("depth", "video_dim", "video_ffn", "action_dim_model", "action_ffn", "heads", "patch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} ({getattr(self, name)}) must be positive")
        total = self.autoencoder.downsample * self.patch_size
        h, w = self.image_size
        if h % total or w % total:
            raise ValueError(f"image_size {self.image_size} must be divisible by autoencoder downsample x patch_size "
                             f"({self.autoencoder.downsample} x {self.patch_size} = {total})")
        if self.head_dim % 2 or self.head_dim // 6 < 1:
            raise ValueError(f"head_dim ({self.head_dim}) must be even and >= 6 for the 3D RoPE split")
        if self.chunk_size < 1 or self.future_frames < 1 or self.frame_stride < 1:
            raise ValueError(f"chunk_size ({self.chunk_size}), future_frames ({self.future_frames}) and "
                             f"frame_stride ({self.frame_stride}) must be >= 1")
        taps = self.dense_taps
        if any(t < 0 or t >= self.depth for t in taps):
            raise ValueError(f"dense taps {taps} must be block indices in [0, {self.depth})")
        if len(self.dense.reassemble_channels) != len(taps):
            raise ValueError(
                f"dense reassemble_channels {self.dense.reassemble_channels} needs one entry per tap {taps}"
            )

    # derived sizes -----------------------------------------------------------------------
    @property
    def mosaic_size(self) -> tuple[int, int]:
        """(H, W) of the image the autoencoder sees: cameras side by side."""
        return (self.image_size[0], self.image_size[1] * len(self.cameras))

    @property
    def latent_size(self) -> tuple[int, int]:
        d = self.autoencoder.downsample
        H, W = self.mosaic_size
        return (H // d, W // d)

    @property
    def token_grid(self) -> tuple[int, int]:
        """(gh, gw) video tokens per frame; columns split evenly among the cameras."""
        h, w = self.latent_size
        return (h // self.patch_size, w // self.patch_size)

    def _column_keys(self) -> list[str]:
        """The key of every column of the state vector (schema.state_vector's layout, the suite's)."""
        return [k for k, n in SUITES[self.suite].state_dims for _ in range(n)]

    @property
    def state_columns(self) -> tuple[int, ...]:
        """Indices of `state_keys` in the state vector."""
        return tuple(i for key in self.state_keys for i, k in enumerate(self._column_keys()) if k == key)

    @property
    def tcp_columns(self) -> tuple[int, ...]:
        """Indices of ee_pos then ee_rot6d in the state vector (pixel_waypoint_rays reads them)."""
        return tuple(i for key in ("ee_pos", "ee_rot6d") for i, k in enumerate(self._column_keys()) if k == key)

    @property
    def gripper_column(self) -> int:
        """Index of gripper_opening in the state vector (pixel_relative reads it)."""
        return self._column_keys().index("gripper_opening")

    @property
    def tokens_per_frame(self) -> int:
        gh, gw = self.token_grid
        return gh * gw

    @property
    def attn_dim(self) -> int:
        return self.heads * self.head_dim

    @property
    def dense_taps(self) -> tuple[int, ...]:
        if self.dense.taps:
            return self.dense.taps
        return tuple(((i + 1) * self.depth) // 4 - 1 for i in range(4)) if self.depth >= 4 else tuple(
            range(self.depth)
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = drop_removed(d, REMOVED_MODEL_OPTIONS, "model")
        d.setdefault("state_input", "token")  # configs written before the option had only this path
        if isinstance(d.get("flow"), dict) and "action_bell_weight" not in d["flow"]:
            # configs written before the option weighed the action loss as the video loss
            d["flow"] = {**d["flow"], "action_bell_weight": d["flow"].get("bell_weight", True)}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"model config has unknown fields {unknown}")
        return cls(**d)


def make_config(preset: str = DEFAULT_PRESET, variant: str = DEFAULT_VARIANT, **overrides) -> ModelConfig:
    """Build a validated ModelConfig from a preset, a variant and field overrides."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    kw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in PRESETS[preset].model.items()}
    for key in ("autoencoder", "dense", "flow"):
        if key in overrides and isinstance(overrides[key], dict):
            kw[key] = {**kw.get(key, {}), **overrides.pop(key)}
    loss = overrides.pop("loss", None)
    if isinstance(loss, str):
        variant, loss = loss, None
    weights = variant_weights(variant)
    if isinstance(loss, dict):
        weights = LossWeights(**{**dataclasses.asdict(weights), **loss})
    elif isinstance(loss, LossWeights):
        weights = loss
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown model config fields {unknown}; expected some of {sorted(known)}")
    kw.update(overrides)
    return ModelConfig(preset=preset, variant=variant, loss=weights, **kw)
