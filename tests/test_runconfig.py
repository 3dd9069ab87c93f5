"""The run config: presets from the one registry, overrides checked against the dataclass field
types with the value quoted, config.json's layout, and the CLI choices the registry drives."""

from __future__ import annotations

import json
import typing

import pytest
from typer.testing import CliRunner

from geosem_cli import train as train_cli
from geosem_cli.main import app
from model.network.config import GRAD_SURGERIES, PRESETS, VARIANTS, make_config
from model.training.overrides import ConfigError, parse_overrides
from model.training.runconfig import RunConfig, TrainConfig, resolve_for_resume, resolve_run_config

DATA = ["/nonexistent/demos.hdf5"]  # resolving a config reads no dataset (add_layout does)


def resolve(overrides=None, file_config=None, variant="geosem", preset="tiny"):
    return resolve_run_config(DATA, variant, preset, file_config, overrides)


@pytest.mark.parametrize("item, message", [
    ("lr=abc", "lr='abc' must be a number"),
    ("lr=", "lr='' must be a number"),
    ("steps=abc", "steps='abc' must be an integer"),
    ("steps=2.5", "steps=2.5 must be an integer"),
    ("steps=true", "steps=True must be an integer"),
    ("depth=[1,2]", "depth=[1, 2] must be an integer"),
    ("image_size=big", "image_size='big' must be an integer or a list of 2 integers"),
    ("image_size=[64,64,3]", "image_size=[64, 64, 3] must be an integer or a list of 2 integers"),
    ("betas=[0.9]", "betas=[0.9] must be a list of 2 numbers"),
    ("autoencoder.latent_channels=many", "autoencoder.latent_channels='many' must be an integer"),
    ("autoencoder.widths=[8,x]", "autoencoder.widths='[8,x]' must be a list of integers"),
    ("flow.bell_weight=1", "flow.bell_weight=1 must be true or false"),
    ("device=0", "device=0 must be a string"),
    ("loss=rgb", "loss='rgb' must be a section of LossWeights fields"),
    ("dense={\"features\":\"wide\"}", "dense.features='wide' must be an integer"),
])
def test_a_bad_override_is_refused_quoting_its_value(item, message):
    with pytest.raises(ConfigError) as e:
        resolve(parse_overrides([item]))
    assert message in str(e.value)


def test_unknown_keys_name_where_they_were_looked_for():
    with pytest.raises(ConfigError, match="unknown config key 'learning_rate': expected a TrainConfig or ModelConfig"):
        resolve({"learning_rate": 1})
    with pytest.raises(ConfigError, match="unknown config key 'autoencoder.depth': model.autoencoder has no field 'depth'"):
        resolve({"autoencoder.depth": 1})
    with pytest.raises(ConfigError, match="config key train.lr.x goes inside a value that is not a section"):
        resolve({"lr.x": 1})
    with pytest.raises(ConfigError, match="train.lr='fast' must be a number"):
        resolve(file_config={"train": {"lr": "fast"}})


def test_good_overrides_land_on_the_dataclasses_and_ranges_are_still_checked():
    cfg = resolve(parse_overrides(["lr=3e-4", "depth=6", "autoencoder.latent_channels=16", "image_size=[64,64]",
                                   "aux_size=[32,64]", "train.seed=4"]))
    assert cfg.train.lr == 3e-4 and cfg.train.seed == 4
    assert cfg.model.depth == 6 and cfg.model.autoencoder.latent_channels == 16
    assert cfg.model.image_size == (64, 64) and cfg.model.aux_size == (32, 64)
    assert resolve({"image_size": 64}).model.image_size == (64, 64)  # a square size
    with pytest.raises(ConfigError, match=r"batch_size \(0\) must be >= 1"):
        resolve({"batch_size": 0})
    # a file's sections merge field by field; the overrides come last
    cfg = resolve({"autoencoder.widths": [8, 8, 8]}, {"model": {"autoencoder": {"latent_channels": 4}},
                                                      "train": {"lr": 1e-3}, "layout": {"ignored": 1}})
    assert cfg.model.autoencoder.latent_channels == 4 and cfg.model.autoencoder.widths == (8, 8, 8)
    assert cfg.model.autoencoder.downsample == 8 and cfg.train.lr == 1e-3 and cfg.layout is None


def test_a_section_given_as_a_dict_is_copied_so_later_keys_never_edit_the_callers_dict():
    dense = {"features": 8}
    cfg = resolve({"dense": dense, "dense.depth_prior_offset": True})
    assert cfg.model.dense.features == 8 and cfg.model.dense.depth_prior_offset
    assert dense == {"features": 8}  # a second run given the same dict must not inherit the offset
    assert not resolve({"dense": dense}).model.dense.depth_prior_offset


def test_config_json_layout_round_trips():
    cfg = resolve({"lr": 3e-4})
    d = cfg.to_dict()
    assert list(d) == ["variant", "preset", "data", "model", "train"]
    assert d["model"] == make_config("tiny", "geosem").to_dict() and d["train"]["lr"] == 3e-4
    back = RunConfig.from_dict(json.loads(json.dumps(d)))
    assert back == cfg and json.dumps(back.to_dict()) == json.dumps(json.loads(json.dumps(d)))
    with pytest.raises(ConfigError, match=r"train config has unknown fields \['warmup'\]"):
        RunConfig.from_dict({**d, "train": {**d["train"], "warmup": 1}})


