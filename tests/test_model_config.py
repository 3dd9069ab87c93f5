"""Model configuration: presets, variants, validation messages, round trips, the 5B preset."""

import dataclasses

import pytest
import torch

from model.network.config import PRESETS, VARIANTS, ModelConfig, make_config
from model.network.wam import GeoSemWAM


def test_variants_match_the_paper_table():
    for name, weights in VARIANTS.items():
        cfg = make_config("tiny", name)
        assert (cfg.loss.rgb, cfg.loss.geo, cfg.loss.sem, cfg.loss.act) == weights
    assert VARIANTS["plain"] == (0.0, 0.0, 0.0, 1.0) and not make_config("tiny", "plain").loss.uses_future


def test_any_term_is_switchable():
    cfg = make_config("tiny", "geosem", loss={"sem": 0.0, "geo": 0.5})
    assert (cfg.loss.rgb, cfg.loss.geo, cfg.loss.sem) == (1.0, 0.5, 0.0)


@pytest.mark.parametrize(
    "kw,message",
    [
        (dict(image_size=(90, 96)), r"image_size \(90, 96\).*8 x 2 = 16"),
        (dict(autoencoder=dict(downsample=6)), r"downsample \(6\)"),
        (dict(loss={"act": 0.0}), r"lambda_act \(0.0\)"),
        (dict(loss={"geo": -1.0}), r"lambda_geo \(-1.0\)"),
        (dict(dense=dict(taps=(0, 9))), r"taps \(0, 9\)"),
        (dict(head_dim=5), r"head_dim \(5\)"),
        (dict(bogus=1), r"unknown model config fields \['bogus'\]"),
    ],
)
def test_bad_values_are_reported(kw, message):
    with pytest.raises(ValueError, match=message):
        make_config("tiny", "geosem", **kw)


def test_unknown_preset_and_variant():
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        make_config("huge")
    with pytest.raises(ValueError, match="unknown variant 'depth'"):
        make_config("tiny", "depth")


def test_dict_round_trip():
    cfg = make_config("small", "sem", chunk_size=24)
    back = ModelConfig.from_dict(cfg.to_dict())
    assert back == cfg
    import json

    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_default_taps_are_evenly_spaced():
    assert make_config("wan2.2-5b").dense_taps == (6, 14, 21, 29)
    assert make_config("tiny").dense_taps == (0, 1, 2, 3)
    assert make_config("small").dense_taps == (0, 2, 3, 5)


def test_tiny_token_budget():
    cfg = make_config("tiny")
    assert cfg.tokens_per_frame <= 96 and cfg.chunk_size == 16 and cfg.future_frames == 2
    assert cfg.token_grid[1] % len(cfg.cameras) == 0


def test_wan_preset_builds_on_meta_with_reference_sizes():
    cfg = make_config("wan2.2-5b", "geosem")
    assert (cfg.depth, cfg.video_dim, cfg.heads, cfg.head_dim, cfg.video_ffn) == (30, 3072, 24, 128, 14336)
    assert (cfg.action_dim_model, cfg.action_ffn, cfg.attn_dim) == (1024, 4096, 3072)
    with torch.device("meta"):
        model = GeoSemWAM(cfg)
    video = action = dense = 0
    for name, p in model.named_parameters():
        assert p.is_meta
        if name.startswith("dense."):
            dense += p.numel()
        elif ".action." in name or name.startswith("action_"):
            action += p.numel()
        else:
            video += p.numel()
    # Wan2.2-TI2V-5B: ~5B; the reference action expert: ~1B.
    assert 4.8e9 < video < 5.2e9, video
    assert 0.95e9 < action < 1.1e9, action
    assert model.blocks[0].action.qkv.weight.shape == (3 * 3072, 1024)  # Q, K, V each project 1024 -> 3072
    assert model.num_parameters(inference_only=True) == video + action
    assert 0 < dense < 0.02 * video


def test_presets_registry_is_the_cli_choice_list():
    assert list(PRESETS) == ["tiny", "small", "wan2.2-5b"]
    for name in PRESETS:
        cfg = make_config(name)
        assert cfg.preset == name and dataclasses.is_dataclass(cfg)
