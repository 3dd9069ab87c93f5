"""The pathway's own segmentation loss (pixel_seg, a labelled arm; model/network/pixel_encoder.py):
its classes shift with the images, it trains the convolutions the keypoints read, it runs on both
streams, it is dropped from the deployed model, and a run assembles its targets from the recorded
segmentation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fakes import TINY_MODEL, TINY_TRAIN
from model.network.pixel_encoder import SEG_CLASSES, with_coords
from model.network.wam import GeoSemWAM
from model.policy.policy import WAMPolicy
from model.training import train as T
from model.training.distributed import Dist
from model.training.runconfig import add_layout, resolve_run_config
from model.training.wam_data import prepare_data
from test_data_pipeline import write_synthetic
from test_pixel_pathway import WIDTHS, _training_batch, config

torch.set_num_threads(1)

PATH = dict(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True, pixel_shift=3)


def _labelled_batch(cfg, seed=0):
    """A training batch whose classes are a function of the pixels: class = the red channel's third."""
    batch = _training_batch(cfg, seed=seed)
    g = torch.Generator().manual_seed(seed)
    seg = torch.randint(0, SEG_CLASSES, batch["pixels"].shape[:1] + batch["pixels"].shape[2:], generator=g)
    batch["pixels"][:, 0] = seg / (SEG_CLASSES - 1)
    batch["pixel_seg"] = seg
    return batch


def test_the_classes_shift_with_the_images_and_the_loss_trains_the_convolutions(monkeypatch):
    torch.manual_seed(0)
    model = GeoSemWAM(config(**PATH, pixel_seg=1.0)).train()
    seen = []
    real = model.pixel_encoder.segmentation_loss
    monkeypatch.setattr(model.pixel_encoder, "segmentation_loss", lambda maps, labels: seen.append(labels) or real(maps, labels))
    views = []
    for enc in model.pixel_encoder.encoders:
        enc.register_forward_pre_hook(lambda m, args: views.append(args[0]))
    out = model(_labelled_batch(model.config))
    assert out["pseg"] > 0 and len(seen) == 1
    for view, labels in zip(views, seen[0]):  # the shifted image and its shifted classes agree everywhere
        torch.testing.assert_close((view[:, 0] * (SEG_CLASSES - 1)).round().long(), labels, rtol=0, atol=0)
    model.zero_grad(set_to_none=True)
    out["pseg"].backward()
    conv = model.pixel_encoder.encoders[0].features[0].weight
    assert conv.grad is not None and conv.grad.abs().sum() > 0


def test_the_loss_is_the_mean_over_both_streams_and_off_without_the_option():
    torch.manual_seed(0)
    model = GeoSemWAM(config(**PATH, pixel_seg=0.5)).eval()
    batch = _labelled_batch(model.config)
    alone = model(batch)["pseg"]
    batch["pixels_aug"] = batch["pixels"].flip(-1)
    both = model(batch)
    aug = {}
    model.pixel_encoder.encode(batch["pixels_aug"], state=batch["state"], seg=batch["pixel_seg"], losses=aug,
                               instruction=model.instruction_vector(batch["text"], batch["text_mask"]))
    torch.testing.assert_close(both["pseg"], 0.5 * (alone + aug["pixel_seg"]))
    off = GeoSemWAM(config(**PATH)).eval()
    assert off.pixel_encoder.seg_heads is None and "pseg" not in off(batch)
    with pytest.raises(ValueError, match="pixel_seg"):
        config(pixel_seg=1.0)


@pytest.mark.parametrize("gate", [False, True])
def test_a_run_reads_its_classes_from_the_recorded_segmentation_and_deploys_without_the_head(tmp_path, gate):
    """...unless the head gates the keypoints (pixel_seg_gate): then the deployed policy runs it."""
    data = write_synthetic(tmp_path / "d.hdf5", episodes=4, length=12)
    model = {**TINY_MODEL, **PATH, "pixel_seg": 1.0, "pixel_seg_gate": gate}
    overrides = {f"model.{k}": v for k, v in model.items()}
    overrides.update({f"train.{k}": v for k, v in {**TINY_TRAIN, "steps": 3, "ae_steps": 2}.items()})
    cfg = add_layout(resolve_run_config([data], "rgb", "tiny", None, overrides))
    wam_data, _, _ = prepare_data(cfg, cfg.data, None, Dist(), progress=False)
    b = wam_data.batch(np.arange(4))
    cur = np.arange(4)
    expected = np.where(wam_data.store.background[cur], 0, np.where(wam_data.store.objects[cur], 1, 2))
    np.testing.assert_array_equal(b["pixel_seg"], expected)
    run = tmp_path / "run"
    T.run(run, cfg, progress=False)
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("pseg" in r for r in recs)
    policy = WAMPolicy(run, steps=2, seed=0)
    assert any(k.startswith("pixel_encoder.seg_heads.") for k in policy.model.inference_state_dict()) == gate


def test_the_gate_puts_every_keypoint_where_the_head_sees_foreground_and_deploys_the_head():
    torch.manual_seed(0)
    model = GeoSemWAM(config(**PATH, pixel_seg=1.0, pixel_seg_gate=True)).eval()
    enc = model.pixel_encoder
    head = enc.seg_heads[0]
    # a head that calls every cell background except one
    camera = enc.encoders[0]
    x = torch.rand(2, 3, *model.config.image_size)
    feats = camera.features(with_coords(x))
    h, w = feats.shape[-2:]
    cell = (1, w - 2)  # the foreground cell: there the background logit is -20, elsewhere +20
    bias = torch.full((2, 1, h, w), 20.0)
    bias[:, :, cell[0], cell[1]] = -20.0
    head.forward = lambda f: torch.cat([bias, torch.zeros(2, 2, h, w)], 1)
    points = camera(x, gate=head).view(2, -1, 2)
    ys, xs = torch.linspace(-1, 1, h), torch.linspace(-1, 1, w)
    expected = torch.tensor([xs[cell[1]], ys[cell[0]]])
    torch.testing.assert_close(points, expected.expand_as(points), atol=1e-4, rtol=0)
    ungated = camera(x).view(2, -1, 2)
    assert (ungated - expected).abs().max() > 0.1
    assert any(k.startswith("pixel_encoder.seg_heads.") for k in model.inference_state_dict())
    with pytest.raises(ValueError, match="pixel_seg_gate"):
        config(**PATH, pixel_seg_gate=True)


def test_the_gate_is_detached_and_off_leaves_the_keypoints_as_they_were():
    torch.manual_seed(0)
    gated = GeoSemWAM(config(**PATH, pixel_seg=1.0, pixel_seg_gate=True)).train()
    torch.manual_seed(0)
    plain = GeoSemWAM(config(**PATH, pixel_seg=1.0)).train()
    assert gated.state_dict().keys() == plain.state_dict().keys()
    x = torch.rand(2, 3, *plain.config.image_size)
    enc_g, enc_p = gated.pixel_encoder.encoders[0], plain.pixel_encoder.encoders[0]
    torch.testing.assert_close(enc_g(x), enc_p(x), rtol=0, atol=0)  # same weights, no gate: the same points
    enc_g(x, gate=gated.pixel_encoder.seg_heads[0]).sum().backward()
    assert gated.pixel_encoder.seg_heads[0].weight.grad is None  # only the segmentation loss trains the head
    assert enc_g.keypoints.weight.grad.abs().sum() > 0
