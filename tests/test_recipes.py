"""Named recipes (model/training/recipes.py): what `geosem train` resolves with no recipe, with
`--recipe paper` and with `--recipe pathway`, the layers on top of a recipe, the refusals, and
the recipe a run keeps through a resume.

The CLI runs here stop after resolving: `model.training.train.run` is replaced by one that only
writes RUN_DIR/config.json as the real one does first, so every test reads the config a real
run would have trained with, in a fraction of a second."""

from __future__ import annotations

import json
import typing
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fakes import write_dataset
from geosem_cli import train as train_cli
from geosem_cli.main import app
from model.network.config import PRESETS, VARIANTS
from model.training import train as T
from model.training.overrides import ConfigError, leaves, parse_overrides
from model.training.recipes import DEFAULT_RECIPE, RECIPES
from model.training.runconfig import qualify_key, resolve_for_resume, resolve_run_config

runner = CliRunner()
FROZEN = Path(__file__).parent / "data" / "paper_config.json"  # `geosem train`'s config before recipes
# The options removed since that config was written, at the value every run then had.
REMOVED = {"model.pixel_tokens": "keypoints", "model.pixel_input": "context", "model.pixel_jitter": 0.0,
           "train.pathway_clip": 0.0}
# The options added since, at the default that trains as before they existed (tests/test_augment.py).
ADDED = {"model.pixel_backbone": "conv", "model.pixel_fuse": "none", "train.augment_color": 0.0,
         "train.augment_color_share": 1.0, "train.augment_conv": 0.0,
         "train.augment_background": 0.0, "train.augment_background_cells": 16, "train.augment_stream": False,
         "train.augment_background_sharp": 0.0, "train.augment_background_camouflage": 0.0,
         "train.augment_background_flat": 0.0,
         "model.pixel_waypoint_rays": False, "model.pixel_fuse_grad": 1.0,
         "model.dense.depth_prior_offset": False, "model.pixel_seg": 0.0, "model.pixel_seg_gate": False,
         "model.state_height": "absolute", "model.suite": "geosem",
         "model.pixel_waypoint_rot": False, "train.augment_recolor": 0.0, "model.pixel_film_phases": 0,
         "model.pixel_waypoint_yaw": False, "model.pixel_depth": False, "train.augment_experts": 0.0}
# scripts/demo.sh's training command before the recipe named it (its --seed and --out apart).
DEMO_ARGS = ["--steps", "3200", "--batch-size", "64", "image_size=[64,64]", "aux_size=[32,64]",
             "pixel_widths=[32,64,64]", "pixel_shift=2", "pixel_waypoints=1", "pixel_detach=true",
             "pixel_waypoint_input=true", "pixel_relative=true", "loss.future_fraction=0.25", "train.pathway_lr=2e-3"]


