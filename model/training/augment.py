"""Label-free augmentation of the current frame's pixels in training, the same for every variant.

    pixels = augment_pixels(batch["pixels"], AugmentSpec(color=0.4, conv=0.25), seed=0, step=17)

Two label-free kinds, each per sample and per camera of the mosaic, applied to the pixels the
model reads (the pixel pathway's input), never to the targets (future latents, depth,
segmentation, actions):

- **photometric** (`color` = s): brightness and contrast scaled by factors in [1 - s, 1 + s],
  saturation by a factor in [max(0, 1 - 2s), 1 + 2s], and the hue turned about the grey axis by up
  to s / 2 of a full turn (colour jitter as UMI and LeRobot use it, wider). Applied to a share
  `color_share` of each batch; the rest stay clean, so that learning on clean images is not
  slowed (the SVEA argument: the augmented copy as a second stream, here a share of the batch).
- **random convolution** (`conv` = share of each batch): a 3x3 convolution from 3 to 3 channels
  with weights drawn from N(0, 1) and a sigmoid (SODA / SVEA's random conv, Lee et al. 2020), one
  kernel per sample and camera: colours and local textures the demos never had.

And one that uses a label rgb alone would not have, a separate arm (GreenAug, arXiv 2407.07868;
GenAug): **background** (= share of each batch) replaces the pixels of the scene behind the task
(schema.BACKGROUND_CLASSES: empty background, table, mat; from the recorded segmentation) by a
random texture: two colours drawn uniformly from the RGB cube, blended by uniform noise on a grid
of 1 to `background_cells` cells per side, upsampled bilinearly or by nearest neighbour. With
`background_sharp` = p, a share p of the textures has its upsampled noise thresholded at a random
level: the two colours at full contrast in hard-edged patches, so that edges and
corners as strong as the object's own are everywhere behind it. With `background_camouflage` = q,
a share q of the textures takes as its first colour that of a task object's pixel in the same
view, drawn uniformly from the segmentation's object pixels and jittered by up to 0.08 per
channel: a background with patches of the object's colour, so that colour alone does not find
it. Nothing of it is drawn from the
evaluation scenes' mats. It runs first, so the jitter and the convolution apply on top.

The draws come from their own generator, seeded by (training seed, step): the same step of two
runs with the same seed sees the same augmentation whatever the variant, the model's own draws
(noise levels, dropout) are untouched, and a resumed run repeats them. Geometric augmentation is
the pathway's own random shift (`pixel_shift`, model/network/pixel_encoder.py).

With `stream` the augmented copy does not replace the batch's pixels: it is a second stream beside
them (SVEA, Hansen et al. 2021), `batch["pixels_aug"]`, that only the pixel pathway's waypoint loss
reads (GeoSemWAM.loss: the mean of the clean and the augmented images' losses). The experts and
the world model's losses see the clean frame, and learning on it keeps its full weight.

With `experts` = p the experts see augmented frames too: of the samples that carry no future
frame (those after the first `future_fraction` of the batch, the same samples in every variant), a
share p has its current frame replaced, for the whole forward, by a copy augmented as above (its
own draws; no recolouring, so the words still fit), and its stage-1 latent by the autoencoder's
encoding of that copy. The cached latents are the clean frames'; without this the action expert
never reads a background but the demos' own in the latent's tokens or the pathway's. The world
model's losses never see a replaced frame: its samples are the first ones, left clean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

_GREY = torch.tensor([0.299, 0.587, 0.114])  # Rec. 601 luma


@dataclass(frozen=True)
class AugmentSpec:
    color: float = 0.0  # photometric strength s in [0, 1); 0 = off
    color_share: float = 1.0  # share of each batch that is colour-jittered
    conv: float = 0.0  # share of each batch through a random convolution; 0 = off
    background: float = 0.0  # share of each batch with the background replaced (uses the segmentation)
    background_cells: int = 16  # the random textures' finest grid, cells per side
    # True: the augmented copy is a second stream beside the clean batch (SVEA), read by the pixel
    # pathway's waypoint loss only; False: it replaces the batch's pixels.
    stream: bool = False
    background_sharp: float = 0.0  # share of the textures thresholded to two full-contrast colours
    background_camouflage: float = 0.0  # share of the textures with the objects' own colour as one of theirs
    recolor: float = 0.0  # share of the stream recoloured with its instruction (recolor.py; needs stream)
    experts: float = 0.0  # share of the action-only samples whose frame and latent the experts read augmented
    background_flat: float = 0.0  # share of the textures that are one uniform colour (a plain mat of any colour)

    def __post_init__(self):
        if not (math.isfinite(self.color) and 0.0 <= self.color < 1.0):
            raise ValueError(f"augment_color ({self.color}) must be in [0, 1)")
        if not 1 <= self.background_cells <= 256:
            raise ValueError(f"augment_background_cells ({self.background_cells}) must be in [1, 256]")
        if self.recolor > 0 and not self.stream:
            raise ValueError(f"augment_recolor ({self.recolor}) recolours the second stream: it needs augment_stream=true")
        if self.experts > 0 and not self.active:
            raise ValueError(f"augment_experts ({self.experts}) needs an augmentation to apply (background, color or conv)")
        if self.experts > 0 and not self.stream:  # else the batch's pixels are augmented already, and again
            raise ValueError(f"augment_experts ({self.experts}) augments clean frames: it needs augment_stream=true")
        for name in ("color_share", "conv", "background", "background_sharp", "background_camouflage", "recolor",
                     "experts", "background_flat"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"augment_{name} ({v}) must be in [0, 1]")

    @property
    def active(self) -> bool:
        return (self.color > 0 and self.color_share > 0) or self.conv > 0 or self.background > 0


PIXEL_DRAWS = 0xA06  # the augmentation's own stream of draws (generator's default tag)


def generator(seed: int, step: int, tag: int = PIXEL_DRAWS) -> torch.Generator:
    """The augmentation's own generator for one step of one run (`tag`: another stream of draws)."""
    state = np.random.SeedSequence([int(seed), int(step), int(tag)]).generate_state(2, np.uint64)
    return torch.Generator().manual_seed(int(state[0] >> np.uint64(1)))


