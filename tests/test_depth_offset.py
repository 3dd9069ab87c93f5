"""The geometry head's per-pixel prior offset (dense.depth_prior_offset, model/network/dpt.py):
with a zero output the head predicts the prior, a new run sets the offset from its training
windows (the prior that validation reports beside the head), and the option off is the paper's
head."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from fakes import TINY_MODEL, TINY_TRAIN
from model.network.preprocess import normalize_depth
from model.network.wam import GeoSemWAM
from model.training import checkpoint as ckpt
from model.training import train as T
from model.training.runconfig import add_layout, resolve_run_config
from model.training import wam_data as W
from test_data_pipeline import write_synthetic
from test_model_wam import inputs, make_batch, randomize, small_cfg

torch.set_num_threads(1)


def test_a_zero_output_predicts_the_prior_and_the_offset_is_checked():
    cfg = small_cfg("geosem", dense=dict(features=8, reassemble_channels=(4, 4, 8, 8), depth_prior_offset=True))
    model = randomize(GeoSemWAM(cfg)).eval()
    Ho, Wo = cfg.aux_size
    prior = torch.linspace(0.4, 1.8, Ho * Wo).reshape(Ho, Wo)
    model.dense.set_depth_prior(prior)
    with torch.no_grad():
        model.dense.geometry.conv3.weight.zero_()
        model.dense.geometry.conv3.bias.zero_()
    b = make_batch(cfg)
    pred = model.predict_dense(*inputs(b)[:1], b["latents"][:, 1:], *inputs(b)[1:])["depth"]
    torch.testing.assert_close(pred, normalize_depth(prior).expand_as(pred), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="aux size"):
        model.dense.set_depth_prior(prior[:, :-1])
    paper = GeoSemWAM(small_cfg("geosem"))
    assert paper.dense.depth_offset is None
    assert not any("depth_offset" in k for k in paper.state_dict())
    with pytest.raises(ValueError, match="depth_prior_offset"):
        paper.dense.set_depth_prior(prior)


def test_a_new_run_sets_the_offset_at_its_training_windows_prior(tmp_path, monkeypatch):
    measured = []
    real = W.depth_prior_of
    monkeypatch.setattr(W, "depth_prior_of", lambda data, seed: measured.append(real(data, seed)) or measured[-1])
    data = write_synthetic(tmp_path / "d.hdf5", episodes=4, length=12)
    overrides = {f"model.{k}": v for k, v in TINY_MODEL.items()}
    overrides["model.dense.depth_prior_offset"] = True
    overrides.update({f"train.{k}": v for k, v in {**TINY_TRAIN, "steps": 2, "ae_steps": 2}.items()})
    cfg = add_layout(resolve_run_config([data], "geosem", "tiny", None, overrides))
    run = tmp_path / "run"
    T.run(run, cfg, progress=False)
    weights = load_file(str(ckpt.last_step_folder(run) / ckpt.MODEL))
    prior = measured[0]
    expected = torch.logit(normalize_depth(torch.from_numpy(prior)), eps=1e-3)
    torch.testing.assert_close(weights["dense.depth_offset"].float(), expected, atol=1e-5, rtol=0)
    assert np.ptp(prior) > 0  # a per-pixel map, not one number
