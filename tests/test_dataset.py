"""Dataset files: write -> read round trip, layout for fast window reads, damage detection, the CLI."""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from geosem_common.schema import (ACTION_DIM, CAMERAS, CLASS_NAMES, DATASET_ATTRS, SchemaError, depth_frames,
                                  validate)
from sim.env import make_env
from sim.recording import DatasetWriter, record_episode


def test_round_trip_keeps_every_array(tmp_path):
    env = make_env("easy-pick", "base", 24)
    try:
        rec = record_episode(env, seed=21)
    finally:
        env.close()
    assert rec.success
    path = tmp_path / "rt.hdf5"
    w = DatasetWriter(path, 24, CAMERAS)
    w.add(rec)
    w.close()
    info = validate(path, require=("depth", "seg"))
    assert info.lengths == (rec.num_samples,) and info.resolution == (24, 24)
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        np.testing.assert_array_equal(g["actions"][()], rec.actions)
        for key, value in rec.obs.items():
            stored = g["obs"][key][()]
            if key.endswith("_depth"):
                assert stored.shape == value.shape + (1,)  # robomimic's depth layout: a channel axis
                stored = depth_frames(stored)
            np.testing.assert_array_equal(stored, value, err_msg=key)
        assert g["dones"][()].tolist() == [0] * (rec.num_samples - 1) + [1]
        assert g.attrs["instruction"] == rec.attrs["instruction"] and g.attrs["seed"] == 21
    # the first observation of each step precedes its action: action 0 moves from obs 0's pose
    assert np.linalg.norm(rec.actions[0, :3] - rec.obs["ee_pos"][0]) < 0.05


def test_layout_supports_fast_random_windows(tiny_dataset):
    with h5py.File(tiny_dataset, "r") as f:
        attrs = f["data"].attrs
        assert all(a in attrs for a in DATASET_ATTRS)
        assert json.loads(attrs["class_names"]) == list(CLASS_NAMES)
        g = f["data/demo_0/obs"]
        for cam in CAMERAS:
            for m in ("rgb", "depth", "seg", "instance"):
                ds = g[f"{cam}_{m}"]
                assert ds.chunks[0] == 1 and ds.chunks[1:] == ds.shape[1:]
                assert ds.compression == "lzf"
        assert f["data/demo_0/actions"].shape[1] == ACTION_DIM


def test_schema_check_names_what_is_damaged(tiny_dataset, tmp_path):
    broken = tmp_path / "broken.hdf5"
    broken.write_bytes(tiny_dataset.read_bytes())
    with h5py.File(broken, "a") as f:  # one damaged episode among complete ones
        del f["data/demo_1/obs/third_rgb"]
    with pytest.raises(SchemaError, match="demo_1 lacks the observation 'third_rgb'"):
        validate(broken)
    incomplete = tmp_path / "incomplete.hdf5"
    incomplete.write_bytes(tiny_dataset.read_bytes())
    with h5py.File(incomplete, "a") as f:
        del f["data"].attrs["total_steps"]
    with pytest.raises(SchemaError, match="total_steps"):
        validate(incomplete)


@pytest.mark.slow
def test_dataset_info_and_view(tiny_dataset, tmp_path):
    from geosem_cli.main import app

    runner = CliRunner()
    result = runner.invoke(app, ["dataset", "info", str(tiny_dataset)])
    assert result.exit_code == 0, result.output
    assert "4 episodes" in result.output and "mat" in result.output and "bowl" in result.output
    rrd = tmp_path / "ep.rrd"
    result = runner.invoke(app, ["dataset", "view", str(tiny_dataset), "--episode", "1", "--rrd", str(rrd)])
    assert result.exit_code == 0, result.output
    assert rrd.read_bytes()[:4] == b"RRF2" and rrd.stat().st_size > 10_000
    result = runner.invoke(app, ["dataset", "view", str(tiny_dataset), "--episode", "7", "--rrd", str(rrd)])
    assert result.exit_code == 2 and "between 0 and 3" in result.output


