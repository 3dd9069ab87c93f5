"""The pixel pathway (ModelConfig.pixel_widths): keypoints where the image has them, one token
per camera, the cached path equal to the joint pass, required when on, and carried from training
to the deployed policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fakes import TINY_MODEL, tiny_config
from model.training import train as T
from model.network.config import ModelConfig, make_config
from model.training.distributed import Dist
from model.policy.policy import WAMPolicy
from model.training.runconfig import RunConfig
from model.network.pixel_encoder import SpatialSoftmax, random_shift
from model.network.wam import GeoSemWAM
from model.training.wam_data import prepare_data, to_torch

torch.set_num_threads(1)

WIDTHS = (8, 8)  # 32 px camera -> 8 x 8 keypoint maps


def config(**kw):
    base = {k: v for k, v in TINY_MODEL.items() if k != "autoencoder"}
    return make_config("tiny", "geosem", autoencoder=dict(TINY_MODEL["autoencoder"]), **{**base, **kw})


def inputs(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    C, (h, w) = cfg.autoencoder.latent_channels, cfg.latent_size
    H, W = cfg.mosaic_size
    return {
        "latent0": torch.randn(B, C, h, w, generator=g),
        "state": torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,
        "text": torch.randn(B, 3, cfg.text_dim, generator=g),
        "text_mask": torch.ones(B, 3, dtype=torch.bool),
        "noise": torch.randn(B, cfg.chunk_size, cfg.action_dim, generator=g),
        "pixels": torch.rand(B, 3, H, W, generator=g),
    }


def predict(model, x, pixels):
    return model.predict_actions(x["latent0"], x["state"], x["text"], x["text_mask"], noise=x["noise"], pixels=pixels)


def test_the_spatial_softmax_finds_a_peak_where_it_is():
    maps = torch.full((1, 2, 9, 17), -30.0)
    maps[0, 0, 0, 16] = 30.0  # top right
    maps[0, 1, 4, 8] = 30.0  # centre
    xy = SpatialSoftmax()(maps)  # (1, 2, 2) as (x, y)
    torch.testing.assert_close(xy, torch.tensor([[[1.0, -1.0], [0.0, 0.0]]]), atol=1e-5, rtol=0)


def test_each_camera_gives_its_own_token_and_the_actions_follow_the_pixels():
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS))
    for p in model.parameters():  # past the zero-initialised gates and heads
        p.data.add_(torch.randn_like(p) * 0.05)
    x = inputs(model.config)
    W = model.config.image_size[1]
    changed = x["pixels"].clone()
    changed[:, :, :, W:] = torch.rand_like(changed[:, :, :, W:])  # the second camera's half of the mosaic
    a, b = model.pixel_encoder(x["pixels"]), model.pixel_encoder(changed)  # (B, 2, Dt)
    assert a.shape == (2, 2, model.config.text_dim)
    assert torch.equal(a[:, 0], b[:, 0]) and (a[:, 1] - b[:, 1]).abs().amax(-1).min() > 0
    assert not torch.allclose(predict(model, x, x["pixels"]), predict(model, x, changed))


@pytest.mark.parametrize("fuse", ["none", "add", "replace"])
def test_the_cached_path_equals_the_joint_pass_with_pixels(fuse):
    """prefill's cache (the context K/V with the observation's tokens, and with pixel_fuse the
    pathway's current-frame tokens) gives the joint pass's action velocity."""
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_fuse=fuse)).double()
    for p in model.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    x = {k: (v.double() if v.is_floating_point() else v) for k, v in inputs(model.config).items()}
    s = torch.full((2,), 0.4, dtype=torch.float64)
    cache, _ = model.prefill(x["latent0"], x["state"], x["text"], x["text_mask"], pixels=x["pixels"])
    cached = model.action_velocity(x["noise"], s, cache)
    video = x["latent0"][:, None]
    _, xa, emb, _, _ = model._joint(video, None, x["noise"], s, x["state"], x["text"], x["text_mask"],
                                    pixels=x["pixels"])
    torch.testing.assert_close(cached, model.action_head(xa, emb), atol=1e-10, rtol=0)


def test_random_shift_moves_whole_images_by_at_most_pad_and_only_in_training():
    torch.manual_seed(0)
    x = torch.rand(64, 3, 12, 12)
    y = random_shift(x, 2)
    inner = x[:, :, 2:-2, 2:-2]
    seen = set()
    for i in range(len(x)):  # the interior of each image reappears whole at one offset in [-2, 2]
        hits = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
                if torch.equal(y[i, :, 2 - dy:10 - dy, 2 - dx:10 - dx], inner[i])]
        assert len(hits) == 1
        seen.add(hits[0])
    assert len(seen) > 10  # the offsets differ between samples
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_shift=2))
    pixels = inputs(model.config)["pixels"]
    model.eval()
    assert torch.equal(model.pixel_encoder(pixels), model.pixel_encoder(pixels))
    model.train()
    assert not torch.equal(model.pixel_encoder(pixels), model.pixel_encoder(pixels))


def test_pixel_shift_is_checked():
    with pytest.raises(ValueError, match="pixel_shift"):
        config(pixel_widths=WIDTHS, pixel_shift=-1)


REMOVED = {"pixel_tokens": "grid", "pixel_input": "token", "pixel_jitter": 0.5}


@pytest.mark.parametrize("key", sorted(REMOVED))
def test_a_saved_config_may_hold_a_removed_option_at_its_kept_value_only(key):
    """Options measured and not kept are no fields any more: an override of one is an unknown
    field, a saved config that holds one at the value every run had loads (it means nothing
    else), and one that holds another value is refused in one sentence."""
    saved = config(pixel_widths=WIDTHS).to_dict()
    kept = {"pixel_tokens": "keypoints", "pixel_input": "context", "pixel_jitter": 0.0}[key]
    assert ModelConfig.from_dict({**saved, key: kept}) == ModelConfig.from_dict(saved)
    with pytest.raises(ValueError, match=rf"sets model\.{key}={REMOVED[key]!r}, an option this version does not have"):
        ModelConfig.from_dict({**saved, key: REMOVED[key]})
    with pytest.raises(ValueError, match="unknown model config fields"):
        config(pixel_widths=WIDTHS, **{key: kept})


def test_a_model_with_the_pathway_refuses_to_run_without_pixels():
    model = GeoSemWAM(config(pixel_widths=WIDTHS))
    x = inputs(model.config)
    with pytest.raises(ValueError, match="pixel pathway"):
        predict(model, x, None)


def test_pixel_widths_must_fit_the_image():
    with pytest.raises(ValueError, match="pixel_widths"):
        config(pixel_widths=(8,) * 6)  # 2^6 > 32 px


def trained_frame(dataset, run_dir, **model):
    """Train a tiny run with these model options for 4 steps; its policy, one recorded observation
    (frame 5 of demo_1) and the training batch of that frame."""
    cfg = tiny_config(dataset, steps=4, ckpt_every=4, ae_steps=4)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), **model})
    T.run(run_dir, cfg, progress=False)
    policy = WAMPolicy(run_dir, steps=2, seed=0)
    saved = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    data, _, _ = prepare_data(saved, [dataset], run_dir, Dist(), stats=None, ae=policy.autoencoder,
                              progress=False, reuse_stats=True)
    import h5py

    with h5py.File(dataset) as f:
        g = f["data"]["demo_1"]
        obs = {k: g["obs"][k][5] for k in g["obs"]}
        obs["instruction"] = str(g.attrs["instruction"])
    frame = int(data.store.episode_start[1]) + 5
    return policy, obs, to_torch(data.batch(np.array([frame])), "cpu")


def test_training_reaches_the_pathway_and_the_policy_feeds_it_the_training_pixels(tiny_dataset, tmp_path):
    policy, obs, batch = trained_frame(tiny_dataset, tmp_path / "run", pixel_widths=WIDTHS)
    live = policy.encode_observation(obs)["pixels"]
    # the training mosaic is kept as uint8: rounding is the only difference
    np.testing.assert_allclose(live.numpy(), batch["pixels"].numpy(), atol=1.01 / 255)
    assert policy.act(obs).shape == (policy.chunk_size, 10)


def _training_batch(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    C, (h, w) = cfg.autoencoder.latent_channels, cfg.latent_size
    H, W = cfg.mosaic_size
    Ho, Wo = cfg.aux_size
    K = cfg.future_frames
    x = inputs(cfg, B, seed)
    return {"latents": torch.randn(B, 1 + K, C, h, w, generator=g), "actions": torch.rand(B, cfg.chunk_size, cfg.action_dim, generator=g) * 2 - 1,
            "state": x["state"], "text": x["text"], "text_mask": x["text_mask"], "pixels": x["pixels"],
            "depth": torch.rand(B, K, Ho, Wo, generator=g) + 0.5,
            "seg": torch.randint(0, cfg.num_classes, (B, K, Ho, Wo), generator=g),
            "waypoints": torch.rand(B, 6, generator=g) * 2 - 1, "waypoints_ahead": torch.ones(B, 2, dtype=torch.bool)}


@pytest.mark.parametrize("fuse", ["none", "add", "replace"])
def test_the_world_model_losses_reach_the_pathway_convolutions_only_through_the_fuse(fuse):
    """With pixel_detach the experts read the keypoints without their gradient; pixel_fuse is the
    route by which the future video, depth and segmentation losses train the convolutions."""
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True, pixel_fuse=fuse))
    for p in model.parameters():  # past the zero-initialised gates and maps
        p.data.add_(torch.randn_like(p) * 0.05)
    conv = model.pixel_encoder.encoders[0].features[0].weight
    out = model(_training_batch(model.config))
    for term in ("rgb", "geo", "sem"):
        model.zero_grad(set_to_none=True)
        out[term].backward(retain_graph=True)
        reached = conv.grad is not None and conv.grad.abs().sum() > 0
        assert reached == (fuse != "none"), term


def test_pixel_fuse_grad_scales_only_the_world_models_gradient_into_the_convolutions():
    """pixel_fuse_grad passes that share of the dense and video losses' gradient on into the
    convolutions; the forward pass, and the gradient of the fuse's own map, stay as they are."""
    grads = {}
    for share in (1.0, 0.25):
        torch.manual_seed(0)
        model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True,
                                 pixel_fuse="add", pixel_fuse_grad=share))
        for p in model.parameters():
            p.data.add_(torch.randn_like(p) * 0.05)
        torch.manual_seed(1)
        out = model(_training_batch(model.config))
        model.zero_grad(set_to_none=True)
        out["geo"].backward()
        grads[share] = (out["geo"].detach(), model.pixel_encoder.encoders[0].features[0].weight.grad.clone(),
                        model.pixel_encoder.fuse_proj.weight.grad.clone())
    (loss1, conv1, proj1), (loss_q, conv_q, proj_q) = grads[1.0], grads[0.25]
    torch.testing.assert_close(loss_q, loss1)
    torch.testing.assert_close(conv_q, 0.25 * conv1)
    torch.testing.assert_close(proj_q, proj1)
    with pytest.raises(ValueError, match="pixel_fuse_grad"):
        config(pixel_widths=WIDTHS, pixel_fuse="add", pixel_fuse_grad=1.5)


def test_no_dense_head_runs_at_inference_with_the_fuse(monkeypatch):
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_fuse="replace")).eval()
    assert model.dense is not None and model.video_head is not None

    def forbidden(*args, **kwargs):
        raise AssertionError("a training-only head ran at inference")

    monkeypatch.setattr(model.dense, "forward", forbidden)
    monkeypatch.setattr(model.dense, "losses", forbidden)
    monkeypatch.setattr(model.video_head, "forward", forbidden)
    x = inputs(model.config)
    assert predict(model, x, x["pixels"]).shape == (2, model.config.chunk_size, model.config.action_dim)
    assert not any(k.startswith("dense.") for k in model.inference_state_dict())


def test_pixel_fuse_is_checked():
    with pytest.raises(ValueError, match="pixel_fuse"):
        config(pixel_widths=WIDTHS, pixel_fuse="concat")
    with pytest.raises(ValueError, match="pixel_fuse needs the pixel pathway"):
        config(pixel_fuse="add")