def _resolved_only(out, config, resume=False, progress=True, time_limit_s=None):
    """T.run up to its first write: the run's config.json; no training."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    return T.TrainSummary(out, 0, None, {}, {}, 0.0, 0.0, None, None, [], config)


@pytest.fixture()
def data(tmp_path):
    return write_dataset(tmp_path / "d.hdf5")


@pytest.fixture()
def cli(monkeypatch, tmp_path, data):
    """cli(*args, out=NAME, dataset=True) -> (exit code, output, the run's config.json or None)."""
    monkeypatch.setattr(T, "run", _resolved_only)

    def invoke(*args, out="run", dataset=True):
        run_dir = tmp_path / out
        result = runner.invoke(app, ["train", *([str(data)] if dataset else []), "--out", str(run_dir),
                                     "--no-progress", *map(str, args)])
        saved = json.loads((run_dir / "config.json").read_text()) if result.exit_code == 0 else None
        return result.exit_code, result.output, saved

    return invoke


def _get(config: dict, dotted: str):
    for name in dotted.split("."):
        config = config[name]
    return config


def _as_json(value):
    return json.loads(json.dumps(value))


def test_geosem_train_without_a_recipe_trains_the_default_recipe_pathway(cli):
    code, text, saved = cli()
    assert code == 0, text
    assert DEFAULT_RECIPE == "pathway" and saved["recipe"] == "pathway"
    for key, value in RECIPES["pathway"].overrides.items():
        assert _get(saved, key) == _as_json(value), key
    assert saved["variant"] == "geosem" and saved["preset"] == "tiny"  # the variant is not the recipe's
    assert saved["train"]["lr"] == PRESETS["tiny"].train["lr"]  # the preset's defaults under the recipe
    assert "trained geosem (tiny, recipe pathway)" in text  # the summary line names it


def test_the_paper_recipe_is_the_config_without_overrides_key_for_key(cli, data):
    code, text, saved = cli("--recipe", "paper")
    assert code == 0, text
    assert saved["recipe"] == "paper"
    frozen = dict(leaves(json.loads(FROZEN.read_text())))
    assert {k: frozen[k] for k in REMOVED} == REMOVED
    got = dict(leaves({k: saved[k] for k in ("variant", "preset", "model", "train")}))
    assert {k: got.pop(k) for k in ADDED} == ADDED
    assert got == {k: v for k, v in frozen.items() if k not in REMOVED}
    # the library without a recipe layer: the same config, which records no recipe
    plain = _as_json(resolve_run_config([data], "geosem", "tiny").to_dict())
    assert "recipe" not in plain
    assert plain == {k: v for k, v in saved.items() if k not in ("recipe", "layout")}


def test_the_pathway_recipe_is_the_demos_explicit_overrides_key_for_key(cli):
    _, _, by_name = cli("--recipe", "pathway", out="named")
    code, text, explicit = cli("--recipe", "paper", *DEMO_ARGS, out="explicit")
    assert code == 0, text
    assert by_name.pop("recipe") == "pathway" and explicit.pop("recipe") == "paper"
    assert dict(leaves(by_name)) == dict(leaves(explicit))
    # and the registry holds those overrides and no other
    flags = {"train.steps": 3200, "train.batch_size": 64}
    pairs = parse_overrides([a for a in DEMO_ARGS if "=" in a])
    demo = {**flags, **{".".join(qualify_key(k)): v for k, v in pairs.items()}}
    assert _as_json(RECIPES["pathway"].overrides) == demo


def test_an_unknown_recipe_is_refused_in_one_sentence_that_lists_the_names(cli, data):
    code, text, _ = cli("--recipe", "fast")
    lines = [line for line in text.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ")
    assert "'fast' is not one of " + ", ".join(repr(n) for n in RECIPES) in lines[0]
    with pytest.raises(ConfigError, match=r"^unknown recipe 'fast'; expected one of pathway, rays, robust, robust-seg, robust-imagenet, robust-height, robust-sharp, grounded, grounded-sharp, grounded-rgbd, paper$"):
        resolve_run_config([data], "geosem", "tiny", recipe="fast")


def test_cli_choices_and_help_come_from_the_registry():
    assert typing.get_args(train_cli.RecipeName) == tuple(RECIPES)
    text = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "300"}).output
    flat = " ".join(text.replace("│", " ").split())
    assert "<" + "|".join(RECIPES) + ">" in flat
    assert all(f"{name}, {r.summary}" in flat for name, r in RECIPES.items())


def test_the_config_file_then_the_overrides_and_flags_apply_on_top_of_a_recipe(cli, tmp_path):
    file = tmp_path / "part.json"
    file.write_text(json.dumps({"model": {"pixel_shift": 1}, "train": {"batch_size": 16, "lr": 1e-3}}))
    code, text, saved = cli("--recipe", "pathway", "--config", file, "--steps", 7, "lr=2e-4", "pixel_keypoints=8")
    assert code == 0, text
    assert saved["train"]["steps"] == 7  # a flag over the recipe's 3200
    assert saved["model"]["pixel_shift"] == 1 and saved["train"]["batch_size"] == 16  # the file over the recipe
    assert saved["train"]["lr"] == 2e-4  # an override over the file
    assert saved["model"]["pixel_keypoints"] == 8
    assert saved["recipe"] == "pathway" and saved["model"]["pixel_widths"] == [32, 64, 64]  # the rest holds


