"""The pixel pathway (ModelConfig.pixel_widths): keypoints where the image has them, one token
per camera, the cached path equal to the joint pass, required when on, and carried from training
to the deployed policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fakes import TINY_MODEL
from model.training import train as T
from model.network.config import make_config
from model.training.distributed import Dist
from model.policy.policy import WAMPolicy
from model.training.runconfig import RunConfig
from model.network.pixel_encoder import SpatialSoftmax, random_colour, random_shift
from model.network.wam import GeoSemWAM
from model.training.wam_data import prepare_data, to_torch
from test_model_wam import make_batch
from test_train_loop import tiny_config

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


@pytest.mark.parametrize("tokens", ["keypoints", "grid"])
@pytest.mark.parametrize("where", ["context", "token"])
def test_the_cached_path_equals_the_joint_pass_with_pixels(tokens, where):
    """prefill's cache (the context K/V with the observation's tokens, or CUR's self-attention
    K/V with the pixel tokens in it) gives the joint pass's action velocity."""
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_tokens=tokens, pixel_input=where)).double()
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


def test_grid_tokens_are_one_per_cell_and_each_camera_reaches_only_its_own():
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_tokens="grid"))
    cfg = model.config
    x = inputs(cfg)
    cells = (cfg.image_size[0] // 4) * (cfg.image_size[1] // 4)
    tokens = model.pixel_encoder(x["pixels"])
    assert tokens.shape == (2, 2 * cells, cfg.text_dim)
    for p in model.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    changed = x["pixels"].clone()
    changed[:, :, :, cfg.image_size[1]:] = torch.rand_like(changed[:, :, :, cfg.image_size[1]:])
    assert torch.equal(model.pixel_encoder(changed)[:, :cells], model.pixel_encoder(x["pixels"])[:, :cells])
    assert not torch.allclose(predict(model, x, x["pixels"]), predict(model, x, changed))


@pytest.mark.parametrize("tokens", ["keypoints", "grid"])
def test_token_input_puts_the_pixel_tokens_in_the_current_frame_group_not_the_context(tokens):
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_tokens=tokens, pixel_input="token")
    model = GeoSemWAM(cfg)
    for p in model.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    x = inputs(cfg)
    P = cfg.pixel_tokens_per_frame
    assert P == (2 * (cfg.image_size[0] // 4) * (cfg.image_size[1] // 4) if tokens == "grid" else 2)
    assert model.pixel_encoder(x["pixels"]).shape == (2, P, cfg.video_dim)
    (cur,) = model._video_parts(x["latent0"][:, None], x["state"], None, model.pixel_encoder(x["pixels"]))
    assert cur.x.shape[1] == cfg.tokens_per_frame + P and cur.rope.shape[0] == cfg.tokens_per_frame + P
    _, _, mask = model._text_contexts(x["text"], x["text_mask"], x["state"], model.pixel_encoder(x["pixels"]))
    assert mask.shape[-1] == x["text"].shape[1] + 1  # the instruction and the state only
    # Each camera's tokens sit inside its own columns of the token grid, at frame 0.
    pos = model._pixel_positions()
    per = cfg.token_grid[1] / len(cfg.cameras)
    for c in range(len(cfg.cameras)):
        block = pos[c * P // 2:(c + 1) * P // 2]
        assert (block[:, 0] == 0).all() and (block[:, 2] >= c * per - 0.5).all() and (block[:, 2] <= (c + 1) * per - 0.5).all()
        assert (block[:, 1] >= -0.5).all() and (block[:, 1] <= cfg.token_grid[0] - 0.5).all()
    changed = x["pixels"].clone()
    changed[:, :, :, cfg.image_size[1]:] = torch.rand_like(changed[:, :, :, cfg.image_size[1]:])
    assert not torch.allclose(predict(model, x, x["pixels"]), predict(model, x, changed))
    # The full training objective runs with future frames beside them.
    out = model({**make_batch(cfg, B=2), "pixels": x["pixels"]})
    out["loss"].backward()
    assert torch.isfinite(out["loss"]) and model.pixel_encoder.encoders[0].features[0].weight.grad.abs().sum() > 0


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
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_tokens="grid", pixel_shift=2))
    pixels = inputs(model.config)["pixels"]
    model.eval()
    assert torch.equal(model.pixel_encoder(pixels), model.pixel_encoder(pixels))
    model.train()
    assert not torch.equal(model.pixel_encoder(pixels), model.pixel_encoder(pixels))


def test_random_colour_maps_each_image_by_its_own_affine_colour_map_and_only_in_training():
    torch.manual_seed(0)
    x = torch.rand(32, 3, 8, 8) * 0.5 + 0.25  # away from the clamp
    y = random_colour(x, 0.2)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    inside = ((y > 0) & (y < 1)).all(1).flatten(1)  # (B, H*W): pixels the clamp left alone
    fits = []
    for i in range(len(x)):  # unclamped pixels are an exact affine map of the input colours
        keep = inside[i]
        a = torch.cat([x[i].flatten(1).T[keep], torch.ones(int(keep.sum()), 1)], dim=1)
        coef = torch.linalg.lstsq(a, y[i].flatten(1).T[keep]).solution
        assert torch.allclose(a @ coef, y[i].flatten(1).T[keep], atol=1e-5)
        fits.append(coef)
    assert min((fits[0] - f).abs().max() for f in fits[1:]) > 1e-2  # the maps differ between images
    assert torch.equal(random_colour(x, 0.0), x)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_jitter=0.3))
    pixels = inputs(model.config)["pixels"]
    model.eval()
    assert torch.equal(model.pixel_encoder(pixels), model.pixel_encoder(pixels))
    model.train()
    assert not torch.equal(model.pixel_encoder(pixels), model.pixel_encoder(pixels))


