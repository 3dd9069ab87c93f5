"""The RGB-D pathway (pixel_depth, a labelled arm; model/network/pixel_encoder.py): the depth channel
starts at zero weight on either backbone and trains, it shifts with the image and passes the
augmentations untouched, a run stores it from the recorded depth, and the policy builds the same
channel from a live observation (and asks the simulator for depth)."""

from __future__ import annotations

import pytest
import torch

from model.network.preprocess import depth_input, mosaic_maps
from model.network.pretrained import EfficientNetLite0Stages
from model.network.wam import GeoSemWAM
from model.training.augment import AugmentSpec, augment_pixels
from test_pixel_pathway import WIDTHS, config, inputs, trained_frame
from test_pretrained import fixed_image

torch.set_num_threads(1)


def _rgbd(cfg, B=2, seed=0) -> torch.Tensor:
    x = inputs(cfg, B, seed)["pixels"]
    return torch.cat([x, torch.randn(B, 1, *x.shape[-2:], generator=torch.Generator().manual_seed(seed + 1))], 1)


def test_the_depth_stem_starts_at_zero_then_trains_and_reads_the_depth():
    torch.manual_seed(0)
    rgb_only, rgbd = EfficientNetLite0Stages(frozen=True), EfficientNetLite0Stages(frozen=True, depth=True)
    img = fixed_image()
    x = torch.cat([img, torch.rand(1, 1, 64, 64)], 1)
    with torch.no_grad():
        torch.testing.assert_close(rgbd(x), rgb_only(img), rtol=0, atol=0)  # the ImageNet backbone's features
    rgbd(x).square().mean().backward()
    stem = rgbd.depth_stem[1].weight
    assert stem.requires_grad and stem.grad.abs().sum() > 0  # trains on the frozen backbone
    assert all(p.grad is None for n, p in rgbd.named_parameters() if not n.startswith("depth_stem"))
    with torch.no_grad():
        stem.normal_(0, 0.1)
        assert not torch.allclose(rgbd(x), rgbd(torch.cat([img, torch.rand(1, 1, 64, 64)], 1)))


@pytest.mark.parametrize("backbone", ["conv", "efficientnet-lite0"])
def test_the_pathway_reads_four_channels_and_its_keypoints_follow_the_depth(backbone):
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_backbone=backbone, pixel_depth=True)).eval()
    enc = model.pixel_encoder
    for p in enc.parameters():  # past the zero-initialised depth stem
        p.data.add_(torch.randn_like(p) * 0.05)
    x = _rgbd(model.config)
    with pytest.raises(ValueError, match="4 channels"):
        enc.encode(x[:, :3])
    changed = x.clone()
    changed[:, 3] = torch.randn_like(changed[:, 3])
    with torch.no_grad():
        assert not torch.allclose(enc.encode(x)[1], enc.encode(changed)[1])
    with pytest.raises(ValueError, match="3 channels"):
        GeoSemWAM(config(pixel_widths=WIDTHS, pixel_backbone=backbone)).pixel_encoder.encode(x)
    with pytest.raises(ValueError, match="pixel_depth"):
        config(pixel_depth=True)


def test_the_depth_channel_shifts_with_the_image():
    torch.manual_seed(0)
    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_depth=True, pixel_shift=3)).train()
    views = []
    for enc in model.pixel_encoder.encoders:
        enc.register_forward_pre_hook(lambda m, args: views.append(args[0]))
    x = _rgbd(model.config)
    x[:, 3] = x[:, 0] * 3.0  # depth a function of the red channel
    model.pixel_encoder.encode(x)
    for view in views:
        assert view.shape[1] == 4
        torch.testing.assert_close(view[:, 3], view[:, 0] * 3.0, rtol=0, atol=1e-6)


def test_the_augmentations_change_the_colours_and_leave_the_depth():
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(4, 3, 16, 32, generator=g)
    depth = torch.randn(4, 1, 16, 32, generator=g)
    background = torch.rand(4, 16, 32, generator=g) > 0.5
    spec = AugmentSpec(color=0.4, conv=0.5, background=0.5)
    out = augment_pixels(torch.cat([rgb, depth], 1), spec, seed=3, step=7, background=background)
    torch.testing.assert_close(out[:, :3], augment_pixels(rgb, spec, seed=3, step=7, background=background), rtol=0, atol=0)
    torch.testing.assert_close(out[:, 3:], depth, rtol=0, atol=0)
    assert not torch.allclose(out[:, :3], rgb)


def test_a_run_stores_the_depth_channel_and_the_policy_builds_the_same_one_live(tiny_dataset, tmp_path):
    policy, obs, batch = trained_frame(tiny_dataset, tmp_path / "run", pixel_widths=WIDTHS, pixel_depth=True,
                                       pixel_waypoints=1.0, pixel_detach=True)
    assert policy.modalities == ("rgb", "depth") and batch["pixels"].shape[1] == 4
    cfg = policy.model_cfg
    recorded = depth_input(mosaic_maps([obs[f"{c}_depth"][..., 0] for c in cfg.cameras], cfg.image_size, "depth",
                                       cfg.cameras))
    torch.testing.assert_close(batch["pixels"][0, 3], recorded, rtol=0, atol=0)
    live = policy.encode_observation(obs)["pixels"]
    torch.testing.assert_close(live[:, 3], batch["pixels"][:, 3], rtol=0, atol=0)
    assert policy.act(obs).shape == (policy.chunk_size, 10)
    with pytest.raises(KeyError, match="depth"):
        policy.encode_observation({k: v for k, v in obs.items() if not k.endswith("_depth")})
