"""train.augment_experts: the experts read augmented frames, their stage-1 latents re-encoded
(model/training/augment.py, "experts")."""

from __future__ import annotations

import pytest
import torch
from fakes import TINY_MODEL, TINY_TRAIN
from test_augment import PATHWAY, mosaic, pathway_config
from test_data_pipeline import write_synthetic

from model.network.wam import GeoSemWAM
from model.training import augment as A
from model.training import train as T
from model.training.augment import AugmentSpec, augment_pixels
from model.training.runconfig import ConfigError, TrainConfig, add_layout, resolve_run_config

torch.set_num_threads(1)

SPEC = AugmentSpec(background=1.0, background_sharp=0.5, stream=True, experts=0.5)


def fake_encode(x):
    """A stand-in stage 1: (N, 3, H, W) -> (N, 2, H/8, W/8), mean-pooled colour."""
    return torch.nn.functional.avg_pool2d(x[:, :2], 8)


def expert_batch(B=16):
    return {"pixels": mosaic(B), "background": torch.ones(B, 16, 32, dtype=torch.bool),
            "latents": torch.randn(B, 3, 2, 2, 4, generator=torch.Generator().manual_seed(1))}


def test_only_action_only_samples_are_replaced_each_by_its_augmented_copy_and_its_encoding():
    batch = expert_batch()
    clean, latents = batch["pixels"].clone(), batch["latents"].clone()
    background = batch["background"]
    pick = A.augment_experts(batch, SPEC, seed=0, step=3, cameras=2, encode=fake_encode, future=2,
                             background=background)
    assert not pick[:2].any() and 0 < int(pick.sum()) < 14  # a share of the 14 after the first two
    rows = pick.nonzero()[:, 0]
    copy = augment_pixels(clean[rows], SPEC, 0, 3, 2, background[rows], None, A.EXPERT_DRAWS)
    assert torch.equal(batch["pixels"][rows], copy) and not torch.equal(copy, clean[rows])
    assert torch.equal(batch["pixels"][~pick], clean[~pick])
    assert torch.equal(batch["latents"][rows, 0], fake_encode(copy))
    assert torch.equal(batch["latents"][~pick], latents[~pick])  # the others' latents, every frame
    assert torch.equal(batch["latents"][:, 1:], latents[:, 1:])  # the future frames stay the clean ones


def test_the_replacement_is_deterministic_in_seed_and_step_and_has_its_own_draws():
    a, b, c = expert_batch(), expert_batch(), expert_batch()
    torch.manual_seed(5)
    A.augment_experts(a, SPEC, 0, 3, 2, fake_encode, 2, a["background"])
    torch.rand(50)  # the global generator moved on
    A.augment_experts(b, SPEC, 0, 3, 2, fake_encode, 2, b["background"])
    A.augment_experts(c, SPEC, 0, 4, 2, fake_encode, 2, c["background"])
    assert torch.equal(a["pixels"], b["pixels"]) and torch.equal(a["latents"], b["latents"])
    assert not torch.equal(a["pixels"], c["pixels"])
    # the stream's copy and the experts' copy are different draws
    stream = augment_pixels(mosaic(16), SPEC, 0, 3, 2, torch.ones(16, 16, 32, dtype=torch.bool))
    picked = (a["pixels"] != mosaic(16)).flatten(1).any(1)
    assert picked.any() and not torch.equal(a["pixels"][picked], stream[picked])


def test_off_the_batch_is_untouched_and_the_options_are_checked():
    batch = expert_batch()
    before = {k: v.clone() for k, v in batch.items()}
    A.augment_batch(batch, AugmentSpec(background=1.0, stream=True), 0, 3, 2, fake_encode, future=2)
    assert torch.equal(batch["latents"], before["latents"]) and torch.equal(batch["pixels"], before["pixels"])
    with pytest.raises(ValueError, match="augment_experts .* needs an augmentation"):
        TrainConfig(augment_experts=0.5)
    with pytest.raises(ValueError, match="augment_experts .* needs augment_stream=true"):
        TrainConfig(augment_background=1.0, augment_experts=0.5)
    with pytest.raises(ValueError, match="augment_experts"):
        TrainConfig(augment_background=1.0, augment_stream=True, augment_experts=1.5)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("data") / "synth.hdf5", episodes=6, length=14)


def test_a_run_needs_action_only_samples(data):
    with pytest.raises(ConfigError, match="future_fraction < 1"):
        pathway_config(data, augment_background=1.0, augment_stream=True, augment_experts=0.5)


def experts_config(data, variant="geosem"):
    overrides = {f"model.{k}": v for k, v in {**TINY_MODEL, **PATHWAY, "loss.future_fraction": 0.5}.items()}
    overrides.update({f"train.{k}": v for k, v in {**TINY_TRAIN, "pathway_lr": 2e-3, "steps": 3, "ae_steps": 2,
                                                    "augment_background": 1.0, "augment_stream": True,
                                                    "augment_experts": 1.0}.items()})
    return add_layout(resolve_run_config([data], variant, "tiny", None, overrides))


def seen_batches(data, tmp_path, monkeypatch, variant):
    """The batches GeoSemWAM.forward reads in three steps of a tiny run with augment_experts on,
    each beside the clean frames the data gave."""
    from model.training.wam_data import WAMData

    seen, clean = [], []
    real, real_batch = GeoSemWAM.forward, WAMData.batch

    def spy(self, batch):
        if self.training:
            seen.append({k: batch[k].detach().clone() for k in ("pixels", "latents")})
        return real(self, batch)

    def spy_batch(self, starts, step=None):
        out = real_batch(self, starts, step)
        if step is not None:
            clean.append(torch.from_numpy(out["pixels"].copy()))
        return out

    monkeypatch.setattr(GeoSemWAM, "forward", spy)
    monkeypatch.setattr(WAMData, "batch", spy_batch)
    T.run(tmp_path / variant, experts_config(data, variant), progress=False)
    monkeypatch.undo()
    return [{**b, "clean": c} for b, c in zip(seen, clean)]


def test_the_experts_read_the_encoding_of_the_frame_they_see_the_same_in_every_variant(data, tmp_path, monkeypatch):
    from model.training.autoencoder_stage import load_autoencoder

    geosem = seen_batches(data, tmp_path, monkeypatch, "geosem")
    plain = seen_batches(data, tmp_path, monkeypatch, "plain")
    assert len(geosem) == len(plain) == 3
    ae = load_autoencoder(tmp_path / "geosem", experts_config(data).model, "cpu")
    for batch, other in zip(geosem, plain):
        assert torch.equal(batch["pixels"], other["pixels"])  # the same frames whatever the variant
        future = len(batch["pixels"]) // 2
        with torch.no_grad():
            z = ae.normalize(ae.encode(batch["pixels"]))
        # every sample's current latent is its frame's: re-encoded after the first half, cached before
        torch.testing.assert_close(batch["latents"][:, 0], z, rtol=1e-4, atol=1e-4)
        assert torch.equal(batch["pixels"][:future], batch["clean"][:future])
        assert (batch["pixels"][future:] != batch["clean"][future:]).flatten(1).any(1).all()  # share 1: all
