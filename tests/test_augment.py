"""Label-free augmentation (model/training/augment.py): deterministic under a seed, the same for
every variant, off by default, and training with it off is bit-identical to before it existed."""

from __future__ import annotations

import json

import pytest
import torch
from fakes import TINY_MODEL, TINY_TRAIN
from test_data_pipeline import write_synthetic

from model.training import augment as A
from model.training import train as T
from model.training.augment import AugmentSpec, augment_pixels, photometric, random_conv
from model.training.runconfig import TrainConfig, add_layout, resolve_run_config

torch.set_num_threads(1)

PATHWAY = {"pixel_widths": [8, 8], "pixel_waypoints": 1.0, "pixel_detach": True, "pixel_waypoint_input": True,
           "pixel_relative": True, "pixel_shift": 1}
# The training loss of the 12 steps below, recorded before the augmentation (and pixel_fuse,
# pixel_backbone) existed: with them off, training must not change.
BEFORE = [6.325984477996826, 5.791201114654541, 5.5189032554626465, 5.528524875640869, 5.940363883972168,
          5.465386390686035, 5.728604793548584, 6.504696369171143, 5.397767066955566, 6.429145812988281,
          5.6253814697265625, 5.997493743896484]


def mosaic(B=4, seed=0):
    return torch.rand(B, 3, 16, 32, generator=torch.Generator().manual_seed(seed))


def test_the_same_seed_and_step_give_the_same_augmentation_whatever_the_global_generator():
    spec, x = AugmentSpec(color=0.4, color_share=0.5, conv=0.5), mosaic()
    torch.manual_seed(1)
    a = augment_pixels(x, spec, seed=3, step=7)
    torch.manual_seed(2)
    torch.rand(100)  # a variant that draws more from the global generator
    b = augment_pixels(x, spec, seed=3, step=7)
    assert torch.equal(a, b)
    assert not torch.equal(a, augment_pixels(x, spec, seed=3, step=8))
    assert not torch.equal(a, augment_pixels(x, spec, seed=4, step=7))
    assert a.shape == x.shape and a.min() >= 0 and a.max() <= 1
    assert torch.equal(x, mosaic())  # the input is untouched


def test_off_by_default_and_the_shares_pick_whole_images():
    x = mosaic(8)
    assert augment_pixels(x, AugmentSpec(), 0, 1) is x and not TrainConfig().augment.active
    out = augment_pixels(x, AugmentSpec(conv=0.5), 0, 1)
    views, orig = (t.reshape(8, 3, 16, 2, 16).permute(0, 3, 1, 2, 4).reshape(16, 3, 16, 16) for t in (out, x))
    changed = [not torch.equal(v, o) for v, o in zip(views, orig)]
    assert 0 < sum(changed) < 16  # per image of each camera: some convolved, the others exact


def test_photometric_keeps_grey_grey_at_zero_saturation_change_and_random_conv_is_a_sigmoid():
    g = torch.Generator().manual_seed(0)
    grey = torch.full((5, 3, 4, 4), 0.5)
    out = photometric(grey, 0.4, g)
    assert torch.allclose(out[:, 0], out[:, 1], atol=1e-5) and torch.allclose(out[:, 1], out[:, 2], atol=1e-5)
    conv = random_conv(mosaic(2)[..., :16], torch.Generator().manual_seed(0))
    assert conv.shape == (2, 3, 16, 16) and 0 < conv.min() and conv.max() < 1


@pytest.mark.parametrize("field,value", [("augment_color", 1.0), ("augment_color", -0.1),
                                         ("augment_conv", 1.5), ("augment_color_share", float("nan"))])
def test_out_of_range_strengths_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("data") / "synth.hdf5", episodes=6, length=14)


def pathway_config(data, variant="geosem", **train):
    overrides = {f"model.{k}": v for k, v in {**TINY_MODEL, **PATHWAY}.items()}
    overrides.update({f"train.{k}": v for k, v in {**TINY_TRAIN, "pathway_lr": 2e-3, **train}.items()})
    return add_layout(resolve_run_config([data], variant, "tiny", None, overrides))


def wam_losses(run_dir):
    recs = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if r.get("stage") == "wam" and r.get("split") is None]


def test_with_the_new_options_off_training_is_unchanged(data, tmp_path):
    T.run(tmp_path / "run", pathway_config(data), progress=False)
    assert wam_losses(tmp_path / "run") == pytest.approx(BEFORE, rel=1e-6, abs=0)