def _hue_matrices(angle: torch.Tensor) -> torch.Tensor:
    """(N,) angles in radians -> (N, 3, 3) RGB rotations about the grey axis (1, 1, 1) / sqrt(3)."""
    c, s = torch.cos(angle), torch.sin(angle)
    k = 1.0 / math.sqrt(3.0)
    one = torch.ones_like(c)
    # Rodrigues' rotation about the unit axis u = (k, k, k): R = c I + s [u]x + (1 - c) u u^T
    outer = (1 - c)[:, None, None] * (k * k) * torch.ones(len(angle), 3, 3)
    eye = c[:, None, None] * torch.eye(3)
    cross = torch.stack([torch.stack([0 * one, -k * s, k * s], -1),
                         torch.stack([k * s, 0 * one, -k * s], -1),
                         torch.stack([-k * s, k * s, 0 * one], -1)], 1)
    return eye + cross + outer


def photometric(x: torch.Tensor, s: float, g: torch.Generator) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> colour-jittered at strength s (module docstring), in [0, 1]."""
    n = x.shape[0]
    u = torch.rand(n, 4, generator=g) * 2 - 1  # brightness, contrast, saturation, hue in [-1, 1]
    bright = (1 + s * u[:, 0]).to(x)
    contrast = (1 + s * u[:, 1]).to(x)
    sat = (1 + 2 * s * u[:, 2]).clamp_min(0.0).to(x)
    hue = _hue_matrices(u[:, 3] * math.pi * s).to(x)  # up to s / 2 of a turn
    grey = _GREY.to(x)
    x = x * bright[:, None, None, None]
    mean = torch.einsum("nchw,c->n", x, grey)[:, None, None, None] / (x.shape[-1] * x.shape[-2])
    x = (x - mean) * contrast[:, None, None, None] + mean
    lum = torch.einsum("nchw,c->nhw", x, grey)[:, None]
    x = lum + (x - lum) * sat[:, None, None, None]
    x = torch.einsum("nij,njhw->nihw", hue, x)
    return x.clamp(0.0, 1.0)


def random_conv(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> sigmoid(conv3x3(x)) with one N(0, 1) kernel per image."""
    n, c, h, w = x.shape
    weight = torch.randn(n * c, c, 3, 3, generator=g).to(x)
    y = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate").reshape(1, n * c, h + 2, w + 2), weight, groups=n)
    return torch.sigmoid(y.reshape(n, c, h, w))


