"""The probe on a real (briefly trained) tiny checkpoint and a dataset collected in simulation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from geosem_common import schema
from model import probe as P
from model.probe.clustering import ClusterConfig

torch.set_num_threads(1)

pytestmark = pytest.mark.slow  # minutes of multi-process or trained-checkpoint work


@pytest.fixture(scope="module")
def preset_run(tiny_dataset, tmp_path_factory):
    """A tiny-preset run trained for a handful of steps at the dataset's 48 px (a real checkpoint
    with the real loader, autoencoder and video expert; the numbers it gives are not meaningful)."""
    from model.training import train as T
    from model.training.runconfig import add_layout, resolve_run_config

    run_dir = tmp_path_factory.mktemp("probe_run") / "run"
    cfg = resolve_run_config(
        [tiny_dataset], "geosem", "tiny",
        overrides={"train.steps": 3, "train.ae_steps": 3, "train.batch_size": 4, "train.ae_batch_size": 4,
                   "train.val_every": 1000, "train.ckpt_every": 1000, "train.num_threads": 1,
                   "image_size": [48, 48], "aux_size": [24, 48]},
    )
    T.run(run_dir, add_layout(cfg), progress=False)
    return run_dir


def cfg(**kw):
    base = dict(samples=32, heldout_fraction=0.25, depth=P.DepthProbeConfig(steps=60, batch_size=8, height=24),
                cluster=ClusterConfig(knn_k=3, embed_tokens_per_class=30))
    return P.ProbeConfig(**(base | kw))


def test_real_checkpoint_tokens_cached_and_better_than_noise(preset_run, tiny_dataset, tmp_path):
    cache = tmp_path / "cache"
    quiet = dict(progress=False, log=lambda m: None)
    first = P.run_probe([preset_run], tiny_dataset, tmp_path / "a", cfg(), cache_dir=cache, **quiet)
    ck = first["checkpoints"][0]
    assert ck["num_layers"] == 4 and ck["figure_layer"] == 2
    assert ck["token_grid"] == [3, 6]  # 48 x 96 mosaic / (8 x 2)
    assert ck["extracted"]
    entry = ck["layers"]["2"]
    assert 0 < entry["depth"]["abs_rel"] < 10 and 0 <= entry["depth"]["delta1"] <= 1
    assert entry["cluster"]["tokens_kept"] > 0

    # A second probe of the same checkpoint reads the cache, and the recipe reproduces itself.
    second = P.run_probe([preset_run], tiny_dataset, tmp_path / "b", cfg(), cache_dir=cache, **quiet)
    assert not second["checkpoints"][0]["extracted"]
    assert second["checkpoints"][0]["layers"] == ck["layers"]

    # The control: the same probe on noise tokens of the same shape does worse than the
    # checkpoint's tokens, which are a function of the image.
    info = schema.validate(tiny_dataset)
    samples = P.select_samples(info, 32, 0.25, 0)
    hit = P.FeatureCache(cache).load(ck["fingerprint"], samples.key(P.dataset_fingerprint(info.path)), 2)
    assert hit is not None
    tokens, grid, _ = hit
    targets = P.load_targets(info, samples, 24)
    noise = np.random.default_rng(0).normal(size=tokens.shape).astype(np.float32)
    real_m, _ = P.probe_depth(tokens, grid, targets.depth, samples, cfg().depth)
    noise_m, _ = P.probe_depth(noise, grid, targets.depth, samples, cfg().depth)
    assert real_m["abs_rel"] < noise_m["abs_rel"], (real_m, noise_m)


def test_cli_on_real_checkpoint(preset_run, tiny_dataset, tmp_path):
    from geosem_cli.main import app

    runner = CliRunner()
    base = ["probe", str(preset_run), "--data", str(tiny_dataset), "--out", str(tmp_path / "o"), "--samples", "24",
            "--steps", "20", "--depth-height", "24", "--cache", str(tmp_path / "cache"), "--no-progress"]
    r = runner.invoke(app, base + ["--layer", "9"])
    assert r.exit_code == 2 and "0..3" in r.output, r.output
    r = runner.invoke(app, base)
    assert r.exit_code == 0, r.output
    assert "AbsRel" in r.output and "kNN" in r.output
    report = json.loads((tmp_path / "o" / "probe.json").read_text())
    assert report["samples"]["num_train"] + report["samples"]["num_heldout"] == 24
    assert (tmp_path / "o" / "probe_depth.png").is_file() and (tmp_path / "o" / "probe_clusters.png").is_file()


def test_batched_extraction_equals_one_observation_at_a_time(preset_run, tiny_dataset):
    """Batching (and padding instructions of different lengths) must not change a token: each
    must be what the deployed policy computes for that observation alone."""
    info = schema.validate(tiny_dataset)
    samples = P.select_samples(info, 6, 0.5, 0)
    obs = P.read_observations(info.path, samples, info.cameras)
    obs[0] = dict(obs[0], instruction="pick up the cube and lift it well above the table, slowly")
    ex = P.TokenExtractor(preset_run)
    batched, grid = ex.extract(obs, [1, 3], batch=6)
    single, _ = ex.extract(obs, [1, 3], batch=1)
    assert grid == (3, 6) and batched[1].shape == (6, 18, 128)
    for layer in (1, 3):
        np.testing.assert_allclose(batched[layer], single[layer], rtol=1e-4, atol=1e-5)
    # Tokens depend on the observation: two different frames do not give the same tokens.
    assert not np.allclose(single[3][1], single[3][2])
