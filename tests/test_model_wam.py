"""GeoSemWAM behaviour: mask semantics, cached == joint, variants, heads, shapes, exports."""

import pytest
import torch

from model.network.config import make_config
from model.network.mot import ACT, CUR, FUT, attention_mask
from model.network.wam import GeoSemWAM

torch.set_num_threads(1)


def small_cfg(variant="geosem", **kw):
    base = dict(
        image_size=(32, 32),
        autoencoder=dict(latent_channels=4, downsample=4, widths=(8, 8)),
        patch_size=2,
        depth=4,
        video_dim=32,
        video_ffn=64,
        action_dim_model=16,
        action_ffn=32,
        heads=2,
        head_dim=12,
        time_freq_dim=32,
        chunk_size=6,
        future_frames=2,
        aux_size=(16, 32),
        dense=dict(features=8, reassemble_channels=(4, 4, 8, 8)),
    )
    base.update(kw)
    return make_config("tiny", variant, **base)


def make_batch(cfg, B=3, L=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    K, C = cfg.future_frames, cfg.autoencoder.latent_channels
    h, w = cfg.latent_size
    Ho, Wo = cfg.aux_size
    return dict(
        latents=torch.randn(B, 1 + K, C, h, w, generator=g),
        frame_mask=torch.ones(B, K, dtype=torch.bool),
        actions=torch.rand(B, cfg.chunk_size, cfg.action_dim, generator=g) * 2 - 1,
        action_mask=torch.ones(B, cfg.chunk_size, dtype=torch.bool),
        state=torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,
        text=torch.randn(B, L, cfg.text_dim, generator=g),
        text_mask=torch.ones(B, L, dtype=torch.bool),
        depth=torch.rand(B, K, Ho, Wo, generator=g) * 2.0 + 0.1,
        seg=torch.randint(0, cfg.num_classes, (B, K, Ho, Wo), generator=g),
    )


def randomize(model, seed=0, scale=0.2):
    """Break the zero init (adaLN-Zero makes a fresh model the identity) so tests see real mixing."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * scale)
    return model


def inputs(batch):
    return batch["latents"][:, 0], batch["state"], batch["text"], batch["text_mask"]


# Mask ------------------------------------------------------------------------------------------
def test_mask_entry_by_entry():
    groups = torch.tensor([CUR, CUR, FUT, FUT, FUT, ACT, ACT])
    m = attention_mask(groups)
    allowed = {(CUR, CUR), (FUT, CUR), (FUT, FUT), (ACT, CUR), (ACT, ACT)}
    for i, gq in enumerate(groups.tolist()):
        for j, gk in enumerate(groups.tolist()):
            assert bool(m[i, j]) == ((gq, gk) in allowed), (i, j, gq, gk)


def test_current_frame_ignores_future_and_actions():
    """First-frame causality in the network itself: CUR outputs do not move when FUT / ACT do."""
    cfg = small_cfg("rgb")
    model = randomize(GeoSemWAM(cfg).double()).eval()
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    s = torch.full((3,), 0.5, dtype=torch.float64)
    args = (b["state"], b["text"], b["text_mask"])
    ref = model._joint(b["latents"], s, b["actions"], s, *args, taps=(0, 1, 2, 3))
    lat2 = b["latents"].clone()
    lat2[:, 1:] += 1.0
    out2 = model._joint(lat2, s, b["actions"] + 1.0, s, *args, taps=(0, 1, 2, 3))
    # future tokens change (they see their own frames), actions change (they see their own tokens)
    assert not torch.allclose(ref[0], out2[0])
    assert not torch.allclose(ref[1], out2[1])
    # the CUR group, compared through video_tokens of a prefill, equals the joint pass's CUR
    # (after the second-to-last block: the last one computes only CUR's keys and values, below)
    cur = model.video_tokens(b["latents"][:, 0], *args, layers=[2])[2]
    lat3 = b["latents"].clone()
    lat3[:, 1:] = torch.randn_like(lat3[:, 1:])
    xv_full, kv_last = _joint_cur_outputs(model, lat3, b["actions"] * -1, s, args, block=2)
    torch.testing.assert_close(cur, xv_full, atol=1e-10, rtol=0)
    cache, _ = model.prefill(b["latents"][:, 0], *args)
    for joint, prefilled in zip(kv_last, cache["kv"][-1]):
        torch.testing.assert_close(joint, prefilled, atol=1e-10, rtol=0)


def _joint_cur_outputs(model, lat, actions, s, args, block):
    """Current-frame tokens after `block` and CUR's (k, v) in the last block, of a full joint pass
    (hooked from the blocks)."""
    N = model.config.tokens_per_frame
    seen = {}

    def hook(_m, _inp, out):
        seen["xv"] = out[0][0]  # the CUR part of the video expert's parts

    def hook_last(_m, _inp, out):
        seen["kv"] = out[2]

    hooks = [model.blocks[block].register_forward_hook(hook), model.blocks[-1].register_forward_hook(hook_last)]
    try:
        model._joint(lat, s, actions, s, *args)
    finally:
        for h in hooks:
            h.remove()
    return seen["xv"][:, :N], seen["kv"]


@pytest.mark.parametrize("variant", ["plain", "rgb", "geosem"])
def test_skipping_the_last_blocks_unread_current_frame_work_changes_nothing(monkeypatch, variant):
    """The last block computes CUR's keys and values only (nothing reads its CUR tokens after it):
    losses, gradients, the prefill's cache, the chunk and the probes' last-layer tokens are those of
    the block run whole."""
    from model.network.mot import MoTBlock

    cfg = small_cfg(variant)
    model = randomize(GeoSemWAM(cfg))
    b = make_batch(cfg)
    lat0, st, tx, tm = inputs(b)
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim)

    def run():
        torch.manual_seed(0)
        model.zero_grad(set_to_none=True)
        losses = model(b)
        losses["loss"].backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        chunk = model.predict_actions(lat0, st, tx, tm, noise=noise)
        tokens = model.video_tokens(lat0, st, tx, tm, layers=[cfg.depth - 1])[cfg.depth - 1]
        kv = torch.stack([t for layer in model.prefill(lat0, st, tx, tm)[0]["kv"] for t in layer])
        return {k: v.detach() for k, v in losses.items()}, grads, chunk, tokens, kv

    seen = []
    hook = model.blocks[-1].register_forward_hook(lambda _m, _inp, out: seen.append(out[0][0]))
    skipped = run()
    hook.remove()
    assert seen[0] is None  # the training pass's last block returned no CUR tokens: the work was skipped
    whole = MoTBlock.forward
    monkeypatch.setattr(MoTBlock, "forward", lambda self, *a, cur_out=True: whole(self, *a, cur_out=True))
    full = run()
    for a, c in zip(skipped, full):
        if isinstance(a, dict):
            assert a.keys() == c.keys()
            for k in a:
                torch.testing.assert_close(a[k], c[k], atol=0, rtol=0)  # the same operations
        else:
            torch.testing.assert_close(a, c, atol=0, rtol=0)


def test_actions_ignore_future_frames():
    cfg = small_cfg("rgb")
    model = randomize(GeoSemWAM(cfg).double()).eval()
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    lat0, st, tx, tm = inputs(b)
    s = torch.full((3,), 0.3, dtype=torch.float64)
    fut = b["latents"][:, 1:]
    _, va = model.joint_velocity(lat0, fut, s, b["actions"], s, st, tx, tm)
    _, vb = model.joint_velocity(lat0, fut * 3 + 1, s, b["actions"], s, st, tx, tm)
    torch.testing.assert_close(va, vb, atol=1e-12, rtol=0)
    # but they do depend on the current frame and on the state token
    _, vc = model.joint_velocity(lat0 + 0.5, fut, s, b["actions"], s, st, tx, tm)
    _, vd = model.joint_velocity(lat0, fut, s, b["actions"], s, st * -1, tx, tm)
    assert (va - vc).abs().max() > 1e-4 and (va - vd).abs().max() > 1e-4


# Cached == joint -------------------------------------------------------------------------------
@pytest.mark.parametrize("steps", [1, 4])
def test_cached_prediction_equals_joint_forward(steps):
    from model.network import flow

    cfg = small_cfg("geosem")
    model = randomize(GeoSemWAM(cfg).double()).eval()
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    lat0, st, tx, tm = inputs(b)
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim, dtype=torch.float64)
    cached = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=steps)
    # Same Euler schedule, but every velocity from the full joint forward with (noisy) future frames.
    levels = flow.sample_schedule(steps, cfg.flow.sample_shift, dtype=torch.float64)
    a = noise.clone()
    fut = torch.randn_like(b["latents"][:, 1:])
    with torch.no_grad():
        for i in range(steps):
            s = levels[i].expand(3)
            _, v = model.joint_velocity(lat0, fut, s, a, s, st, tx, tm)
            a = a + (levels[i + 1] - levels[i]) * v
    torch.testing.assert_close(cached, a, atol=1e-10, rtol=0)
    # a real prediction: not the input noise passed through (what a zero-initialised model
    # returns), and one that reads the current frame
    assert (cached - noise).abs().max() > 0.1
    moved = model.predict_actions(lat0 + 0.5, st, tx, tm, noise=noise, steps=steps)
    assert (moved - cached).abs().max() > 1e-3
    # imagine (joint video + action denoising) gives the same actions: actions never see FUT.
    imag = model.imagine(lat0, st, tx, tm, noise=noise, steps=steps)
    torch.testing.assert_close(imag["actions"], cached, atol=1e-10, rtol=0)
    assert imag["latents"].shape == b["latents"][:, 1:].shape


def test_cached_equals_joint_float32():
    cfg = small_cfg("rgb")
    model = randomize(GeoSemWAM(cfg)).eval()
    b = make_batch(cfg)
    lat0, st, tx, tm = inputs(b)
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim)
    cached = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=3)
    imag = model.imagine(lat0, st, tx, tm, noise=noise, steps=3)
    torch.testing.assert_close(imag["actions"], cached, atol=1e-5, rtol=1e-5)


# Variants, losses and gradients ----------------------------------------------------------------
def _grads(model, batch, seed=0):
    torch.manual_seed(seed)
    model.zero_grad()
    out = model(batch)
    out["loss"].backward()
    return out


def test_plain_computes_no_video_or_dense_loss():
    cfg = small_cfg("plain")
    model = randomize(GeoSemWAM(cfg))
    assert model.video_head is None and model.dense is None
    b = make_batch(cfg)
    del b["depth"], b["seg"]  # plain needs neither
    # no future frame may enter the network: watch the patch embedding's input size
    seen = []
    h = model.patch_embed.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[1]))
    out = _grads(model, b)
    h.remove()
    assert seen == [cfg.tokens_per_frame]
    assert out["rgb"].item() == 0 and out["geo"].item() == 0 and out["sem"].item() == 0
    assert not out["rgb"].requires_grad
    torch.testing.assert_close(out["loss"], out["act"])
    # the video expert still learns, through the action objective only
    assert model.blocks[0].video.qkv.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "variant,geo,sem",
    [("rgb", False, False), ("geo", True, False), ("sem", False, True), ("geosem", True, True)],
)
def test_dense_heads_exist_and_train_only_when_on(variant, geo, sem):
    cfg = small_cfg(variant)
    model = randomize(GeoSemWAM(cfg))
    has_geo = model.dense is not None and model.dense.geometry is not None
    has_sem = model.dense is not None and model.dense.semantic is not None
    assert (has_geo, has_sem) == (geo, sem)
    b = make_batch(cfg)
    out = _grads(model, b)
    assert (out["geo"].item() > 0) == geo and (out["sem"].item() > 0) == sem
    if model.dense is not None:
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.dense.parameters())


@pytest.mark.parametrize("term", ["geo", "sem"])
def test_dense_loss_reaches_the_backbone(term):
    """The auxiliary loss alone puts gradient into the video expert's tapped blocks (and not into
    the action expert, whose tokens the dense head never sees)."""
    cfg = small_cfg("geosem", loss={"rgb": 0.0, "geo": float(term == "geo"), "sem": float(term == "sem")})
    model = randomize(GeoSemWAM(cfg))
    out = model(make_batch(cfg))
    out[term].backward()
    assert model.blocks[1].video.ffn.fc1.weight.grad.abs().sum() > 0
    assert model.action_embed.weight.grad is None or model.action_embed.weight.grad.abs().sum() == 0


def test_dense_heads_change_nothing_on_inference_path():
    cfg_g, cfg_r = small_cfg("geosem"), small_cfg("rgb")
    torch.manual_seed(0)
    geosem = randomize(GeoSemWAM(cfg_g)).eval()
    rgb = GeoSemWAM(cfg_r).eval()
    exported = geosem.inference_state_dict()
    assert set(exported) == set(rgb.state_dict())  # an exported geosem model == an rgb model's tensors
    assert not any(k.startswith("dense.") for k in exported)
    rgb.load_inference_state_dict(exported)
    b = make_batch(cfg_g)
    noise = torch.randn(3, cfg_g.chunk_size, cfg_g.action_dim)
    a_g = geosem.predict_actions(*inputs(b), noise=noise)
    a_r = rgb.predict_actions(*inputs(b), noise=noise)
    torch.testing.assert_close(a_g, a_r, atol=0, rtol=0)
    # and the dense heads are never run at inference
    calls = []
    h = geosem.dense.register_forward_hook(lambda *a: calls.append(1))
    geosem.predict_actions(*inputs(b), noise=noise)
    geosem.video_tokens(*inputs(b), layers=[1])
    h.remove()
    assert calls == []


def test_masks_are_honoured():
    """Targets at padded future frames do not count; the action mask is applied."""
    cfg = small_cfg("geosem")
    model = randomize(GeoSemWAM(cfg))
    b = make_batch(cfg)
    b2 = dict(b, frame_mask=torch.tensor([[True, False]] * 3))
    b3 = {k: v.clone() for k, v in b2.items()}
    b3["seg"][:, 1] = 0
    b3["depth"][:, 1] = 2.9
    losses = []
    for batch in (b, b2, b3):
        torch.manual_seed(1)
        losses.append(model(batch))
    for k in ("geo", "sem"):
        torch.testing.assert_close(losses[1][k], losses[2][k])
        assert not torch.allclose(losses[0][k], losses[1][k])
    torch.manual_seed(1)
    part = model(dict(b, action_mask=torch.arange(cfg.chunk_size)[None].expand(3, -1) < 2))
    assert not torch.allclose(part["act"], losses[0]["act"])
    torch.manual_seed(1)
    none = model(dict(b, action_mask=torch.zeros(3, cfg.chunk_size, dtype=torch.bool)))
    assert none["act"].item() == 0.0


@pytest.mark.slow
def test_loss_decreases_on_a_fixed_batch():
    cfg = small_cfg("geosem")
    torch.manual_seed(0)
    model = GeoSemWAM(cfg)
    b = make_batch(cfg, B=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for step in range(30):
        torch.manual_seed(0)  # the same noise draw every step: the model can memorize it
        out = model(b)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3


# Shapes ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(cameras=("third",), aux_size=(16, 16)),
        dict(cameras=("third", "wrist", "left"), aux_size=(8, 24)),
        dict(chunk_size=3, future_frames=1),
        dict(depth=2, dense=dict(reassemble_channels=(4, 4))),
        dict(patch_size=1, image_size=(16, 24), aux_size=(16, 48)),
    ],
)
def test_shapes(kw):
    cfg = small_cfg("geosem", **kw)
    model = randomize(GeoSemWAM(cfg))
    b = make_batch(cfg, B=2)
    out = model(b)
    assert set(out) == {"rgb", "geo", "sem", "act", "loss"} and torch.isfinite(out["loss"])
    model.eval()
    a = model.predict_actions(*inputs(b), steps=2)
    assert a.shape == (2, cfg.chunk_size, cfg.action_dim)
    toks = model.video_tokens(*inputs(b), layers=[0, cfg.depth - 1])
    gh, gw = model.token_grid
    assert set(toks) == {0, cfg.depth - 1} and toks[0].shape == (2, gh * gw, cfg.video_dim)
    cols = model.camera_columns
    assert list(cols) == list(cfg.cameras) and cols[cfg.cameras[-1]].stop == gw
    imag = model.imagine(*inputs(b), steps=2)
    assert imag["latents"].shape == (2, cfg.future_frames, cfg.autoencoder.latent_channels, *cfg.latent_size)


def test_tiny_and_small_presets_build_and_run():
    for preset in ("tiny", "small"):
        cfg = make_config(preset, "geosem")
        model = GeoSemWAM(cfg)
        b = make_batch(cfg, B=1, L=4)
        out = model(b)
        assert torch.isfinite(out["loss"])
        assert model.dense is not None and cfg.tokens_per_frame <= 128


def test_video_tokens_rejects_bad_layers():
    cfg = small_cfg("rgb")
    model = GeoSemWAM(cfg)
    with pytest.raises(ValueError, match=r"\[7\]"):
        model.video_tokens(*inputs(make_batch(cfg)), layers=[7])


def test_missing_aux_target_is_reported():
    cfg = small_cfg("geo")
    b = make_batch(cfg)
    del b["depth"]
    with pytest.raises(KeyError, match="depth"):
        GeoSemWAM(cfg)(b)


def test_padded_text_tokens_are_ignored():
    cfg = small_cfg("rgb")
    model = randomize(GeoSemWAM(cfg)).eval()
    b = make_batch(cfg)
    lat0, st, tx, tm = inputs(b)
    tm = tm.clone()
    tm[:, 3:] = False  # the last two tokens are padding
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim)
    a = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=2)
    tx2 = tx.clone()
    tx2[:, 3:] = 100.0
    b2 = model.predict_actions(lat0, st, tx2, tm, noise=noise, steps=2)
    torch.testing.assert_close(a, b2, atol=1e-5, rtol=1e-5)
    tx3 = tx.clone()
    tx3[:, 0] += 1.0
    assert (model.predict_actions(lat0, st, tx3, tm, noise=noise, steps=2) - a).abs().max() > 1e-4


def test_predict_dense_and_imagine_need_their_heads():
    cfg = small_cfg("geosem")
    model = randomize(GeoSemWAM(cfg)).eval()
    b = make_batch(cfg)
    pred = model.predict_dense(*inputs(b)[:1], b["latents"][:, 1:], *inputs(b)[1:])
    assert pred["depth"].shape == (3, cfg.future_frames, *cfg.aux_size)
    assert 0 <= pred["depth"].min() and pred["depth"].max() <= 1
    assert pred["seg"].shape == (3, cfg.future_frames, cfg.num_classes, *cfg.aux_size)
    plain = GeoSemWAM(small_cfg("plain"))
    assert plain.predict_dense(*inputs(b)[:1], b["latents"][:, 1:], *inputs(b)[1:]) == {}
    with pytest.raises(ValueError, match="imagine needs the video head"):
        plain.imagine(*inputs(b))


# The robot state's two paths -------------------------------------------------------------------
def test_state_reaches_both_experts_through_cross_attention():
    cfg = small_cfg("geosem")
    assert cfg.state_input == "context"  # the reference code's path is the default
    model = randomize(GeoSemWAM(cfg).double()).eval()
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    lat0, st, tx, tm = inputs(b)
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim, dtype=torch.float64)
    a1 = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=2)
    a2 = model.predict_actions(lat0, -st, tx, tm, noise=noise, steps=2)
    assert (a1 - a2).abs().max() > 1e-3
    v1 = model.video_tokens(lat0, st, tx, tm, layers=[0])[0]
    v2 = model.video_tokens(lat0, -st, tx, tm, layers=[0])[0]
    assert (v1 - v2).abs().max() > 1e-3  # the video expert reads it too, in its first block
    # ... and only through the cross-attention: no state token in the current-frame group
    assert v1.shape[1] == cfg.tokens_per_frame
    assert model.state_embed.weight.shape == (cfg.text_dim, cfg.state_dim)
    # the cached path (instruction context computed once, the state token added per call)
    # equals the joint forward
    s = torch.full((3,), 0.7, dtype=torch.float64)
    with torch.no_grad():
        _, v = model.joint_velocity(lat0, torch.randn_like(b["latents"][:, 1:]), s, noise, s, st, tx, tm)
    cache, _ = model.prefill(lat0, st, tx, tm)
    torch.testing.assert_close(model.action_velocity(noise, s, cache), v, atol=1e-10, rtol=0)


def test_without_the_state_input_the_state_changes_nothing():
    cfg = small_cfg("geosem", state_input="none")
    model = randomize(GeoSemWAM(cfg).double()).eval()
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    lat0, st, tx, tm = inputs(b)
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim, dtype=torch.float64)
    a1 = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=2)
    assert torch.equal(a1, model.predict_actions(lat0, -st, tx, tm, noise=noise, steps=2))
    assert not any("state_embed" in n for n, _ in model.named_parameters())
    loss = GeoSemWAM(cfg)(make_batch(cfg))["loss"]  # and it trains
    loss.backward()
    assert torch.isfinite(loss)


def test_the_state_token_path_is_the_earlier_model():
    """state_input="token" computes what the model computed before the option existed: outputs
    of the earlier code on the same seeded model and inputs, in float64 (tests/data)."""
    import json
    from pathlib import Path

    ref = json.loads((Path(__file__).parent / "data" / "state_token_reference.json").read_text())
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        torch.manual_seed(0)
        cfg = small_cfg("geosem", state_input="token", flow={"action_bell_weight": True})
        model = randomize(GeoSemWAM(cfg)).eval()
        b = make_batch(cfg)
        noise = torch.randn(3, cfg.chunk_size, cfg.action_dim, generator=torch.Generator().manual_seed(1))
        lat0, st, tx, tm = inputs(b)
        acts = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=3)
        tok = model.video_tokens(lat0, st, tx, tm, layers=[3])[3]
        torch.manual_seed(5)
        with torch.no_grad():
            loss = model(b)
    finally:
        torch.set_default_dtype(previous)
    got = {"actions": acts.flatten()[::7].tolist(), "tokens": tok.flatten()[::37].tolist(),
           "losses": [float(loss[k]) for k in ("rgb", "geo", "sem", "act", "loss")]}
    for key, values in ref.items():
        # equal but for the summation order of the attention (masked then, by structure now)
        torch.testing.assert_close(torch.tensor(got[key]), torch.tensor(values), atol=1e-12, rtol=0, msg=key)


def test_configs_without_the_option_load_as_the_token_path():
    from model.network.config import ModelConfig

    d = small_cfg("rgb").to_dict()
    d.pop("state_input")
    assert ModelConfig.from_dict(d).state_input == "token"
    for bell in (True, False):  # and their action loss weighed as their video loss
        d["flow"] = {k: v for k, v in d["flow"].items() if k != "action_bell_weight"} | {"bell_weight": bell}
        assert ModelConfig.from_dict(d).flow.action_bell_weight is bell


# The dense losses' noise gate --------------------------------------------------------------------
def _dense_terms(gate: dict, s_video):
    """The geo and sem terms of one forward at the given video noise levels (samples `keep`)."""
    from unittest import mock

    from model.network import flow

    cfg = small_cfg("geosem", dense=dict(features=8, reassemble_channels=(4, 4, 8, 8), **gate))
    torch.manual_seed(0)
    model = randomize(GeoSemWAM(cfg).double())
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    s_video = torch.tensor(s_video, dtype=torch.float64)
    levels = iter([torch.full((len(s_video),), 0.5, dtype=torch.float64), s_video])  # actions first, then video
    with mock.patch.object(flow, "sample_levels", lambda n, shift, device=None, generator=None: next(levels)):
        torch.manual_seed(0)
        with torch.no_grad():
            out = model(b)
    return float(out["geo"]), float(out["sem"])


def test_the_noise_gate_off_matches_the_ungated_loss_and_zeroes_above_its_threshold():
    s = [0.2, 0.9, 0.95]
    off = _dense_terms({}, s)
    assert off == _dense_terms({"gate": "none"}, s) and min(off) > 0
    threshold = {"gate": "threshold", "gate_threshold": 0.5}
    assert _dense_terms(threshold, [0.6, 0.9, 0.95]) == (0.0, 0.0)  # nothing below the threshold
    gated = _dense_terms(threshold, s)  # only the first sample is supervised
    assert min(gated) > 0 and gated != pytest.approx(off, abs=1e-6)
    # weight 1 - s: at s = 0 every weight is one, so the ungated loss
    assert _dense_terms({"gate": "linear"}, [0.0, 0.0, 0.0]) == pytest.approx(_dense_terms({}, [0.0, 0.0, 0.0]), abs=1e-12)
    assert _dense_terms({"gate": "linear"}, s) != pytest.approx(off, abs=1e-6)


def test_the_gated_batch_mean_keeps_the_supervised_samples_only():
    from model.network.dpt import _weighted_mean

    err = torch.tensor([[1.0, 3.0], [10.0, 10.0], [5.0, 7.0]])  # (B, K) per-frame losses
    mask = torch.tensor([[True, True], [True, True], [True, False]])
    assert float(_weighted_mean(err, mask, None)) == pytest.approx((2.0 + 10.0 + 5.0) / 3)
    assert float(_weighted_mean(err, mask, torch.tensor([1.0, 0.0, 0.0]))) == pytest.approx(2.0)
    assert float(_weighted_mean(err, mask, torch.tensor([0.5, 0.0, 0.5]))) == pytest.approx(3.5)
    assert float(_weighted_mean(err, mask, torch.zeros(3))) == 0.0


def test_real_rope_equals_the_complex_rotation():
    from model.network.layers import apply_rope, apply_rope_real, rope_3d, rope_rotations

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 7, 3, 12, generator=g)
    pos = torch.randint(0, 5, (7, 3), generator=g)
    angles = rope_3d(pos, 12, 10000.0)  # (7, 6)
    rot = rope_rotations(angles, x.dtype)
    # the earlier implementation: unit complex rotations from torch.polar, one complex product
    old = torch.polar(torch.ones_like(angles), angles)[:, None, :]
    ref = torch.view_as_real(torch.view_as_complex(x.unflatten(-1, (-1, 2))) * old).flatten(-2)
    torch.testing.assert_close(apply_rope(x, rot), ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(apply_rope_real(x, rot), apply_rope(x, rot), atol=1e-5, rtol=0)
    assert (apply_rope(x, rot) - x).abs().max() > 0.1  # it does rotate


# Compiled and mixed-precision paths ---------------------------------------------------------------
def _loss_and_grads(model, batch):
    torch.manual_seed(0)
    model.zero_grad(set_to_none=True)
    out = model(batch)
    out["loss"].backward()
    return float(out["loss"]), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.slow
def test_the_compiled_blocks_equal_eager():
    """train.compile (model/training/train.py compile_blocks): the same loss and gradients as eager, from
    the same noise draws (they stay eager). aot_eager captures the forward and backward graphs as
    inductor does (the real-arithmetic RoPE included) without generating code: what the compile
    changes in the step is tested here, inductor's code generation on the policy's graphs
    (test_train_policy.py). Two blocks, the first and the last, which compile to different graphs."""
    import copy

    from model.training.train import compile_blocks

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    cfg = small_cfg("geosem", depth=2, dense=dict(features=8, reassemble_channels=(4, 4)))
    torch.manual_seed(0)
    model = randomize(GeoSemWAM(cfg))
    batch = make_batch(cfg)
    compiled = copy.deepcopy(model)
    compile_blocks(compiled, backend="aot_eager")
    loss, grads = _loss_and_grads(model, batch)
    c_loss, c_grads = _loss_and_grads(compiled, batch)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 2  # both blocks really ran compiled
    # float32 rounding of another summation order: a few units in the last place of the loss
    assert c_loss == pytest.approx(loss, rel=1e-6, abs=1e-6)
    assert grads.keys() == c_grads.keys()
    for name in grads:
        torch.testing.assert_close(c_grads[name], grads[name], atol=1e-5, rtol=1e-4, msg=name)
    assert compiled.state_dict().keys() == model.state_dict().keys()  # checkpoints keep their names


def test_bf16_autocast_runs_and_stays_close_to_float32():
    from model.training.distributed import Dist
    from model.training.train import forward_backward

    cfg = small_cfg("geosem")
    model = randomize(GeoSemWAM(cfg))
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    batch = make_batch(cfg)
    torch.manual_seed(0)
    full = forward_backward(model, opt, batch, Dist())
    torch.manual_seed(0)
    half = forward_backward(model, opt, batch, Dist(), amp="bf16")
    assert half["loss"].dtype == torch.float32
    for k in ("rgb", "geo", "sem", "act", "loss"):
        assert float(half[k]) == pytest.approx(float(full[k]), rel=0.05), k


def test_the_bell_weight_reaches_each_loss_only_where_it_is_on(monkeypatch):
    """flow.bell_weight weighs the video loss, flow.action_bell_weight the action loss; off, a
    sample's loss counts as much at s = 1 (where only the observation can tell the chunk) as anywhere."""
    from model.network import flow

    seen = []
    real = flow.bell_weight

    def spy(s, shift, grid=1000):
        seen.append(s.clone())
        return real(s, shift, grid)

    monkeypatch.setattr(flow, "bell_weight", spy)
    terms = {}
    for video_on, action_on in ((True, False), (False, True), (False, False)):
        cfg = small_cfg("rgb", flow={"bell_weight": video_on, "action_bell_weight": action_on})
        torch.manual_seed(0)
        model = randomize(GeoSemWAM(cfg))
        seen.clear()
        terms[video_on, action_on] = {k: float(v) for k, v in model(make_batch(cfg)).items()}
        assert len(seen) == int(video_on) + int(action_on)
    off = terms[False, False]
    assert terms[True, False]["act"] == off["act"] and terms[True, False]["rgb"] != off["rgb"]
    assert terms[False, True]["rgb"] == off["rgb"] and terms[False, True]["act"] != off["act"]
    assert not small_cfg().flow.action_bell_weight and small_cfg().flow.bell_weight  # the defaults