def test_pixel_tokens_and_shift_are_checked():
    with pytest.raises(ValueError, match="pixel_tokens"):
        config(pixel_widths=WIDTHS, pixel_tokens="patches")
    with pytest.raises(ValueError, match="pixel_shift"):
        config(pixel_widths=WIDTHS, pixel_shift=-1)
    with pytest.raises(ValueError, match="pixel_jitter"):
        config(pixel_widths=WIDTHS, pixel_jitter=-0.1)
    with pytest.raises(ValueError, match="pixel_input"):
        config(pixel_widths=WIDTHS, pixel_input="cross")


def test_a_model_with_the_pathway_refuses_to_run_without_pixels():
    model = GeoSemWAM(config(pixel_widths=WIDTHS))
    x = inputs(model.config)
    with pytest.raises(ValueError, match="pixel pathway"):
        predict(model, x, None)


def test_pixel_widths_must_fit_the_image():
    with pytest.raises(ValueError, match="pixel_widths"):
        config(pixel_widths=(8,) * 6)  # 2^6 > 32 px


def test_training_reaches_the_pathway_and_the_policy_feeds_it_the_training_pixels(tiny_dataset, tmp_path):
    run_dir = tmp_path / "run"
    cfg = tiny_config(tiny_dataset, steps=4, ckpt_every=4, ae_steps=4)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), "pixel_widths": WIDTHS})
    T.run(run_dir, cfg, progress=False)
    policy = WAMPolicy(run_dir)

    saved = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    data, _, _ = prepare_data(saved, [tiny_dataset], run_dir, Dist(), stats=None, ae=policy.autoencoder,
                              progress=False, reuse_stats=True)
    import h5py

    with h5py.File(tiny_dataset) as f:
        g = f["data"]["demo_1"]
        obs = {k: g["obs"][k][5] for k in g["obs"]}
        obs["instruction"] = str(g.attrs["instruction"])
    frame = int(data.store.episode_start[1]) + 5
    batch = to_torch(data.batch(np.array([frame])), "cpu")
    live = policy.encode_observation(obs)["pixels"]
    # the training mosaic is kept as uint8: rounding is the only difference
    np.testing.assert_allclose(live.numpy(), batch["pixels"].numpy(), atol=1.01 / 255)
    assert policy.act(obs).shape == (policy.chunk_size, 10)
