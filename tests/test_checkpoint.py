"""Checkpoint I/O: round trip, the `last` pointer, export, loading any form, one-sentence errors."""

from __future__ import annotations

import json

import pytest
import torch

from model.training import checkpoint as ckpt


def _tensors(seed=0):
    g = torch.Generator().manual_seed(seed)
    model = {"blocks.0.w": torch.randn(4, 3, generator=g), "dense.head.w": torch.randn(2, generator=g),
             "action_head.b": torch.randn(5, generator=g)}
    ae = {"encoder.w": torch.randn(3, 3, generator=g), "latent_mean": torch.zeros(4)}
    return model, ae


CONFIG = {"variant": "geosem", "layout": {"cameras": ["third", "wrist"], "action_dim": 10, "state_dim": 17}}
STATS = {"action_min": [0.0] * 10}


def _save(run, step, seed=0, keep=3):
    model, ae = _tensors(seed)
    return ckpt.save_step(run, step, CONFIG, model, ae, STATS, {"step": step, "opt": torch.ones(2)}, keep=keep)


def test_round_trip_and_last_pointer(tmp_path):
    run = tmp_path / "run"
    _save(run, 10, seed=1)
    folder = _save(run, 20, seed=2)
    assert (run / "checkpoints" / "last").read_text().strip() == "step_0000020"
    loaded = ckpt.load(run)  # a run folder resolves to its `last`
    assert loaded.folder == folder and loaded.has_training_state
    model, ae = _tensors(2)
    assert loaded.model.keys() == model.keys() and all(torch.equal(loaded.model[k], model[k]) for k in model)
    assert all(torch.equal(loaded.autoencoder[k], ae[k]) for k in ae)
    assert loaded.config == CONFIG and loaded.stats == STATS
    assert ckpt.load_training_state(folder)["step"] == 20
    # an older step folder loads on its own
    assert torch.equal(ckpt.load(run / "checkpoints" / "step_0000010").model["blocks.0.w"], _tensors(1)[0]["blocks.0.w"])


def test_only_the_newest_folders_are_kept_and_partials_are_ignored(tmp_path):
    run = tmp_path / "run"
    for s in (1, 2, 3, 4):
        _save(run, s, keep=2)
    names = sorted(p.name for p in (run / "checkpoints").iterdir() if p.is_dir())
    assert names == ["step_0000003", "step_0000004"]
    # a save interrupted before its rename leaves a .partial folder that nothing points to
    (run / "checkpoints" / "step_0000005.partial").mkdir()
    assert ckpt.load(run).folder.name == "step_0000004"


def test_export_drops_training_state_and_heads(tmp_path):
    folder = _save(tmp_path / "run", 5)
    out = ckpt.export(folder, tmp_path / "run" / "export", ("dense.",))
    assert sorted(p.name for p in out.iterdir()) == sorted(ckpt.REQUIRED + (ckpt.CHECKSUMS,))
    exported = ckpt.load(out)
    assert set(exported.model) == {"blocks.0.w", "action_head.b"} and not exported.has_training_state
    # a run folder whose checkpoints are gone still resolves to its export
    import shutil

    shutil.rmtree(tmp_path / "run" / "checkpoints")
    assert ckpt.load(tmp_path / "run").folder == out
    with pytest.raises(ckpt.CheckpointError, match="export cannot be resumed"):
        ckpt.load_training_state(out)


def test_missing_and_damaged_checkpoints_are_one_sentence_errors(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="does not exist"):
        ckpt.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ckpt.CheckpointError, match="neither a run folder"):
        ckpt.load(tmp_path / "empty")
    folder = _save(tmp_path / "run", 1)
    (folder / ckpt.MODEL).write_bytes((folder / ckpt.MODEL).read_bytes()[:40])
    with pytest.raises(ckpt.CheckpointError, match="damaged weights"):
        ckpt.load(folder)
    (folder / ckpt.AUTOENCODER).unlink()
    with pytest.raises(ckpt.CheckpointError, match="missing autoencoder.safetensors"):
        ckpt.load(folder)
    (tmp_path / "run" / "checkpoints" / "last").write_text("step_0000099\n")
    with pytest.raises(ckpt.CheckpointError, match="does not exist"):
        ckpt.load(tmp_path / "run")


def test_layout_mismatch_names_what_differs():
    ckpt.check_layout(CONFIG, ("third", "wrist"), 10, 17)
    with pytest.raises(ckpt.CheckpointError, match=r"cameras \['third', 'wrist'\] \(needed \['third'\]\)"):
        ckpt.check_layout(CONFIG, ("third",), 10, 17)
    with pytest.raises(ckpt.CheckpointError, match="action_dim 10 \\(needed 7\\)"):
        ckpt.check_layout(CONFIG, ("third", "wrist"), 7, 17)


def test_checkpoint_errors_are_user_errors_of_the_cli():
    from geosem_common.schema import SchemaError

    assert issubclass(ckpt.CheckpointError, SchemaError)
    assert json.loads(json.dumps(CONFIG)) == CONFIG


# --- checksums ----------------------------------------------------------------------------------