def random_textures(n: int, h: int, w: int, g: torch.Generator, max_cells: int = 16, sharp: float = 0.0,
                    first: torch.Tensor | None = None, flat: float = 0.0) -> torch.Tensor:
    """(n, 3, h, w) in [0, 1]: per image two uniform colours blended by upsampled uniform noise on a
    grid of 1 to max_cells cells per side (uniform; bilinear or nearest, at random); a share
    `sharp` of them with the noise thresholded at a level in [0.25, 0.75] (two colours, hard-edged).
    first: (n, 3), the first colour of the images where it is not NaN (drawn otherwise). A share
    `flat` of them is the first colour alone, uniform. With sharp and flat 0 and no `first` the
    draws are those of before the options existed."""
    colors = torch.rand(n, 2, 3, generator=g)
    if first is not None:
        colors[:, 0] = torch.where(torch.isnan(first), colors[:, 0], first.to(colors))
    cells = torch.randint(1, max_cells + 1, (n, 2), generator=g)
    nearest = torch.rand(n, generator=g) < 0.5
    level = torch.where(torch.rand(n, generator=g) < sharp, 0.25 + 0.5 * torch.rand(n, generator=g), -1.0) if sharp > 0 else None
    uniform = torch.rand(n, generator=g) < flat if flat > 0 else torch.zeros(n, dtype=torch.bool)
    out = []
    for i in range(n):
        grid = torch.rand(1, 1, int(cells[i, 0]), int(cells[i, 1]), generator=g)
        mode = "nearest" if nearest[i] else "bilinear"
        t = F.interpolate(grid, size=(h, w), mode=mode, **({} if nearest[i] else {"align_corners": False}))[0]
        if level is not None and level[i] >= 0:  # thresholded after the upsampling: hard edges either way
            t = (t > level[i]).to(t.dtype)
        if uniform[i]:
            t = torch.zeros_like(t)
        out.append(colors[i, 0, :, None, None] + (colors[i, 1] - colors[i, 0])[:, None, None] * t)
    return torch.stack(out)


def camouflage_colors(views: torch.Tensor, objects: torch.Tensor, share: float, g: torch.Generator) -> torch.Tensor:
    """(N, 3, H, W) images and (N, 1, H, W) object masks -> (N, 3): for a share of the images the
    colour of one of their object pixels drawn uniformly, jittered by up to 0.08 per channel; NaN
    for the others (and for an image with no object pixel)."""
    n = len(views)
    pick = _chosen(n, share, g)
    u = torch.rand(n, generator=g)
    jitter = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.08
    flat = objects.reshape(n, -1).to(torch.int64)
    cums = flat.cumsum(1)  # (N, HW)
    count = cums[:, -1]
    k = (u.to(views.device) * count).floor().to(torch.int64).clamp_max((count - 1).clamp_min(0))
    index = torch.searchsorted(cums, (k + 1)[:, None]).clamp_max(flat.shape[1] - 1)  # the k-th object pixel
    color = views.reshape(n, 3, -1).gather(2, index[:, None].expand(n, 3, 1))[..., 0]  # (N, 3)
    keep = (pick.to(views.device) & (count > 0))[:, None]
    return torch.where(keep, (color + jitter.to(color)).clamp(0.0, 1.0), torch.full_like(color, float("nan")))


def _chosen(n: int, share: float, g: torch.Generator) -> torch.Tensor:
    """(n,) bool: which samples a share applies to (each independently with that probability)."""
    return torch.rand(n, generator=g) < share