def test_a_resume_keeps_the_runs_recipe_and_refuses_another(cli):
    cli("--recipe", "pathway", "--steps", 5)
    code, text, saved = cli("--resume", "--steps", 9, dataset=False)
    assert code == 0, text
    assert saved["recipe"] == "pathway" and saved["train"]["steps"] == 9
    assert saved["model"]["pixel_relative"] is True and saved["train"]["batch_size"] == 64
    assert "recipe pathway" in text
    code, text, _ = cli("--resume", "--recipe", "paper", dataset=False)
    assert code == 2 and "--resume with recipe 'paper', but the run was trained with recipe 'pathway'" in text
    code, text, saved = cli("--resume", "--recipe", "pathway", dataset=False)  # naming the run's own is fine
    assert code == 0 and saved["recipe"] == "pathway" and saved["train"]["steps"] == 9


def test_a_config_written_before_recipes_loads_as_no_recipe_and_resumes_as_it_was(tmp_path, data):
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    old = {**json.loads(FROZEN.read_text()), "data": [str(data.resolve())]}  # no recipe key, removed options in it
    (run_dir / "config.json").write_text(json.dumps(old))
    cfg = resolve_for_resume(run_dir, overrides={"train.steps": 4000})
    assert cfg.recipe is None and "recipe" not in cfg.to_dict() and cfg.train.steps == 4000
    assert dict(leaves(_as_json(cfg.to_dict()))) == {**{k: v for k, v in leaves(old) if k not in REMOVED}, **ADDED,
                                                     "train.steps": 4000}
    with pytest.raises(ConfigError, match="^--resume with recipe 'pathway', but the run was trained with no recipe$"):
        resolve_for_resume(run_dir, recipe="pathway")


def test_the_library_call_defaults_to_the_clis_recipe(monkeypatch, tmp_path, data):
    monkeypatch.setattr(T, "run", _resolved_only)
    default = T.train(tmp_path / "api", [data]).config
    assert default.recipe == DEFAULT_RECIPE and default.model.pixel_widths == (32, 64, 64)
    paper = T.train(tmp_path / "paper", [data], recipe="paper").config
    assert paper.recipe == "paper" and paper.model.pixel_widths == () and paper.train.steps == 2000


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_recipe_resolves_for_every_variant(recipe, data):
    for variant in VARIANTS:
        cfg = resolve_run_config([data], variant, "tiny", recipe=recipe)
        assert cfg.recipe == recipe and cfg.variant == variant
        assert RECIPES[recipe].name == recipe and RECIPES[recipe].summary


def test_rays_and_robust_are_the_pathway_recipe_with_their_levers():
    pathway = RECIPES["pathway"].overrides
    assert RECIPES["rays"].overrides == {**pathway, "model.pixel_waypoint_rays": True}
    robust = RECIPES["robust"].overrides
    assert {k: v for k, v in robust.items() if k in pathway} == pathway
    assert robust["model.pixel_waypoint_rays"] and robust["train.augment_stream"] and robust["train.augment_background"] > 0
    seg = RECIPES["robust-seg"].overrides
    assert {k: v for k, v in seg.items() if k in robust and k != "model.pixel_widths"} == {
        k: v for k, v in robust.items() if k != "model.pixel_widths"}
    assert seg["model.pixel_seg"] > 0 and seg["model.dense.depth_prior_offset"]
    imagenet = RECIPES["robust-imagenet"].overrides
    assert imagenet == {**seg, "model.pixel_backbone": "efficientnet-lite0", "train.steps": 2600}
    assert RECIPES["robust-height"].overrides == {**imagenet, "model.state_height": "waypoint"}
    assert RECIPES["robust-sharp"].overrides == {**RECIPES["robust-height"].overrides, "train.augment_background_sharp": 0.5}


def test_grounded_sharp_is_robust_sharp_with_the_instruction_levers_on_the_clauses():
    assert RECIPES["grounded-sharp"].overrides == {**RECIPES["robust-sharp"].overrides, "model.pixel_film": True,
                                                   "model.pixel_film_phases": 3, "model.pixel_waypoint_rot": True,
                                                   "train.augment_recolor": 1.0}


def test_grounded_rgbd_is_grounded_sharp_reading_the_cameras_depth():
    assert RECIPES["grounded-rgbd"].overrides == {**RECIPES["grounded-sharp"].overrides, "model.pixel_depth": True}


def test_grounded_is_the_pathway_recipe_with_the_instruction_levers_and_the_tilt():
    assert RECIPES["grounded"].overrides == {**RECIPES["pathway"].overrides, "model.pixel_film": True,
                                             "model.pixel_waypoint_rot": True, "train.augment_recolor": 1.0,
                                             "train.augment_stream": True}