def test_resume_refuses_changes_naming_the_keys(tmp_path):
    saved = {**resolve().to_dict(), "layout": {"cameras": ["third", "wrist"], "resolution": [48, 48],
                                               "action_dim": 10, "state_dim": 17, "control_hz": 10.0,
                                               "schema_version": 1, "episodes": 4}}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    cfg = resolve_for_resume(tmp_path, overrides={"steps": 9000, "log_every": 5})
    assert cfg.train.steps == 9000 and cfg.to_dict()["layout"] == saved["layout"]
    with pytest.raises(ConfigError, match="cannot resume with a different config: model.patch_size, train.lr differ"):
        resolve_for_resume(tmp_path, overrides={"lr": 1e-3, "patch_size": 1})
    with pytest.raises(ConfigError, match="lr='x' must be a number"):
        resolve_for_resume(tmp_path, overrides={"lr": "x"})


def test_resume_reads_a_config_written_before_a_field_existed(tmp_path):
    saved = {**resolve().to_dict(), "layout": {"cameras": ["third", "wrist"], "resolution": [48, 48],
                                               "action_dim": 10, "state_dim": 17, "control_hz": 10.0,
                                               "schema_version": 1, "episodes": 4}}
    del saved["train"]["amp"], saved["train"]["compile"]  # fields added after the run started
    (tmp_path / "config.json").write_text(json.dumps(saved))
    cfg = resolve_for_resume(tmp_path, overrides={"steps": 9000})
    assert cfg.train.steps == 9000 and cfg.train.amp == "none" and cfg.train.compile is False
    with pytest.raises(ConfigError, match="cannot resume with a different config: train.amp differ"):
        resolve_for_resume(tmp_path, overrides={"amp": "bf16"})


def test_the_gradient_conflict_options_are_checked_and_only_the_measurement_may_change_on_resume(tmp_path):
    cfg = resolve()
    assert cfg.train.grad_conflict_every == 0 and cfg.train.grad_surgery == "none"  # both off by default
    cfg = resolve(parse_overrides(["grad_conflict_every=50", "grad_surgery=pcgrad"]))
    assert cfg.train.grad_conflict_every == 50 and cfg.train.grad_surgery == "pcgrad"
    with pytest.raises(ConfigError, match=r"grad_conflict_every \(-1\) must be >= 0"):
        resolve({"grad_conflict_every": -1})
    with pytest.raises(ConfigError, match=r"grad_surgery \('mgda'\) must be one of none, pcgrad"):
        resolve({"grad_surgery": "mgda"})
    with pytest.raises(ConfigError, match="grad_surgery 'pcgrad' needs two or more objectives, but variant plain "
                                          "trains act alone"):
        resolve({"grad_surgery": "pcgrad"}, variant="plain")
    assert resolve({"grad_conflict_every": 5}, variant="plain").train.grad_conflict_every == 5  # a no-op there
    saved = {**resolve().to_dict(), "layout": {"cameras": ["third", "wrist"], "resolution": [48, 48],
                                               "action_dim": 10, "state_dim": 17, "control_hz": 10.0,
                                               "schema_version": 1, "episodes": 4}}
    del saved["train"]["grad_conflict_every"], saved["train"]["grad_surgery"]  # a run from before the options
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert resolve_for_resume(tmp_path, overrides={"grad_conflict_every": 25}).train.grad_conflict_every == 25
    with pytest.raises(ConfigError, match="cannot resume with a different config: train.grad_surgery differ"):
        resolve_for_resume(tmp_path, overrides={"grad_surgery": "pcgrad"})


def test_one_registry_gives_each_preset_its_sizes_and_training_defaults():
    for name, preset in PRESETS.items():
        cfg = resolve(preset=name)
        assert cfg.model == make_config(name, "geosem")
        assert cfg.train == TrainConfig(**preset.train)
    assert resolve(preset="tiny").train.lr == 5e-4 and resolve(preset="small").train.lr == TrainConfig().lr
    with pytest.raises(ConfigError, match="unknown preset 'huge'; expected one of tiny, small, wan2.2-5b"):
        resolve(preset="huge")


def test_cli_choices_and_help_come_from_the_registries():
    assert typing.get_args(train_cli.PresetName) == tuple(PRESETS)
    assert typing.get_args(train_cli.VariantName) == tuple(VARIANTS)
    assert typing.get_args(train_cli.SurgeryName) == GRAD_SURGERIES
    runner = CliRunner()
    text = " ".join(runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"}).output.split())
    assert "<" + "|".join(PRESETS) + ">" in text and "<" + "|".join(VARIANTS) + ">" in text
    r = runner.invoke(app, ["train", "d.hdf5", "--out", "x", "--preset", "huge"])
    flat = " ".join(r.output.replace("│", " ").split())
    assert r.exit_code == 2 and "'huge' is not one of " + ", ".join(repr(p) for p in PRESETS) in flat


def test_the_layout_says_how_images_are_resized_to_the_network():
    from model.training.runconfig import describe_resize

    assert describe_resize((64, 64), (96, 96)) == "upsampled (bilinear) from the data's 64x64 to model.image_size 96x96 per camera"
    assert describe_resize((96, 96), (96, 96)).startswith("none")