def _views(x: torch.Tensor, cameras: int) -> torch.Tensor:
    """(B, C, H, cameras * W) mosaic -> (B * cameras, C, H, W), sample-major."""
    B, C, H, W = x.shape
    return x.reshape(B, C, H, cameras, W // cameras).permute(0, 3, 1, 2, 4).reshape(B * cameras, C, H, W // cameras)


def augment_pixels(pixels: torch.Tensor, spec: AugmentSpec, seed: int, step: int, cameras: int = 2,
                   background: torch.Tensor | None = None, objects: torch.Tensor | None = None,
                   tag: int = PIXEL_DRAWS) -> torch.Tensor:
    """(B, 3, H, cameras * W) mosaic in [0, 1] -> the augmented mosaic (a new tensor; the input
    is untouched); channels after the third (pixel_depth's) pass through. background: (B, H, cameras * W) bool, the pixels the background augmentation
    may replace (needed when it is on); objects: the same for the task objects' pixels (needed by
    its camouflage). Deterministic in (spec, seed, step, tag, the inputs)."""
    if not spec.active:
        return pixels
    if pixels.shape[1] > 3:  # the pixel pathway's depth channel (pixel_depth): the geometry stays as it is
        return torch.cat([augment_pixels(pixels[:, :3], spec, seed, step, cameras, background, objects, tag),
                          pixels[:, 3:]], 1)
    g = generator(seed, step, tag)
    B, C, H, W = pixels.shape
    out = _views(pixels, cameras).clone()
    if spec.background > 0:
        if background is None:
            raise ValueError("the background augmentation needs the background masks of the frames")
        pick = _chosen(len(out), spec.background, g)
        mask = _views(background[:, None].to(torch.bool), cameras) & pick.to(out.device)[:, None, None, None]
        first = None
        if spec.background_camouflage > 0:
            if objects is None:
                raise ValueError("the background's camouflage needs the object masks of the frames")
            first = camouflage_colors(out, _views(objects[:, None].to(torch.bool), cameras),
                                      spec.background_camouflage, g).cpu()
        out = torch.where(mask, random_textures(len(out), H, W // cameras, g, spec.background_cells,
                                                spec.background_sharp, first, spec.background_flat).to(out), out)
    if spec.color > 0 and spec.color_share > 0:
        pick = _chosen(len(out), spec.color_share, g)
        jittered = photometric(out, spec.color, g)  # drawn for every image: the draws stay aligned
        out = torch.where(pick.to(out.device)[:, None, None, None], jittered, out)
    if spec.conv > 0:
        pick = _chosen(len(out), spec.conv, g)
        convolved = random_conv(out, g)
        out = torch.where(pick.to(out.device)[:, None, None, None], convolved, out)
    return out.reshape(B, cameras, C, H, W // cameras).permute(0, 2, 3, 1, 4).reshape(B, C, H, W)


def augment_batch(batch: dict, spec: AugmentSpec, seed: int, step: int, cameras: int, encode=None,
                  future: int = 0) -> None:
    """A training batch's pixels augmented in place, at its step: they are replaced, or with
    `spec.stream` joined by the augmented copy `pixels_aug`; its background and object masks are
    consumed. With `spec.experts`, `encode` ((N, 3, H, W) in [0, 1] -> (N, C, h, w) normalized
    latents, the frozen stage 1) re-encodes the frames `augment_experts` replaces after the first
    `future` samples."""
    background, objects = batch.pop("background", None), batch.pop("objects", None)
    recolored = batch.pop("pixels_recolored", None)  # the stream's source with recolouring (WAMData.batch)
    if "pixels" in batch and (spec.active or recolored is not None):
        source = batch["pixels"] if recolored is None else recolored
        aug = augment_pixels(source, spec, seed, step, cameras, background, objects) if spec.active else source
        batch["pixels_aug" if spec.stream else "pixels"] = aug
    if spec.experts > 0 and "pixels" in batch:
        augment_experts(batch, spec, seed, step, cameras, encode, future, background, objects)


EXPERT_DRAWS = 0xE8  # the experts' copies' own stream of draws (generator's tag)


def augment_experts(batch: dict, spec: AugmentSpec, seed: int, step: int, cameras: int, encode, future: int,
                    background: torch.Tensor | None = None, objects: torch.Tensor | None = None) -> torch.Tensor:
    """Replaces in place the current frame ("pixels") and its latent (batch["latents"][:, 0]) of
    a share `spec.experts` of the samples after the first `future` by an augmented copy and its
    encoding (module docstring); returns the (B,) bool of the samples replaced."""
    pixels = batch["pixels"]
    g = generator(seed, step, EXPERT_DRAWS)
    pick = _chosen(len(pixels), spec.experts, g)
    pick[:future] = False
    rows = pick.nonzero()[:, 0].to(pixels.device)
    if len(rows) == 0:
        return pick
    take = (lambda m: None if m is None else m[rows])
    copy = augment_pixels(pixels[rows], spec, seed, step, cameras, take(background), take(objects), EXPERT_DRAWS)
    with torch.no_grad():
        z = encode(copy[:, :3])
    batch["pixels"] = pixels.index_copy(0, rows, copy)
    latents = batch["latents"].clone()
    latents[rows, 0] = z.to(latents)
    batch["latents"] = latents
    return pick
