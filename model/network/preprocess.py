"""Camera mosaics and target normalizations: the one place images become network inputs.

The reference design mosaics all cameras into one image before the VAE; here the
cameras sit side by side in width, in `geosem_common.schema.CAMERAS` order, so the token grid's
columns split evenly among cameras (camera i owns columns [i*gw/n, (i+1)*gw/n)).

Input conventions (the schema stores HWC uint8):
- uint8 arrays / tensors are channel-last: (H, W, 3) or (B, H, W, 3); values 0..255;
- float tensors are channel-first: (3, H, W) or (B, 3, H, W); values in [0, 1].
The output keeps the input's batchedness: unbatched in, unbatched out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from geosem_common.schema import CAMERAS, DEPTH_RANGE


def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, torch.Tensor):
        return x
    raise TypeError(f"expected a numpy array or a torch tensor, got {type(x).__name__}")


def _ordered(views, cameras: Sequence[str]) -> list:
    if isinstance(views, Mapping):
        missing = [c for c in cameras if c not in views]
        if missing:
            raise KeyError(f"camera views {missing} are missing; got {sorted(views)}")
        return [views[c] for c in cameras]
    views = list(views)
    if len(views) != len(cameras):
        raise ValueError(f"expected {len(cameras)} camera views ({', '.join(cameras)}), got {len(views)}")
    return views


def _to_float_chw(img) -> tuple[torch.Tensor, bool]:
    """One camera view -> (B, 3, H, W) float in [0, 1], and whether the input was batched."""
    t = _as_tensor(img)
    if t.dtype == torch.uint8:
        batched = t.dim() == 4
        t = t if batched else t[None]
        if t.shape[-1] != 3:
            raise ValueError(f"uint8 images must be channel-last (..., H, W, 3), got shape {tuple(t.shape)}")
        t = t.permute(0, 3, 1, 2).float().div_(255.0)  # (B, 3, H, W)
    else:
        batched = t.dim() == 4
        t = t if batched else t[None]
        if t.shape[1] != 3:
            raise ValueError(f"float images must be channel-first (..., 3, H, W), got shape {tuple(t.shape)}")
        t = t.float()
    return t, batched


def resize_images(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, *size); area when shrinking (no aliasing), bilinear when growing."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if x.shape[-2] >= size[0] and x.shape[-1] >= size[1]:
        return F.interpolate(x, size=size, mode="area")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=False)


def mosaic_images(views, size: tuple[int, int] | None = None, cameras: Sequence[str] = CAMERAS) -> torch.Tensor:
    """Per-camera images -> one (B, 3, H, n*W) float mosaic in [0, 1], cameras side by side.

    views: a mapping camera -> image or a sequence in `cameras` order (see the module docstring
    for dtypes); size: per-camera (H, W) to resize to, None keeps the input size.
    """
    tiles, batched = [], None
    for img in _ordered(views, cameras):
        t, b = _to_float_chw(img)
        batched = b if batched is None else batched
        if size is not None:
            t = resize_images(t, tuple(size))
        tiles.append(t)
    shapes = {tuple(t.shape[-2:]) for t in tiles}
    if len(shapes) != 1:
        raise ValueError(f"camera views differ in size {sorted(shapes)}; pass size= to resize them")
    out = torch.cat(tiles, dim=-1)  # (B, 3, H, n*W)
    return out if batched else out[0]


def mosaic_maps(views, size: tuple[int, int] | None = None, kind: str = "depth", cameras: Sequence[str] = CAMERAS):
    """Per-camera depth or segmentation maps -> one (..., H, n*W) mosaic, cameras side by side.

    views: mapping or sequence of (H, W) or (B, H, W) maps (any leading dims);
    size: per-camera (H, W); depth is area-averaged when shrinking (bilinear when growing),
    segmentation resized by nearest neighbour so class ids stay valid.
    Returns float32 depth in metres or int64 class ids.
    """
    if kind not in ("depth", "seg"):
        raise ValueError(f"map kind must be 'depth' or 'seg', got {kind!r}")
    tiles = []
    for m in _ordered(views, cameras):
        t = _as_tensor(m)
        lead = t.shape[:-2]
        t = t.reshape(-1, 1, *t.shape[-2:])  # (N, 1, H, W)
        if kind == "depth":
            t = t.float()
            if size is not None:
                t = resize_images(t, tuple(size))
        else:
            t = t.long()
            if size is not None and tuple(t.shape[-2:]) != tuple(size):
                t = F.interpolate(t.float(), size=tuple(size), mode="nearest-exact").long()
        tiles.append(t.reshape(*lead, *t.shape[-2:]))
    shapes = {tuple(t.shape[-2:]) for t in tiles}
    if len(shapes) != 1:
        raise ValueError(f"camera maps differ in size {sorted(shapes)}; pass size= to resize them")
    return torch.cat(tiles, dim=-1)  # (..., H, n*W)


def observation_mosaic(observation: Mapping, size: tuple[int, int], cameras: Sequence[str] = CAMERAS) -> torch.Tensor:
    """A raw policy-protocol observation -> (1, 3, H, n*W) float RGB mosaic."""
    missing = [f"{c}_rgb" for c in cameras if f"{c}_rgb" not in observation]
    if missing:
        raise KeyError(f"observation lacks {missing}; it has {sorted(observation)}")
    img = mosaic_images({c: observation[f"{c}_rgb"] for c in cameras}, size=size, cameras=cameras)
    return img if img.dim() == 4 else img[None]


def aux_map_size(aux_size: tuple[int, int], n_cameras: int) -> tuple[int, int]:
    """Per-camera (H, W) that makes a mosaic of size aux_size (the whole mosaic's (Ho, Wo))."""
    Ho, Wo = aux_size
    if Wo % n_cameras:
        raise ValueError(f"aux width {Wo} must be divisible by the number of cameras ({n_cameras})")
    return (Ho, Wo // n_cameras)


# Geometry target: metric depth mapped linearly to [0, 1] over the schema's DEPTH_RANGE, so that
# the head's L1 is proportional to metres (1.0 = 2.99 m) and background (far clip) reads 1.
# Linear rather than inverse depth because tabletop scenes span only 0.1-1.5 m, where inverse
# depth would give far objects almost no weight.
def normalize_depth(depth_m: torch.Tensor, depth_range: tuple[float, float] = DEPTH_RANGE) -> torch.Tensor:
    near, far = depth_range
    return (depth_m.clamp(near, far) - near) / (far - near)


def denormalize_depth(depth_n: torch.Tensor, depth_range: tuple[float, float] = DEPTH_RANGE) -> torch.Tensor:
    near, far = depth_range
    return depth_n.clamp(0.0, 1.0) * (far - near) + near


# The pixel pathway's depth channel (pixel_depth): log depth, so that a few centimetres of relief
# read alike near the wrist camera and across the table; 0 at 0.5 m, about +-1 per factor 1.65.
def depth_input(depth_m: torch.Tensor, depth_range: tuple[float, float] = DEPTH_RANGE) -> torch.Tensor:
    return 2.0 * torch.log(depth_m.float().clamp(*depth_range) / 0.5)


def observation_depth(observation: Mapping, size: tuple[int, int], cameras: Sequence[str] = CAMERAS) -> torch.Tensor:
    """A raw observation's `{camera}_depth` maps -> (1, 1, H, n*W) `depth_input` mosaic at the
    per-camera image size: what `data.load_frames(load_pixel_depth=True)` stores for a dataset."""
    missing = [f"{c}_depth" for c in cameras if f"{c}_depth" not in observation]
    if missing:
        raise KeyError(f"observation lacks {missing} (this model's pixel pathway reads depth); it has {sorted(observation)}")
    maps = [np.asarray(observation[f"{c}_depth"], np.float32) for c in cameras]
    maps = [m[..., 0] if m.ndim == 3 and m.shape[-1] == 1 else m for m in maps]
    return depth_input(mosaic_maps(maps, size, "depth", cameras))[None, None]
