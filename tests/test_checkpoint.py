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
    assert sorted(p.name for p in out.iterdir()) == sorted(ckpt.REQUIRED)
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
