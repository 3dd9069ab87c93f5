"""The pathway's pretrained backbone (model/network/pretrained.py): the ImageNet weights load from
the installed package with no network, give a known output on a fixed image, stay fixed when
frozen, and serve the pathway."""

from __future__ import annotations

import socket

import pytest
import torch
from test_pixel_pathway import WIDTHS, config, inputs, predict

from model.network.pretrained import EfficientNetLite0Stages
from model.network.wam import GeoSemWAM

torch.set_num_threads(1)


def fixed_image() -> torch.Tensor:
    """(1, 3, 64, 64): two ramps, their product, and a red square."""
    ys, xs = torch.meshgrid(torch.linspace(0, 1, 64), torch.linspace(0, 1, 64), indexing="ij")
    img = torch.stack([ys, xs, ys * xs])[None]
    img[:, :, 20:36, 24:40] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]
    return img


@pytest.fixture
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise OSError("network access in a test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def test_the_imagenet_weights_load_offline_and_give_the_known_features(no_network):
    net = EfficientNetLite0Stages(frozen=True)
    with torch.no_grad():
        f = net(fixed_image())
    assert f.shape == (1, 40, 8, 8)
    # recorded from the package's weight file (efficientnet-lite0-57934424.pth)
    assert f.mean().item() == pytest.approx(0.176627, rel=1e-3)
    assert f.abs().mean().item() == pytest.approx(9.410022, rel=1e-4)
    torch.testing.assert_close(f[0, :4, 3, 3], torch.tensor([6.800416, -4.340234, 14.444939, -1.559013]),
                               rtol=1e-4, atol=1e-4)
    untrained = EfficientNetLite0Stages(frozen=True, pretrained=False)
    with torch.no_grad():
        assert not torch.allclose(untrained(fixed_image()), f)


def test_a_frozen_backbone_stays_in_eval_mode_and_has_no_trainable_parameters():
    net = EfficientNetLite0Stages(frozen=True).train()
    assert not net.training and not any(p.requires_grad for p in net.parameters())
    tuned = EfficientNetLite0Stages(frozen=False).train()
    assert tuned.training and all(p.requires_grad for p in tuned.parameters())


@pytest.mark.parametrize("backbone", ["efficientnet-lite0", "efficientnet-lite0-frozen"])
def test_the_pathway_runs_on_the_pretrained_backbone(backbone):
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_backbone=backbone, pixel_fuse="add")).eval()
    x = inputs(model.config)
    tokens, keypoints, _, grid = model.pixel_encoder.encode(x["pixels"])
    assert tokens.shape == (2, 2, model.config.text_dim) and keypoints.shape == (2, 2 * 2 * model.config.pixel_keypoints)
    assert grid.shape == (2, model.config.tokens_per_frame, model.config.video_dim)
    assert predict(model, x, x["pixels"]).isfinite().all()


@pytest.mark.parametrize("backbone", ["efficientnet-lite0", "efficientnet-lite0-frozen"])
def test_film_conditions_the_pretrained_backbone_from_the_unconditioned_start(backbone):
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_backbone=backbone, pixel_film=True)).eval()
    pixels, enc = inputs(model.config)["pixels"], model.pixel_encoder
    camera = enc.encoders[0]
    assert camera.film.out_features == 2 * sum(camera.features.stage_channels) == 2 * (32 + 16 + 24 + 24 + 40 + 40)
    red, blue = torch.randn(2, model.config.text_dim), torch.randn(2, model.config.text_dim)
    with pytest.raises(ValueError, match="pixel_film"):
        enc.encode(pixels)
    # zero-initialised: the instruction changes nothing yet, and the keypoints are the unconditioned backbone's
    with torch.no_grad():
        first = enc.encode(pixels, instruction=red)[1]
        torch.testing.assert_close(first, enc.encode(pixels, instruction=blue)[1], rtol=0, atol=0)
        plain = torch.cat([c.softmax(c.keypoints(c.features(v))).flatten(1)
                           for c, v in zip(enc.encoders, pixels.chunk(2, dim=-1))], 1)
        torch.testing.assert_close(first, plain, rtol=0, atol=0)
    # the conditioning trains, even on the frozen backbone, and once trained the words steer the keypoints
    enc.encode(pixels, instruction=red)[1].square().sum().backward()
    assert camera.film.weight.requires_grad and camera.film.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in camera.features.parameters()) == backbone.endswith("-frozen")
    with torch.no_grad():
        camera.film.weight.normal_(0, 0.05)
        assert not torch.allclose(enc.encode(pixels, instruction=red)[1], enc.encode(pixels, instruction=blue)[1])
