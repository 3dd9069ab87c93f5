"""What a probe run does: which layers, how many samples, the depth-probe recipe; the user's errors."""

from __future__ import annotations

from dataclasses import dataclass, field

from geosem_common.schema import SchemaError
from model.probe.clustering import ClusterConfig

PROBES = ("linear", "conv")


class ProbeInputError(SchemaError):
    """Input the user can fix (layer out of range, dataset without depth or seg, ...); one sentence.

    A SchemaError (a ValueError) so that every `geosem` command reports it as a user error.
    """


@dataclass
class DepthProbeConfig:
    kind: str = "linear"  # "linear": per-token linear map to a depth patch + bilinear upsampling
    steps: int = 600
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    # Ground truth and predictions live at this mosaic height; the width keeps the mosaic's
    # aspect ratio (two 96x96 cameras side by side -> 48 x 96). Half the dataset resolution keeps
    # object edges while staying cheap for a probe trained on a CPU.
    height: int = 48
    subpixel: int = 4  # the linear probe predicts a (subpixel x subpixel) depth patch per token
    conv_channels: int = 64
    seed: int = 0

    def __post_init__(self):
        if self.kind not in PROBES:
            raise ValueError(f"probe kind ({self.kind!r}) must be one of {PROBES}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps ({self.steps}) and batch_size ({self.batch_size}) must be >= 1")
        if not self.lr > 0 or self.weight_decay < 0:
            raise ValueError(f"lr ({self.lr}) must be > 0 and weight_decay ({self.weight_decay}) >= 0")
        if self.height < 4:
            raise ValueError(f"height ({self.height}) must be >= 4 pixels")
        if self.subpixel < 1 or self.conv_channels < 1:
            raise ValueError(f"subpixel ({self.subpixel}) and conv_channels ({self.conv_channels}) must be >= 1")


@dataclass
class ProbeConfig:
    samples: int = 256  # current frames drawn from the dataset (train + held-out)
    heldout_fraction: float = 0.25  # of the episodes; their frames are only ever predicted
    seed: int = 0
    layer: int | str = "middle"  # a block index, "middle" or "all"
    depth: DepthProbeConfig = field(default_factory=DepthProbeConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    figure_rows: int = 4
    extract_batch: int = 16
    device: str = "cpu"

    def __post_init__(self):
        if self.samples < 2:
            raise ValueError(f"samples ({self.samples}) must be >= 2 (some to fit, some to evaluate)")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction ({self.heldout_fraction}) must be in (0, 1)")
        if isinstance(self.layer, str) and self.layer not in ("middle", "all"):
            raise ValueError(f"layer ({self.layer!r}) must be a block index, 'middle' or 'all'")
        if isinstance(self.layer, int) and self.layer < 0:
            raise ValueError(f"layer ({self.layer}) must be >= 0")
        if self.figure_rows < 1 or self.extract_batch < 1:
            raise ValueError(
                f"figure_rows ({self.figure_rows}) and extract_batch ({self.extract_batch}) must be >= 1"
            )


def parse_layer(text: str) -> int | str:
    """CLI value -> block index, "middle" or "all"."""
    text = text.strip().lower()
    if text in ("middle", "all"):
        return text
    try:
        return int(text)
    except ValueError:
        raise ProbeInputError(f"--layer must be a block index, 'middle' or 'all', got {text!r}") from None


def resolve_layers(layer: int | str, num_layers: int, name: str = "the checkpoint") -> list[int]:
    """Block indices to probe for a backbone with `num_layers` video blocks."""
    if layer == "all":
        return list(range(num_layers))
    if layer == "middle":
        # The paper probes "the intermediate layers"; for an even count this is the upper middle.
        return [num_layers // 2]
    if not 0 <= int(layer) < num_layers:
        raise ProbeInputError(
            f"layer {layer} is out of range for {name}: it has {num_layers} video blocks, "
            f"so the layer must be in 0..{num_layers - 1} (or 'middle', 'all')"
        )
    return [int(layer)]
