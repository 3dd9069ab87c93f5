"""`run_probe` and `geosem probe` end to end on a small schema-valid dataset built here.

The backbones are stand-ins with known content: an "informative" extractor whose tokens are a
fixed random projection of the RGB patch each token covers (the RGB of this dataset encodes depth
and class), and a "noise" extractor with a different token grid whose tokens carry nothing.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from geosem_common import schema
from model import probe as P
from model.probe.clustering import ClusterConfig

torch.set_num_threads(1)

RES = 32


def write_scenes(path, episodes=6, length=10, depth=True, seg=True, seed=0):
    """Each frame: table at a depth ramp, plus 2 boxes of random class at random heights; the RGB
    shows class as hue and depth as brightness, so an RGB-derived token carries both."""
    import h5py

    rng = np.random.default_rng(seed)
    colours = rng.uniform(0.2, 1.0, size=(len(schema.CLASS_NAMES), 3))
    total = 0
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for e in range(episodes):
            g = data.create_group(f"demo_{e}")
            T = length
            obs = g.create_group("obs")
            for c in schema.CAMERAS:
                dep = np.tile(np.linspace(0.6, 1.4, RES, dtype=np.float32)[:, None], (T, 1, RES))
                sg = np.full((T, RES, RES), schema.CLASS_IDS["table"], np.uint8)
                sg[:, :4] = 0  # background strip at the far clip
                dep[:, :4] = schema.DEPTH_RANGE[1]
                for t in range(T):
                    for _ in range(2):
                        y, x = rng.integers(4, RES - 8, 2)
                        cls = int(rng.integers(3, len(schema.CLASS_NAMES)))
                        sg[t, y : y + 8, x : x + 8] = cls
                        dep[t, y : y + 8, x : x + 8] = rng.uniform(0.3, 0.5)
                bright = 1.0 - (np.clip(dep, 0, 1.5) / 1.5)
                img = colours[sg] * (0.3 + 0.7 * bright[..., None])
                obs.create_dataset(f"{c}_rgb", data=(img * 255).astype(np.uint8))
                if depth:
                    obs.create_dataset(f"{c}_depth", data=dep.astype(np.float32))
                if seg:
                    obs.create_dataset(f"{c}_seg", data=sg)
                obs.create_dataset(f"{c}_instance", data=np.full((T, RES, RES), -1, np.int16))
                obs.create_dataset(f"{c}_extrinsics", data=np.tile(np.eye(4, dtype=np.float32), (T, 1, 1)))
            obs.create_dataset("joint_pos", data=np.zeros((T, 7), np.float32))
            obs.create_dataset("gripper_opening", data=np.zeros((T, 1), np.float32))
            obs.create_dataset("ee_pos", data=np.zeros((T, 3), np.float32))
            obs.create_dataset("ee_rot6d", data=np.zeros((T, 6), np.float32))
            g.create_dataset("actions", data=np.zeros((T, schema.ACTION_DIM), np.float32))
            g.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.uint8))
            g.attrs.update(instruction="pick the cube", seed=e, task="easy-pick", variant="base",
                           num_samples=T, success=True)
            total += T
        data.attrs.update(
            schema_version=schema.SCHEMA_VERSION, cameras=json.dumps(list(schema.CAMERAS)),
            intrinsics=json.dumps({c: [[RES, 0, RES / 2], [0, RES, RES / 2], [0, 0, 1]] for c in schema.CAMERAS}),
            resolution=json.dumps([RES, RES]), class_names=json.dumps(list(schema.CLASS_NAMES)),
            control_hz=10.0, action_convention=schema.ACTION_CONVENTION, action_dim=schema.ACTION_DIM,
            state_keys=json.dumps(list(schema.STATE_KEYS)), total_steps=total,
        )
    return path


class FakeExtractor:
    """The TokenExtractor interface with planted token content; counts extraction calls."""

    calls: dict[str, int] = {}

    def __init__(self, name, grid, dim, num_layers, informative):
        self.name, self.grid, self.dim, self.num_layers = name, grid, dim, num_layers
        self.informative = informative
        self.fingerprint = f"fake-{name}-{grid[0]}x{grid[1]}-{informative}"
        rng = np.random.default_rng(11)
        self.proj = rng.normal(size=(3 * 4 * 4, dim)) / 7.0

    def extract(self, observations, layers, batch, progress=None):
        FakeExtractor.calls[self.name] = FakeExtractor.calls.get(self.name, 0) + 1
        h, w = self.grid
        mosaic = np.stack([np.concatenate([o[f"{c}_rgb"] for c in schema.CAMERAS], 1) for o in observations])
        S, H, W, _ = mosaic.shape
        # Area-pool each token cell to 4 x 4 RGB, then project: a token "sees" its own patch.
        x = torch.from_numpy(mosaic).float().permute(0, 3, 1, 2) / 255.0
        pooled = torch.nn.functional.adaptive_avg_pool2d(x, (h * 4, w * 4))  # (S, 3, 4h, 4w)
        cells = pooled.view(S, 3, h, 4, w, 4).permute(0, 2, 4, 1, 3, 5).reshape(S, h * w, 48).numpy()
        out = {}
        for layer in layers:
            rng = np.random.default_rng(layer)
            if self.informative:
                out[layer] = (cells @ self.proj + 0.01 * rng.normal(size=(S, h * w, self.dim))).astype(np.float32)
            else:
                out[layer] = rng.normal(size=(S, h * w, self.dim)).astype(np.float32)
        if progress is not None:
            progress.update(S)
        return out, self.grid


def factory(path, device):
    name = path.name
    if name == "good":
        return FakeExtractor("good", (8, 16), 24, 4, True)
    return FakeExtractor(name, (4, 8), 16, 3, False)


def small_cfg(**kw):
    base = dict(samples=40, heldout_fraction=0.34, seed=0,
                depth=P.DepthProbeConfig(steps=150, batch_size=8, lr=3e-3, height=16),
                cluster=ClusterConfig(knn_k=5, embed_tokens_per_class=50))
    base.update(kw)
    return P.ProbeConfig(**base)


@pytest.fixture
def scenes(tmp_path):
    return write_scenes(tmp_path / "scenes.hdf5")


@pytest.mark.slow
def test_informative_backbone_beats_noise_on_identical_samples(scenes, tmp_path):
    out = tmp_path / "out"
    report = P.run_probe([tmp_path / "good", tmp_path / "noise"], scenes, out, small_cfg(),
                         cache_dir=None, extractor_factory=factory, progress=False, log=lambda m: None)
    good, noise = report["checkpoints"]
    assert good["token_grid"] == [8, 16] and noise["token_grid"] == [4, 8]  # each on its own layout
    assert good["figure_layer"] == 2 and noise["figure_layer"] == 1  # the middle of 4 and of 3 blocks
    g, n = good["layers"]["2"], noise["layers"]["1"]
    assert g["depth"]["abs_rel"] < 0.7 * n["depth"]["abs_rel"], (g["depth"], n["depth"])
    # The informative tokens also beat the token-free per-pixel prior (boxes move between frames).
    assert g["depth"]["abs_rel"] < 0.7 * report["depth_prior"]["abs_rel"]
    assert set(g["depth"]["per_camera"]) == set(schema.CAMERAS)
    # Mostly-table images make plain accuracy start near 1: the balanced accuracy separates them.
    assert g["cluster"]["knn_bal_acc"] > n["cluster"]["knn_bal_acc"] + 0.3, (g["cluster"], n["cluster"])
    assert g["cluster"]["linear_bal_acc"] > n["cluster"]["linear_bal_acc"] + 0.3
    assert g["cluster"]["silhouette"] > n["cluster"]["silhouette"]
    assert n["cluster"]["knn_bal_acc"] < n["cluster"]["chance_bal_acc"] + 0.15
    assert g["cluster"]["knn_bal_acc"] > g["cluster"]["chance_bal_acc"] + 0.3
    # Purity drops straddling tokens, and coarser tokens straddle more often.
    assert 0 < g["cluster"]["tokens_kept"] < g["cluster"]["tokens_total"]
    assert g["cluster"]["kept_fraction"] > n["cluster"]["kept_fraction"]
    # Identical, episode-disjoint samples for both.
    s = report["samples"]
    held_eps = {e for e, h in zip(s["episodes"], s["heldout"]) if h}
    train_eps = {e for e, h in zip(s["episodes"], s["heldout"]) if not h}
    assert held_eps and train_eps and not held_eps & train_eps
    assert s["num_train"] + s["num_heldout"] == 40
    on_disk = json.loads((out / "probe.json").read_text())
    assert on_disk["checkpoints"][0]["layers"]["2"]["depth"]["abs_rel"] == pytest.approx(g["depth"]["abs_rel"])
    for fig in ("probe_depth.png", "probe_clusters.png"):
        assert (out / fig).stat().st_size > 5000
    table = P.format_table(report)
    assert "good" in table and "noise" in table and "AbsRel" in table and "kNN" in table
    assert "per-pixel mean" in table


@pytest.mark.slow
def test_same_seed_same_numbers_and_cache_skips_extraction(scenes, tmp_path):
    FakeExtractor.calls.clear()
    cache = tmp_path / "cache"
    run = lambda out: P.run_probe([tmp_path / "good"], scenes, tmp_path / out, small_cfg(), cache_dir=cache,  # noqa: E731
                                  extractor_factory=factory, progress=False, log=lambda m: None)
    first = run("a")
    assert FakeExtractor.calls == {"good": 1} and first["checkpoints"][0]["extracted"]
    second = run("b")
    assert FakeExtractor.calls == {"good": 1}, "the second probe re-extracted despite the cache"
    assert not second["checkpoints"][0]["extracted"]
    assert first["checkpoints"][0]["layers"] == second["checkpoints"][0]["layers"]
    # Another sample set is another cache entry.
    P.run_probe([tmp_path / "good"], scenes, tmp_path / "c", small_cfg(samples=30), cache_dir=cache,
                extractor_factory=factory, progress=False, log=lambda m: None)
    assert FakeExtractor.calls == {"good": 2}


@pytest.mark.slow
def test_all_layers_gives_a_curve(scenes, tmp_path):
    report = P.run_probe([tmp_path / "good"], scenes, tmp_path / "o", small_cfg(layer="all"), cache_dir=None,
                         extractor_factory=factory, progress=False, log=lambda m: None)
    assert sorted(report["checkpoints"][0]["layers"]) == ["0", "1", "2", "3"]
    assert (tmp_path / "o" / "probe_layers.png").is_file()


def test_layer_out_of_range_names_valid_range(scenes, tmp_path):
    with pytest.raises(P.ProbeInputError, match=r"noise.*3 video blocks.*0\.\.2"):
        P.run_probe([tmp_path / "good", tmp_path / "noise"], scenes, tmp_path / "o", small_cfg(layer=3),
                    cache_dir=None, extractor_factory=factory, progress=False, log=lambda m: None)


@pytest.mark.parametrize("missing", ["depth", "seg"])
def test_dataset_without_one_modality_runs_the_other_part(tmp_path, missing):
    data = write_scenes(tmp_path / "d.hdf5", depth=missing != "depth", seg=missing != "seg")
    notes = []
    report = P.run_probe([tmp_path / "good"], data, tmp_path / "o", small_cfg(), cache_dir=None,
                         extractor_factory=factory, progress=False, log=notes.append)
    entry = report["checkpoints"][0]["layers"]["2"]
    skipped_part = "depth" if missing == "depth" else "cluster"
    kept_part = "cluster" if missing == "depth" else "depth"
    assert skipped_part not in entry and kept_part in entry
    assert skipped_part in report["skipped"] and any("skipped" in n for n in notes)


def test_dataset_without_depth_and_seg_is_refused(tmp_path):
    data = write_scenes(tmp_path / "d.hdf5", depth=False, seg=False)
    with pytest.raises(P.ProbeInputError, match="neither depth nor segmentation"):
        P.run_probe([tmp_path / "good"], data, tmp_path / "o", small_cfg(), cache_dir=None,
                    extractor_factory=factory, progress=False, log=lambda m: None)