def _flip_a_byte(path, where=None):
    """One byte of a file with its lowest bit flipped (by default in its middle: in a weights
    file, inside the tensor data, past the header, so the file still parses)."""
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2 if where is None else where] ^= 0x01
    path.write_bytes(bytes(raw))


def test_every_checkpoint_carries_the_sha256_of_its_tensor_files(tmp_path):
    import hashlib

    folder = _save(tmp_path / "run", 3)
    sums = json.loads((folder / ckpt.CHECKSUMS).read_text())["sha256"]
    assert sorted(sums) == sorted(ckpt.CHECKSUMMED)
    for name, digest in sums.items():
        assert digest == hashlib.sha256((folder / name).read_bytes()).hexdigest()
    export = ckpt.export(folder, tmp_path / "run" / "export", ())
    assert sorted(json.loads((export / ckpt.CHECKSUMS).read_text())["sha256"]) == [ckpt.AUTOENCODER, ckpt.MODEL]
    assert not list((tmp_path / "run").glob("**/*.partial"))  # written inside the folder before its rename


def test_a_flipped_bit_in_a_tiny_runs_weights_is_refused_in_one_sentence(tiny_run, tmp_path):
    """One flipped bit in model.safetensors still parses (safetensors has no checksum of its own),
    so without checksums it would be evaluated; with them every loader refuses it in one sentence
    naming the file, and the intact run beside it still loads."""
    import shutil

    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from geosem_cli.main import app
    from model.policy.policy import WAMPolicy

    run_dir, _ = tiny_run
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    step = ckpt.last_step_folder(copy)
    intact = {k: v.clone() for k, v in load_file(str(step / ckpt.MODEL)).items()}  # not views of the file
    _flip_a_byte(step / ckpt.MODEL)
    flipped = load_file(str(step / ckpt.MODEL))  # parses: the damage is in a tensor's values
    assert flipped.keys() == intact.keys()
    assert any(not torch.equal(flipped[k], intact[k]) for k in intact)

    expected = (f"checkpoint {step} has damaged weights: model.safetensors does not match the SHA-256 that "
                "checksums.json recorded when it was saved; use another step folder or copy the checkpoint "
                "again from its source")
    for loader in (ckpt.load, ckpt.summary, WAMPolicy):
        with pytest.raises(ckpt.CheckpointError) as e:
            loader(copy)
        assert str(e.value) == expected and "\n" not in str(e.value)
    result = CliRunner().invoke(app, ["eval", str(copy), "--task", "easy-pick", "--episodes", "1"])
    assert result.exit_code == 2 and result.stderr.strip().splitlines() == [f"error: {expected}"], result.stderr
    assert ckpt.load(run_dir).folder == ckpt.last_step_folder(run_dir)  # the original verifies

    _flip_a_byte(copy / "export" / ckpt.AUTOENCODER)
    with pytest.raises(ckpt.CheckpointError, match="export has damaged weights: autoencoder.safetensors does not"):
        ckpt.load(copy / "export")
    _flip_a_byte(step / ckpt.TRAINING_STATE)
    with pytest.raises(ckpt.CheckpointError, match="has damaged training state: training_state.pt does not match"):
        ckpt.load_training_state(step)


def test_a_checkpoint_written_before_checksums_loads_unverified_and_a_damaged_list_is_refused(tmp_path):
    folder = _save(tmp_path / "run", 1)
    _flip_a_byte(folder / ckpt.MODEL, where=-1)  # in the data of the file's last tensor (the file is mostly header)
    with pytest.raises(ckpt.CheckpointError, match="damaged weights: model.safetensors"):
        ckpt.load(folder)
    (folder / ckpt.CHECKSUMS).write_text('{"sha256": {"model.safe')  # cut short
    with pytest.raises(ckpt.CheckpointError, match="has a damaged checksums.json, so its weights cannot be verified"):
        ckpt.load(folder)
    (folder / ckpt.CHECKSUMS).unlink()  # the layout before checksums: nothing to verify against
    loaded, saved = ckpt.load(folder), _tensors()[0]
    assert loaded.model.keys() == saved.keys() and ckpt.load_training_state(folder)["step"] == 1
    assert sum(not torch.equal(loaded.model[k], saved[k]) for k in saved) == 1  # loaded as it is, flipped bit and all


def test_a_resume_from_a_damaged_step_folder_is_one_sentence_that_says_how_to_go_back(tmp_path):
    from model.training import train as T

    run = tmp_path / "run"
    _save(run, 1)
    folder = _save(run, 2)
    (folder / ckpt.STATS).write_text('{"action_min": [0.0,')
    with pytest.raises(ckpt.CheckpointError, match=r"^.*step_0000002/stats.json cannot be read \(JSONDecodeError\), so "
                       r"the run cannot resume from it; to resume from an earlier step folder, write its name into "
                       r".*/run/checkpoints/last$"):
        T._resume_point(run)
    (run / "checkpoints" / "last").write_text("step_0000001\n")  # what the message says to do
    assert T._resume_point(run)[1]["step"] == 1