def test_every_variant_sees_the_same_augmented_pixels(data, tmp_path, monkeypatch):
    seen: dict[str, list] = {}
    real = A.augment_pixels

    def spy(pixels, spec, seed, step, cameras, background=None, objects=None):
        out = real(pixels, spec, seed, step, cameras, background, objects)
        seen.setdefault(variant, []).append(out.clone())
        return out

    monkeypatch.setattr(A, "augment_pixels", spy)
    for variant in ("geosem", "plain"):
        cfg = pathway_config(data, variant, steps=3, ae_steps=2, augment_color=0.4, augment_conv=0.5,
                             augment_background=0.5, augment_background_camouflage=0.5)
        T.run(tmp_path / variant, cfg, progress=False)
    assert len(seen["geosem"]) == len(seen["plain"]) == 3
    assert all(torch.equal(a, b) for a, b in zip(seen["geosem"], seen["plain"]))


def test_the_background_augmentation_replaces_only_the_masked_pixels_of_the_chosen_images():
    x = mosaic(6)
    background = torch.zeros(6, 16, 32, dtype=torch.bool)
    background[:, :8] = True  # the top half of every camera is "background"
    out = augment_pixels(x, AugmentSpec(background=1.0), 0, 1, 2, background)
    assert torch.equal(out[:, :, 8:], x[:, :, 8:])  # the rest untouched
    assert (out[:, :, :8] != x[:, :, :8]).flatten(1).any(1).all()
    some = augment_pixels(x, AugmentSpec(background=0.5), 0, 1, 2, background)
    changed = (some != x).flatten(1).any(1)
    assert torch.equal(some[~changed], x[~changed])
    with pytest.raises(ValueError, match="background masks"):
        augment_pixels(x, AugmentSpec(background=0.5), 0, 1, 2)


def test_background_masks_are_the_scene_classes_of_the_recorded_segmentation(tiny_dataset):
    from geosem_common import schema
    from model.training import data as D

    store = D.load_frames([tiny_dataset], load_background=True, load_objects=True)
    assert store.background.shape == store.rgb.shape[:3] and store.background.dtype == bool
    assert store.background.any() and not (store.background & store.objects).any()
    assert set(schema.BACKGROUND_CLASSES) == {"background", "table", "mat"}


def test_with_the_stream_the_batch_keeps_its_clean_pixels_beside_the_augmented_copy():
    x = mosaic(4)
    background = torch.ones(4, 16, 32, dtype=torch.bool)
    spec = AugmentSpec(background=1.0, stream=True)
    batch = {"pixels": x, "background": background}
    A.augment_batch(batch, spec, seed=0, step=5, cameras=2)
    assert batch["pixels"] is x and "background" not in batch
    assert torch.equal(batch["pixels_aug"], augment_pixels(x, spec, 0, 5, 2, background))
    replaced = {"pixels": x, "background": background}
    A.augment_batch(replaced, AugmentSpec(background=1.0), seed=0, step=5, cameras=2)
    assert torch.equal(replaced["pixels"], batch["pixels_aug"]) and "pixels_aug" not in replaced


def test_the_streams_waypoint_loss_is_the_mean_of_the_clean_and_the_augmented_frames():
    from model.network.wam import GeoSemWAM
    from test_model_wam import make_batch, randomize
    from test_pixel_pathway import config, inputs

    torch.manual_seed(0)
    cfg = config(**{**PATHWAY, "pixel_shift": 0})  # no random shift: the pathway is deterministic
    model = randomize(GeoSemWAM(cfg), scale=0.05)
    batch = {**make_batch(cfg, B=2), "pixels": inputs(cfg)["pixels"],
             "waypoints": torch.rand(2, 6) * 2 - 1, "waypoints_ahead": torch.ones(2, 2, dtype=torch.bool)}
    aug = {**batch, "pixels_aug": 1.0 - batch["pixels"]}

    def way_loss(pixels):
        vec = model.instruction_vector(batch["text"], batch["text_mask"])
        pred = model.pixel_encoder.encode(pixels, instruction=vec, state=batch["state"])[2]
        return model.waypoints().prediction_loss(pred, batch["waypoints"], batch["waypoints_ahead"])

    torch.testing.assert_close(model(batch)["way"], way_loss(batch["pixels"]))
    torch.testing.assert_close(model(aug)["way"], 0.5 * (way_loss(batch["pixels"]) + way_loss(aug["pixels_aug"])))


