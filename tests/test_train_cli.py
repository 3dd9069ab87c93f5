"""`geosem train` from the command line: config file + overrides, run-folder rules, resume checks."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from geosem_cli.main import app
from model.training import checkpoint as ckpt
from test_data_pipeline import write_synthetic
from test_train_loop import TINY_MODEL, TINY_TRAIN

torch.set_num_threads(1)
runner = CliRunner()


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    data = write_synthetic(root / "d.hdf5", episodes=5)
    config = root / "tiny.json"
    config.write_text(json.dumps({"model": TINY_MODEL, "train": {**TINY_TRAIN, "steps": 4, "ckpt_every": 2}}))
    return root, data, config


def _train(*args):
    result = runner.invoke(app, ["train", *map(str, args), "--no-progress"])
    return result.exit_code, result.output


@pytest.mark.slow
def test_train_resume_and_refusals(setup):
    root, data, config = setup
    out = root / "run"
    code, text = _train(data, "--out", out, "--recipe", "paper", "--config", config, "--seed", 3, "train.lr=5e-4",
                        "ema_decay=0.99")
    assert code == 0, text
    assert "trained geosem (tiny, recipe paper) for 4 steps" in text and "export" in text
    saved = json.loads((out / "config.json").read_text())
    assert saved["train"]["lr"] == 5e-4 and saved["train"]["ema_decay"] == 0.99 and saved["train"]["seed"] == 3
    assert saved["model"]["video_dim"] == TINY_MODEL["video_dim"] and saved["variant"] == "geosem"

    code, text = _train(data, "--out", out, "--config", config)
    assert code == 2 and "already exists; use --resume" in text

    code, text = _train("--out", out, "--resume", "lr=1e-3", "patch_size=1")
    assert code == 2 and "cannot resume with a different config: model.patch_size, train.lr differ" in text

    code, text = _train("--out", out, "--resume", "--variant", "rgb")
    assert code == 2 and "variant 'rgb'" in text

    code, text = _train("--out", out, "--resume", "--steps", 6)
    assert code == 0, text
    assert ckpt.last_step_folder(out).name == "step_0000006"
    steps = [json.loads(x).get("step") for x in (out / "metrics.jsonl").read_text().splitlines()
             if '"split"' not in x and '"wam"' in x]
    assert steps == [1, 2, 3, 4, 5, 6]  # continued, not restarted

    code, text = _train(data, "--out", out, "--recipe", "paper", "--config", config, "--overwrite")
    assert code == 0 and ckpt.last_step_folder(out).name == "step_0000004"
