"""`geosem collect` and the collection library: determinism, safe files, clear errors."""

import multiprocessing as mp
import os
import signal

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from geosem_common.schema import validate
from sim.collect import CollectConfig, collect


def arrays(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        for name, g in f["data"].items():
            out[name + "@seed"] = int(g.attrs["seed"])
    return out


@pytest.mark.slow
def test_same_command_gives_identical_data_with_one_or_two_workers(tmp_path):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    collect(CollectConfig("easy-pick", 2, a, workers=1, seed=3, resolution=24))
    collect(CollectConfig("easy-pick", 2, b, workers=2, seed=3, resolution=24))
    da, db = arrays(a), arrays(b)
    assert da.keys() == db.keys() and len(da) > 20
    for key in da:
        np.testing.assert_array_equal(da[key], db[key], err_msg=key)


@pytest.mark.slow
def test_a_worker_that_dies_ends_the_collection_with_one_sentence_and_no_file(tmp_path):
    out = tmp_path / "x.hdf5"

    def kill_a_worker(kept, failed):
        if kept == 1:
            os.kill(mp.active_children()[0].pid, signal.SIGKILL)

    with pytest.raises(RuntimeError, match="a collection worker process died; nothing was written"):
        collect(CollectConfig("easy-pick", 6, out, workers=2, resolution=24), progress=kill_a_worker)
    assert not mp.active_children()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.slow
def test_interrupted_collection_leaves_no_file(tmp_path):
    out = tmp_path / "x.hdf5"

    def interrupt(kept, failed):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        collect(CollectConfig("easy-pick", 3, out, resolution=16), progress=interrupt)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_append_continues_with_new_seeds(tiny_dataset, tmp_path):
    out = tmp_path / "app.hdf5"
    out.write_bytes(tiny_dataset.read_bytes())
    before = validate(out)
    collect(CollectConfig("easy-pick", 2, out, resolution=48, mode="a"))
    after = validate(out)
    assert len(after.episodes) == len(before.episodes) + 2
    with h5py.File(out, "r") as f:
        seeds = [int(f["data"][n].attrs["seed"]) for n in after.episodes]
        assert int(f["data"].attrs["total_steps"]) == sum(after.lengths)
    assert len(set(seeds)) == len(seeds)


def test_append_refuses_a_different_resolution(tiny_dataset, tmp_path):
    from geosem_common.schema import SchemaError

    out = tmp_path / "app.hdf5"
    out.write_bytes(tiny_dataset.read_bytes())
    with pytest.raises(SchemaError, match="resolution"):
        collect(CollectConfig("easy-pick", 1, out, resolution=32, mode="a"))
    assert validate(out).episodes == validate(tiny_dataset).episodes


@pytest.fixture
def cli():
    from geosem_cli.main import app

    runner = CliRunner()
    return lambda *args: runner.invoke(app, ["collect", *map(str, args)])


def one_sentence_error(result):
    assert result.exit_code == 2, result.output
    text = result.output.strip()
    assert text.startswith("error: ") and "\n" not in text and "Traceback" not in text
    return text


def test_cli_refuses_existing_output_unless_asked(cli, tmp_path):
    out = tmp_path / "d.hdf5"
    out.write_bytes(b"precious")
    assert "--overwrite" in one_sentence_error(cli("easy-pick", "-n", 1, "--out", out))
    assert out.read_bytes() == b"precious"
    result = cli("easy-pick", "-n", 1, "--resolution", 16, "--out", out, "--overwrite")
    assert result.exit_code == 0, result.output
    assert "kept 1 episodes" in result.output and "discarded 0" in result.output
    assert len(validate(out).episodes) == 1


def test_cli_refuses_a_detour_out_of_range_or_for_meta_world(cli, tmp_path):
    out = tmp_path / "d.hdf5"
    assert "detour" in one_sentence_error(cli("easy-pick", "-n", 1, "--detour", 0.5, "--out", out))
    assert "Meta-World" in one_sentence_error(cli("metaworld/reach-v3", "-n", 1, "--detour", 0.05, "--out", out))
    assert not out.exists()


def test_cli_lists_tasks_and_scenes(cli):
    result = cli("--list")
    assert result.exit_code == 0
    for name in ("easy-pick", "multi-pick", "multi-goal", "pick-pour", "b1", "b2"):
        assert name in result.output