def test_sharp_textures_are_two_full_colours_and_off_they_draw_as_before():
    from model.training.augment import generator, random_textures
    plain = random_textures(6, 16, 16, generator(0, 1), 8)
    assert torch.equal(plain, random_textures(6, 16, 16, generator(0, 1), 8, sharp=0.0))
    sharp = random_textures(6, 16, 16, generator(0, 1), 8, sharp=1.0)
    for t in sharp:  # every pixel is one of the texture's two colours
        colours = torch.unique(t.flatten(1).T, dim=0)
        assert len(colours) <= 2
    some = random_textures(40, 16, 16, generator(0, 2), 8, sharp=0.5)
    kinds = [len(torch.unique(t.flatten(1).T, dim=0)) <= 2 for t in some]
    assert 0 < sum(kinds) < len(kinds)  # a share of them
    with pytest.raises(ValueError, match="augment_background_sharp"):
        AugmentSpec(background=1.0, background_sharp=1.5)
    assert TrainConfig(augment_background=1.0, augment_background_sharp=0.5).augment.background_sharp == 0.5


def test_flat_textures_are_one_uniform_colour_and_off_they_draw_as_before():
    from model.training.augment import generator, random_textures
    plain = random_textures(6, 16, 16, generator(0, 1), 8)
    assert torch.equal(plain, random_textures(6, 16, 16, generator(0, 1), 8, flat=0.0))
    for t in random_textures(6, 16, 16, generator(0, 1), 8, sharp=0.5, flat=1.0):  # every pixel one colour
        assert len(torch.unique(t.flatten(1).T, dim=0)) == 1
    some = random_textures(40, 16, 16, generator(0, 2), 8, flat=0.5)
    kinds = [len(torch.unique(t.flatten(1).T, dim=0)) == 1 for t in some]
    assert 0 < sum(kinds) < len(kinds)  # a share of them
    colours = torch.stack([t[:, 0, 0] for t, k in zip(some, kinds) if k])
    assert colours.std(0).min() > 0.1  # of colours drawn anew, not one colour
    with pytest.raises(ValueError, match="augment_background_flat"):
        AugmentSpec(background=1.0, background_flat=-0.1)
    assert TrainConfig(augment_background=1.0, augment_background_flat=0.25).augment.background_flat == 0.25


def test_camouflage_gives_the_background_an_object_pixels_colour_and_off_draws_as_before():
    from model.training.augment import camouflage_colors, generator, random_textures
    x = torch.rand(4, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    objects = torch.zeros(4, 1, 8, 8, dtype=torch.bool)
    objects[0, 0, 2:4, 3:5] = True  # four object pixels in image 0, one in image 1, none in 2 and 3
    objects[1, 0, 6, 1] = True
    first = camouflage_colors(x, objects, 1.0, generator(0, 3))
    candidates = x[0, :, 2:4, 3:5].reshape(3, -1).T  # (4, 3)
    assert (first[0] - candidates).abs().max(1).values.min() <= 0.08 + 1e-6  # one of its object pixels, jittered
    assert (first[1] - x[1, :, 6, 1]).abs().max() <= 0.08 + 1e-6
    assert torch.isnan(first[2:]).all()  # no object pixel: the texture draws both colours
    assert torch.isnan(camouflage_colors(x, objects, 0.0, generator(0, 3))).all()  # a share of none
    textures = random_textures(4, 8, 8, generator(0, 4), 4, first=first)
    assert torch.equal(textures[2:], random_textures(4, 8, 8, generator(0, 4), 4)[2:])
    given = torch.tensor([0.2, 0.4, 0.6]).expand(20, 3)
    two = 0
    for t in random_textures(20, 16, 16, generator(0, 4), 8, sharp=1.0, first=given):
        colours = torch.unique(t.flatten(1).T, dim=0)  # two colours (one where a single cell fell one side)
        two += len(colours) == 2
        assert len(colours) == 1 or (len(colours) == 2 and (colours - given[0]).abs().max(1).values.min() < 1e-6)
    assert two > 10
    back = torch.ones(4, 8, 16, dtype=torch.bool)
    mosaic_objects = torch.zeros(4, 8, 16, dtype=torch.bool)
    spec = AugmentSpec(background=1.0, background_camouflage=0.5)
    m = torch.rand(4, 3, 8, 16, generator=torch.Generator().manual_seed(1))
    a = augment_pixels(m, spec, 0, 5, 2, back, mosaic_objects)
    assert torch.equal(a, augment_pixels(m, spec, 0, 5, 2, back, mosaic_objects))  # deterministic
    with pytest.raises(ValueError, match="object masks"):
        augment_pixels(m, spec, 0, 5, 2, back)
    with pytest.raises(ValueError, match="augment_background_camouflage"):
        AugmentSpec(background=1.0, background_camouflage=-0.1)
    assert TrainConfig(augment_background=1.0, augment_background_camouflage=0.5).augment.background_camouflage == 0.5
