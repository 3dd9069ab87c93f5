"""Camera mosaics and target normalizations."""

import numpy as np
import pytest
import torch

from geosem_common.schema import CAMERAS, DEPTH_RANGE
from model.network.preprocess import (
    denormalize_depth,
    mosaic_images,
    mosaic_maps,
    normalize_depth,
    observation_mosaic,
)


def _views(h=8, w=6):
    return {c: np.full((h, w, 3), 40 * (i + 1), np.uint8) for i, c in enumerate(CAMERAS)}


def test_uint8_hwc_mosaic_in_camera_order():
    views = _views()
    m = mosaic_images(views)
    assert m.shape == (3, 8, 12) and m.dtype == torch.float32
    assert torch.allclose(m[:, :, :6], torch.full((3, 8, 6), 40 / 255))
    assert torch.allclose(m[:, :, 6:], torch.full((3, 8, 6), 80 / 255))
    # a mapping in another insertion order gives the same mosaic (CAMERAS order, not dict order)
    rev = {c: views[c] for c in reversed(CAMERAS)}
    assert torch.equal(mosaic_images(rev), m)


def test_batched_float_and_resize():
    x = [torch.rand(2, 3, 16, 16), torch.rand(2, 3, 16, 16)]
    m = mosaic_images(x, size=(8, 8))
    assert m.shape == (2, 3, 8, 16)
    # area resize = 2x2 block means
    torch.testing.assert_close(m[0, :, 0, 0], x[0][0, :, :2, :2].mean((-1, -2)))


def test_uint8_and_float_agree():
    views = {c: np.random.default_rng(i).integers(0, 256, (4, 10, 10, 3), dtype=np.uint8) for i, c in enumerate(CAMERAS)}
    a = mosaic_images(views, size=(6, 6))
    b = mosaic_images({c: torch.from_numpy(v).permute(0, 3, 1, 2).float() / 255 for c, v in views.items()}, size=(6, 6))
    torch.testing.assert_close(a, b)


def test_seg_resize_keeps_valid_ids_and_depth_averages():
    seg = {c: np.random.default_rng(0).integers(0, 9, (3, 16, 16), dtype=np.uint8) for c in CAMERAS}
    s = mosaic_maps(seg, size=(5, 5), kind="seg")
    assert s.shape == (3, 5, 10) and s.dtype == torch.int64
    assert set(s.unique().tolist()) <= set(range(9))
    depth = {c: np.full((16, 16), 0.5 + i, np.float32) for i, c in enumerate(CAMERAS)}
    d = mosaic_maps(depth, size=(4, 4), kind="depth")
    assert d.shape == (4, 8) and torch.allclose(d[:, 4:], torch.full((4, 4), 1.5))


def test_errors_name_the_problem():
    with pytest.raises(KeyError, match="wrist"):
        mosaic_images({"third": np.zeros((4, 4, 3), np.uint8)})
    with pytest.raises(ValueError, match="differ in size"):
        mosaic_images([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 6, 3), np.uint8)])
    with pytest.raises(KeyError, match="wrist_rgb"):
        observation_mosaic({"third_rgb": np.zeros((4, 4, 3), np.uint8)}, size=(4, 4))


def test_depth_normalization_round_trip_and_range():
    d = torch.tensor([0.0, DEPTH_RANGE[0], 1.0, DEPTH_RANGE[1], 9.0])
    n = normalize_depth(d)
    assert n.min() == 0.0 and n.max() == 1.0 and 0.3 < n[2] < 0.35
    torch.testing.assert_close(denormalize_depth(n)[1:4], d[1:4])


def test_observation_mosaic_is_batched():
    obs = {f"{c}_rgb": v for c, v in _views(12, 12).items()}
    m = observation_mosaic(obs, size=(8, 8))
    assert m.shape == (1, 3, 8, 16)
