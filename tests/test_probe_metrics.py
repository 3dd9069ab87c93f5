"""Depth metrics, token labelling, clustering metrics and the depth probe on synthetic tokens."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geosem_common import schema
from model.probe import clustering as C
from model import probe as P
from model.probe import clusters as PC
from model.probe import depth as PD

torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------
# depth metrics


def test_depth_metrics_known_values():
    gt = np.full((2, 4, 4), 1.0, np.float32)
    perfect = P.depth_metrics(gt.copy(), gt)
    assert perfect["abs_rel"] == pytest.approx(0.0)
    assert perfect["rmse"] == pytest.approx(0.0)
    assert perfect["delta1"] == 1.0
    # A 30% overestimate everywhere: AbsRel 0.3, RMSE 0.3 m, ratio 1.3 fails 1.25 but passes 1.5625.
    off = P.depth_metrics(gt * 1.3, gt)
    assert off["abs_rel"] == pytest.approx(0.3, abs=1e-6)
    assert off["rmse"] == pytest.approx(0.3, abs=1e-6)
    assert (off["delta1"], off["delta2"], off["delta3"]) == (0.0, 1.0, 1.0)
    # Underestimates count symmetrically in delta: 1 / 0.75 = 1.333 > 1.25.
    assert P.depth_metrics(gt * 0.75, gt)["delta1"] == 0.0


def test_depth_metrics_ignore_clipped_pixels():
    gt = np.full((1, 2, 2), 1.0, np.float32)
    gt[0, 0, 0] = schema.DEPTH_RANGE[1]  # empty background at the far clip
    pred = gt.copy()
    pred[0, 0, 0] = 0.1  # wildly wrong on the invalid pixel only
    m = P.depth_metrics(pred, gt)
    assert m["pixels"] == 3
    assert m["abs_rel"] == pytest.approx(0.0)


def test_depth_prior_is_per_pixel_geometric_mean_of_valid_training_pixels():
    d = np.stack([np.full((2, 3), 0.5, np.float32), np.full((2, 3), 2.0, np.float32)])
    d[1, 0, 0] = schema.DEPTH_RANGE[1]  # invalid in the second map: only the first counts there
    prior = P.depth_prior(d)
    assert prior[0, 0] == pytest.approx(0.5)
    assert prior[1, 1] == pytest.approx(1.0)  # sqrt(0.5 * 2.0)


def test_camera_metrics_split_the_mosaic_width():
    gt = np.ones((1, 2, 4), np.float32)
    pred = gt.copy()
    pred[..., 2:] = 2.0  # the second camera is off by 100%
    m = P.camera_metrics(pred, gt, ("third", "wrist"))
    assert m["third"]["abs_rel"] == pytest.approx(0.0) and m["wrist"]["abs_rel"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------
# token labelling


def test_token_labels_majority_and_purity():
    # 4 x 4 image, 2 x 2 token grid: each token covers a 2 x 2 block.
    seg = np.zeros((1, 4, 4), np.uint8)
    seg[0, :2, :2] = 4  # token 0: pure cube
    seg[0, :2, 2:] = [[5, 5], [5, 1]]  # token 1: 3/4 cylinder
    seg[0, 2:, :2] = [[1, 2], [1, 2]]  # token 2: 50/50 table / mat
    seg[0, 2:, 2:] = 3  # token 3: pure robot
    labels, share = C.token_labels(seg, (2, 2), len(schema.CLASS_NAMES), purity=0.75)
    assert labels.tolist() == [[4, 5, -1, 3]]
    assert share[0].tolist() == pytest.approx([1.0, 0.75, 0.5, 1.0])
    strict, _ = C.token_labels(seg, (2, 2), len(schema.CLASS_NAMES), purity=0.9)
    assert strict.tolist() == [[4, -1, -1, 3]]


def test_token_labels_uneven_grid_covers_every_pixel():
    cell = C.token_pixel_index(7, 10, (3, 4))
    assert cell.min() == 0 and cell.max() == 11
    assert set(np.unique(cell)) == set(range(12))
    # A class confined to the last row of tokens is found there and nowhere else.
    seg = np.zeros((1, 7, 10), np.uint8)
    seg[0, cell[:, 0].tolist().index(8):, :] = 6
    labels, _ = C.token_labels(seg, (3, 4), len(schema.CLASS_NAMES), purity=1.0)
    assert labels[0, 8:].tolist() == [6, 6, 6, 6]
    assert set(labels[0, :4].tolist()) == {0}


# ------------------------------------------------------------------------------------------
# clustering metrics on planted structure


def _planted(n_per_class: int, classes: int, dim: int, sep: float, seed: int):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(classes, dim)) * sep
    y = np.repeat(np.arange(classes), n_per_class)
    x = centres[y] + rng.normal(size=(len(y), dim))
    return x.astype(np.float32), y


def test_cluster_metrics_high_on_planted_classes_and_chance_when_shuffled():
    cfg = C.ClusterConfig(knn_k=5, seed=0)
    fx, fy = _planted(120, 4, 16, sep=3.0, seed=1)
    qx, qy = _planted(60, 4, 16, sep=3.0, seed=1)  # same centres (same seed), fresh noise below
    qx = qx + np.random.default_rng(7).normal(size=qx.shape).astype(np.float32) * 0.1
    good = C.cluster_metrics(fx, fy, qx, qy, cfg)
    assert good["knn_acc"] > 0.95
    assert good["linear_acc"] > 0.95
    assert good["silhouette"] > 0.3
    assert good["chance_acc"] == pytest.approx(0.25)

    rng = np.random.default_rng(3)
    bad = C.cluster_metrics(fx, rng.permutation(fy), qx, rng.permutation(qy), cfg)
    assert abs(bad["knn_acc"] - 0.25) < 0.12
    assert abs(bad["linear_acc"] - 0.25) < 0.12
    assert abs(bad["knn_bal_acc"] - bad["chance_bal_acc"]) < 0.12
    assert abs(bad["silhouette"]) < 0.05


def test_cluster_metrics_undefined_with_one_class():
    x = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    y = np.zeros(20, np.int64)
    m = C.cluster_metrics(x, y, x, y, C.ClusterConfig())
    assert np.isnan(m["knn_acc"]) and np.isnan(m["silhouette"])


def test_embeddings_shape_and_determinism():
    x, y = _planted(30, 3, 8, sep=3.0, seed=0)
    a = C.embed_2d(x, "pca", seed=0)
    assert a.shape == (90, 2)
    np.testing.assert_allclose(a, C.embed_2d(x, "pca", seed=0))
    t = C.embed_2d(x[:40], "tsne", seed=0)
    assert t.shape == (40, 2) and np.isfinite(t).all()
    with pytest.raises(ValueError, match="umap"):
        C.embed_2d(x, "umap")


def test_balanced_pick_caps_each_class():
    y = np.array([0] * 50 + [1] * 3 + [2] * 20)
    pick = C.balanced_pick(y, 10, seed=0)
    counts = np.bincount(y[pick])
    assert counts.tolist() == [10, 3, 10]


# ------------------------------------------------------------------------------------------
# depth probe: informative vs random features


def _smooth_depth(S: int, H: int, W: int, seed: int) -> np.ndarray:
    """Random smooth depth maps in 0.3 .. 1.5 m (a tilted plane plus blobs)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W] / np.array([H, W])[:, None, None]
    maps = []
    for _ in range(S):
        d = 0.6 + 0.5 * yy * rng.uniform(0.5, 1.0) + 0.2 * xx * rng.uniform(-1, 1)
        for _ in range(3):
            cy, cx, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.08, 0.2)
            d = d - 0.25 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r))
        maps.append(np.clip(d, 0.3, 1.5))
    return np.stack(maps).astype(np.float32)