@pytest.mark.parametrize("where", ["context", "token"])
def test_state_dropout_swaps_in_the_null_embedding_in_training_only(where):
    torch.manual_seed(0)
    cfg = small_cfg("plain", state_input=where, state_dropout=0.5)
    model = GeoSemWAM(cfg)
    embed = model.state_embed
    with torch.no_grad():
        embed.null.normal_()
    state = torch.rand(400, cfg.state_dim) * 2 - 1
    embed.train()
    y = embed(state)
    dropped = (y == embed.null).all(-1)
    assert 0.4 < dropped.float().mean() < 0.6  # about half, each sample on its own
    kept = ~dropped
    torch.testing.assert_close(y[kept], torch.nn.functional.linear(state[kept], embed.weight, embed.bias))
    embed.eval()
    torch.testing.assert_close(embed(state), torch.nn.functional.linear(state, embed.weight, embed.bias))
    # Without dropout the module is the plain linear map, with no extra parameter.
    plain = GeoSemWAM(small_cfg("plain", state_input=where)).state_embed
    assert plain.null is None and sorted(n for n, _ in plain.named_parameters()) == ["bias", "weight"]


def test_state_dropout_is_checked():
    with pytest.raises(ValueError, match="state_dropout"):
        small_cfg(state_dropout=1.0)
    with pytest.raises(ValueError, match="state_dropout"):
        small_cfg(state_input="none", state_dropout=0.3)