def test_a_version_1_file_with_depth_without_a_channel_axis_still_reads(tiny_dataset, tmp_path):
    from model.training.data import load_frames

    old = tmp_path / "v1.hdf5"
    old.write_bytes(tiny_dataset.read_bytes())
    with h5py.File(old, "a") as f:  # what the previous writer made
        f["data"].attrs["schema_version"] = 1
        for key in ("total", "env_args"):
            del f["data"].attrs[key]
        del f["mask"]
        for name in f["data"]:
            del f[f"data/{name}/rewards"]
            for cam in CAMERAS:
                depth = f[f"data/{name}/obs/{cam}_depth"][()]
                del f[f"data/{name}/obs/{cam}_depth"]
                f[f"data/{name}/obs"].create_dataset(f"{cam}_depth", data=depth[..., 0])
    assert validate(old, require=("depth",)).schema_version == 1
    a = load_frames([old], aux_size=(16, 32))
    b = load_frames([tiny_dataset], aux_size=(16, 32))
    np.testing.assert_array_equal(a.depth, b.depth)
    result = CliRunner().invoke(__import__("geosem_cli.main", fromlist=["app"]).app,
                                ["collect", "easy-pick", "-n", "1", "--out", str(old), "--append"])
    assert result.exit_code == 2 and "schema version 1" in result.stderr


def _with_episode_removed(tmp_path, name: str, lengths=(4, 5, 6)):
    """A small dataset whose episodes have distinct lengths, with one of them deleted afterwards
    (its name stays in /mask, as robomimic's filter keys are left by an edit with h5py)."""
    from fakes import synthetic_episode

    path = tmp_path / f"without-{name or 'none'}.hdf5"
    rng = np.random.default_rng(0)
    with DatasetWriter(path, 16, CAMERAS) as w:
        for i, length in enumerate(lengths):
            w.add(synthetic_episode(i, length, 16, rng))
        w.close()
    if name:
        with h5py.File(path, "a") as f:
            del f[f"data/{name}"]
    return path


def test_check_and_info_hold_the_masks_against_the_episodes(tmp_path):
    from geosem_cli.main import app

    runner = CliRunner()
    whole = _with_episode_removed(tmp_path, "")
    result = runner.invoke(app, ["dataset", "check", str(whole)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["dataset", "info", str(whole)])
    assert result.exit_code == 0 and "split (/mask): 2 train, 1 valid" in result.stdout, result.output

    edited = _with_episode_removed(tmp_path, "demo_1")  # /mask/train lists demo_0 and demo_1 (split_masks(3))
    result = runner.invoke(app, ["dataset", "check", str(edited)])
    assert result.exit_code == 2 and result.stdout == "", result.output
    assert result.stderr.strip().splitlines() == [
        f"error: {edited}: /mask/train lists demo_1, which the file does not hold (removed after collection?), so "
        "robomimic's split would fail on it; restore the episode, or delete the file's /mask group (robomimic then "
        "trains on every episode)"]
    result = runner.invoke(app, ["dataset", "info", str(edited)])
    assert result.exit_code == 0, result.output
    assert "2 episodes, 10 steps" in result.stdout and "split (/mask): 1 train, 1 valid" in result.stdout
    assert "/mask/train also lists demo_1, which the file does not hold (not counted" in result.stdout


def test_view_shows_the_episode_asked_for_or_says_it_is_missing(tmp_path):
    """--episode I is demo_I: with demo_1 deleted, 1 is refused (it used to show demo_2, the
    second episode left) and 2 shows demo_2 (its 6 steps, not demo_1's 5)."""
    from geosem_cli.main import app

    runner = CliRunner()
    edited = _with_episode_removed(tmp_path, "demo_1")
    rrd = tmp_path / "ep.rrd"
    result = runner.invoke(app, ["dataset", "view", str(edited), "--episode", "1", "--rrd", str(rrd)])
    assert result.exit_code == 2 and not rrd.exists()
    assert result.stderr.strip() == (f"error: {edited} has no demo_1 (removed after collection?); its episodes are "
                                     "demo_0, demo_2")
    result = runner.invoke(app, ["dataset", "view", str(edited), "--episode", "2", "--rrd", str(rrd)])
    assert result.exit_code == 0, result.output
    assert f"wrote demo_2 (6 steps) to {rrd}" in result.stdout and rrd.stat().st_size > 0
    result = runner.invoke(app, ["dataset", "view", str(edited), "--episode", "3", "--rrd", str(rrd)])
    assert result.exit_code == 2 and "--episode must be between 0 and 2" in result.stderr