def _tokens_carrying_depth(depth: np.ndarray, grid, dim: int, seed: int, noise: float) -> np.ndarray:
    """Tokens = a fixed random linear map of the depth patch each token covers, plus noise."""
    S, H, W = depth.shape
    h, w = grid
    ph, pw = H // h, W // w
    patches = depth.reshape(S, h, ph, w, pw).transpose(0, 1, 3, 2, 4).reshape(S, h * w, ph * pw)
    rng = np.random.default_rng(seed)
    proj = rng.normal(size=(ph * pw, dim)) / np.sqrt(ph * pw)
    tok = patches @ proj + noise * rng.normal(size=(S, h * w, dim))
    return tok.astype(np.float32)


def _samples(S: int, held_every: int = 4) -> P.SampleSet:
    held = tuple(i % held_every == 0 for i in range(S))
    return P.SampleSet(episodes=tuple(f"demo_{i // 4}" for i in range(S)), steps=tuple(range(S)), heldout=held)


@pytest.mark.parametrize("kind", ["linear", "conv"])
def test_probe_on_informative_features_beats_random(kind):
    grid, S = (4, 8), 48
    depth = _smooth_depth(S, 16, 32, seed=0)
    informative = _tokens_carrying_depth(depth, grid, dim=32, seed=1, noise=0.05)
    random = np.random.default_rng(2).normal(size=informative.shape).astype(np.float32)
    cfg = P.DepthProbeConfig(kind=kind, steps=150, batch_size=8, lr=3e-3, height=16, subpixel=4, conv_channels=16)
    samples = _samples(S)
    good, pred = P.probe_depth(informative, grid, depth, samples, cfg)
    bad, _ = P.probe_depth(random, grid, depth, samples, cfg)
    assert pred.shape == (len(samples.heldout_idx), 16, 32)
    assert good["abs_rel"] < 0.6 * bad["abs_rel"], (good, bad)
    assert good["delta1"] > bad["delta1"]