@pytest.mark.parametrize("where", ["context", "token"])
def test_state_keys_restrict_what_the_model_reads(where):
    cfg = small_cfg("plain", state_input=where, state_keys=("gripper_opening",))
    assert cfg.state_columns == (7,)  # joint_pos (7) comes first in the state vector
    model = randomize(GeoSemWAM(cfg).double()).eval()
    assert model.state_embed.weight.shape[1] == 1
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in make_batch(cfg).items()}
    lat0, st, tx, tm = inputs(b)
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim, dtype=torch.float64)
    a = model.predict_actions(lat0, st, tx, tm, noise=noise, steps=2)
    other = st.clone()
    other[:, :7] = -other[:, :7]  # another arm pose, the same gripper
    other[:, 8:] = 0.3
    assert torch.equal(a, model.predict_actions(lat0, other, tx, tm, noise=noise, steps=2))
    other[:, 7] = -other[:, 7]  # the gripper read is the one that matters
    assert (a - model.predict_actions(lat0, other, tx, tm, noise=noise, steps=2)).abs().max() > 1e-3
    # all keys (the default) is the full linear map, as in checkpoints written before the option
    full = GeoSemWAM(small_cfg("plain", state_input=where)).state_embed
    assert full.columns is None and full.weight.shape[1] == cfg.state_dim


def test_state_keys_are_checked():
    assert small_cfg().state_columns == tuple(range(small_cfg().state_dim))
    assert small_cfg(state_keys=["ee_pos", "gripper_opening"]).state_columns == (8, 9, 10, 7)
    for bad in (("elbow",), (), ("ee_pos", "ee_pos")):
        with pytest.raises(ValueError, match="state_keys"):
            small_cfg(state_keys=bad)
    with pytest.raises(ValueError, match="state_keys"):
        small_cfg(state_input="none", state_keys=("gripper_opening",))
    # every key in another order is read in that order, not taken for the default
    reordered = small_cfg("plain", state_keys=("ee_rot6d", "ee_pos", "gripper_opening", "joint_pos"))
    assert GeoSemWAM(reordered).state_embed.columns.tolist() == list(reordered.state_columns)


def test_a_future_fraction_leaves_the_action_loss_and_supervises_the_future_of_the_first_samples():
    full = randomize(GeoSemWAM(small_cfg()))
    part = GeoSemWAM(small_cfg(loss=dict(future_fraction=0.5)))
    part.load_state_dict(full.state_dict())
    b = make_batch(cfg := part.config, B=4)

    def losses(model, batch):
        torch.manual_seed(3)
        return model(batch)

    ref, out = losses(full, b), losses(part, b)
    torch.testing.assert_close(out["act"], ref["act"])  # actions never attend to the future frames
    assert all(out[k] > 0 for k in ("rgb", "geo", "sem"))
    # the future-frame losses read samples 0-1 only: the others' future may change freely, sample 0's not
    later = {**b, "latents": b["latents"].clone(), "depth": b["depth"].clone(), "seg": b["seg"].clone()}
    later["latents"][2:, 1:] += 1.0
    later["depth"][2:] += 1.0
    later["seg"][2:] = (later["seg"][2:] + 1) % cfg.num_classes
    first = {**later, "latents": later["latents"].clone(), "depth": later["depth"].clone()}
    first["latents"][:1, 1:] += 1.0
    first["depth"][:1] += 1.0
    same, moved = losses(part, later), losses(part, first)
    for k in ("rgb", "geo", "sem", "act"):
        torch.testing.assert_close(same[k], out[k])
    assert moved["rgb"] != out["rgb"] and moved["geo"] != out["geo"]
    with pytest.raises(ValueError, match="future_fraction"):
        small_cfg(loss=dict(future_fraction=0.0))


def test_the_flop_counter_counts_the_cpus_attention():
    import torch.nn.functional as F
    from torch.utils.flop_counter import sdpa_backward_flop_count

    from model.training.flops import flop_counter

    b, h, sq, sk, d = 2, 3, 5, 7, 8
    q = torch.randn(b, h, sq, d, requires_grad=True)
    k, v = torch.randn(b, h, sk, d, requires_grad=True), torch.randn(b, h, sk, d, requires_grad=True)
    with flop_counter() as fc:
        out = F.scaled_dot_product_attention(q, k, v)
    assert fc.get_total_flops() == 2 * (2 * b * h * sq * sk * d)  # scores, then the weighted values
    with flop_counter() as fc:
        out.backward(torch.ones_like(out))
    assert fc.get_total_flops() == sdpa_backward_flop_count((b, h, sq, d), (b, h, sq, d), (b, h, sk, d), (b, h, sk, d)) > 0