def test_probe_training_is_deterministic():
    grid, S = (2, 4), 16
    depth = _smooth_depth(S, 8, 16, seed=3)
    tok = _tokens_carrying_depth(depth, grid, dim=8, seed=4, noise=0.1)
    cfg = P.DepthProbeConfig(steps=20, batch_size=4, height=8)
    a, pa = P.probe_depth(tok, grid, depth, _samples(S), cfg)
    b, pb = P.probe_depth(tok, grid, depth, _samples(S), cfg)
    np.testing.assert_array_equal(pa, pb)
    assert a == b


def test_probe_rejects_grid_token_mismatch():
    with pytest.raises(ValueError, match="token grid"):
        P.fit_depth_probe(np.zeros((2, 6, 4), np.float32), np.ones((2, 8, 8), np.float32), (2, 2),
                          P.DepthProbeConfig(steps=1, height=8))


# ------------------------------------------------------------------------------------------
# the split: held-out samples never reach a fit


def test_heldout_samples_never_fitted(monkeypatch):
    """Channel 0 of every token holds its sample index; the fits record what they were given."""
    grid, S, D = (2, 4), 24, 6
    samples = _samples(S, held_every=3)
    depth = _smooth_depth(S, 8, 16, seed=5)
    tok = np.random.default_rng(0).normal(size=(S, 8, D)).astype(np.float32)
    tok[..., 0] = np.arange(S)[:, None]
    seen = {}

    real_fit = P.fit_depth_probe

    def spy_fit(tokens, depth, grid, cfg, progress=None):
        seen["depth"] = set(np.unique(tokens[..., 0]).astype(int))
        return real_fit(tokens, depth, grid, cfg, progress)

    real_metrics = C.cluster_metrics

    def spy_metrics(fit_x, fit_y, query_x, query_y, cfg):
        seen["cluster_fit"] = set(np.unique(fit_x[:, 0]).astype(int))
        seen["cluster_query"] = set(np.unique(query_x[:, 0]).astype(int))
        return real_metrics(fit_x, fit_y, query_x, query_y, cfg)

    monkeypatch.setattr(PD, "fit_depth_probe", spy_fit)
    monkeypatch.setattr(PC, "cluster_metrics", spy_metrics)
    P.probe_depth(tok, grid, depth, samples, P.DepthProbeConfig(steps=2, height=8))
    seg = np.random.default_rng(1).integers(0, 3, size=(S, 8, 16)).astype(np.uint8)
    seg[:, :, :] = np.repeat(np.repeat(np.random.default_rng(2).integers(0, 3, (S, 2, 4)), 4, 1), 4, 2)
    P.probe_clusters(tok, grid, seg, samples, C.ClusterConfig(knn_k=3))

    train, held = set(samples.train_idx.tolist()), set(samples.heldout_idx.tolist())
    assert seen["depth"] == train
    assert seen["cluster_fit"] <= train and seen["cluster_fit"]
    assert seen["cluster_query"] <= held and seen["cluster_query"]


def test_feature_standardization_uses_training_tokens_only():
    """Scaling held-out tokens by 1000x must not change what the probe learned."""
    grid, S = (2, 4), 16
    depth = _smooth_depth(S, 8, 16, seed=6)
    tok = _tokens_carrying_depth(depth, grid, dim=8, seed=7, noise=0.1)
    samples = _samples(S)
    scaled = tok.copy()
    scaled[samples.heldout_idx] *= 1000.0
    cfg = P.DepthProbeConfig(steps=10, batch_size=4, height=8)
    a = P.fit_depth_probe(tok[samples.train_idx], depth[samples.train_idx], grid, cfg)
    b = P.fit_depth_probe(scaled[samples.train_idx], depth[samples.train_idx], grid, cfg)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.std, b.std)


# ------------------------------------------------------------------------------------------
# configuration and layers


def test_config_messages_show_bad_values():
    with pytest.raises(ValueError, match=r"purity \(1.5\)"):
        C.ClusterConfig(purity=1.5)
    with pytest.raises(ValueError, match=r"probe kind \('mlp'\)"):
        P.DepthProbeConfig(kind="mlp")
    with pytest.raises(ValueError, match=r"heldout_fraction \(1.0\)"):
        P.ProbeConfig(heldout_fraction=1.0)


def test_resolve_layers_and_range_message():
    assert P.resolve_layers("middle", 4) == [2]
    assert P.resolve_layers("middle", 5) == [2]
    assert P.resolve_layers("all", 3) == [0, 1, 2]
    assert P.resolve_layers(1, 4) == [1]
    with pytest.raises(P.ProbeInputError, match=r"0\.\.3"):
        P.resolve_layers(4, 4)
    assert P.parse_layer("all") == "all" and P.parse_layer("7") == 7
    with pytest.raises(P.ProbeInputError, match="block index"):
        P.parse_layer("mid")
