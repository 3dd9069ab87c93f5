"""The pathway's waypoint head (ModelConfig.pixel_waypoints): targets read from the demo's own
actions, a loss that reaches the pathway, a head the deployed policy holds only when its
prediction is an input, one name for its tensors whatever the flags (and checkpoints that named
it otherwise still load), and training with it off unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fakes import tiny_config
from model.training import checkpoint as ckpt
from model.training import train as T
from model.policy.policy import WAMPolicy
from model.training.runconfig import RunConfig
from model.network.waypoints import action_reference, normalize_waypoints, waypoint_targets
from model.network.wam import GeoSemWAM
from test_model_wam import make_batch, randomize
from test_pixel_pathway import WIDTHS, config, inputs, predict
from test_train_loop import wam_records

torch.set_num_threads(1)


def _episode(grip: list[float], start: float = 0.0) -> np.ndarray:
    """Actions whose TCP x is start + t (so each waypoint's x names its frame) and gripper `grip`."""
    a = np.zeros((len(grip), 10), np.float32)
    a[:, 0] = start + np.arange(len(grip))
    a[:, 1] = 10.0 * a[:, 0]
    a[:, 9] = grip
    return a


def test_each_frame_gets_the_next_unfinished_grasp_and_its_release():
    # two pick-and-place phases: closed over frames 2-3 and 6-7, open again at 4 and 8
    a = _episode([0, 0, 1, 1, 0, 0, 1, 1, 0, 0])
    # a second episode that grasps at frame 1 and never releases
    b = _episode([0, 1, 1, 1], start=100.0)
    points, ahead = waypoint_targets(np.concatenate([a, b]), np.array([0, 10]), np.array([10, 4]))
    grasp_x, place_x = points[:, 0], points[:, 3]
    np.testing.assert_array_equal(grasp_x[:10], [2, 2, 2, 2, 6, 6, 6, 6, 9, 9])  # after the last release: the end
    np.testing.assert_array_equal(place_x[:10], [4, 4, 4, 4, 8, 8, 8, 8, 9, 9])
    np.testing.assert_array_equal(grasp_x[10:], [101, 101, 101, 101])
    np.testing.assert_array_equal(place_x[10:], [103, 103, 103, 103])  # the episode's last action
    # a grasp point is supervised up to its close, a release up to its opening, nothing after the last
    np.testing.assert_array_equal(ahead[:10, 0], [1, 1, 1, 0, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(ahead[:10, 1], [1, 1, 1, 1, 1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(ahead[10:, 0], [1, 1, 0, 0])
    np.testing.assert_array_equal(ahead[10:, 1], [1, 1, 1, 1])
    np.testing.assert_array_equal(points[:, 1], 10.0 * points[:, 0])  # y comes from the same frame
    n = normalize_waypoints(points, np.full(10, 1.0, np.float32), np.full(10, 2.0, np.float32))
    np.testing.assert_allclose(n[:, 0], (points[:, 0] - 1.0) / 2.0)


def test_the_waypoint_loss_trains_the_pathway_and_needs_the_pathway():
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_waypoints=0.5)
    model = GeoSemWAM(cfg)
    x = inputs(cfg)
    ahead = torch.tensor([[True, True], [False, True]])
    batch = {**make_batch(cfg, B=2), "pixels": x["pixels"], "waypoints": torch.rand(2, 6) * 2 - 1,
             "waypoints_ahead": ahead}
    out = model(batch)
    error = (model.waypoints()(model.pixel_encoder.encode(x["pixels"])[1]) - batch["waypoints"]) ** 2  # (B, 6)
    assert out["way"].item() == pytest.approx(error.view(2, 2, 3).mean(-1)[ahead].mean().item(), rel=1e-6)  # 3 ahead
    # the loss averages the waypoints still ahead: what lies behind changes nothing
    moved = {**batch, "waypoints": batch["waypoints"].clone()}
    moved["waypoints"][1, :3] += 5.0  # sample 1's grasp is behind it
    torch.manual_seed(0)
    model_b = GeoSemWAM(cfg)
    torch.testing.assert_close(model_b.waypoints().loss(model_b.pixel_encoder.encode(x["pixels"])[1],
                                                        moved["waypoints"], ahead),
                               model_b.waypoints().loss(model_b.pixel_encoder.encode(x["pixels"])[1],
                                                        batch["waypoints"], ahead))
    plain = out["loss"] - 0.5 * out["way"]
    torch.testing.assert_close(plain, cfg.loss.rgb * out["rgb"] + cfg.loss.geo * out["geo"] + cfg.loss.sem * out["sem"]
                               + cfg.loss.act * out["act"])
    out["way"].backward()
    assert model.pixel_encoder.encoders[0].features[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="pixel_waypoints needs the pixel pathway"):
        config(pixel_waypoints=1.0)


def test_the_head_learns_the_waypoints_of_a_fixed_batch():
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_waypoints=1.0)
    model = GeoSemWAM(cfg)
    pixels = inputs(cfg, B=8)["pixels"]
    target = torch.rand(8, 6) * 2 - 1
    opt = torch.optim.Adam(model.pixel_encoder.parameters(), 3e-3)  # the head's included
    first = None
    for _ in range(150):
        loss = model.waypoints().loss(model.pixel_encoder.encode(pixels)[1], target, torch.ones(8, 2, dtype=torch.bool))
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * first


def _observation(path) -> dict:
    import h5py

    with h5py.File(path) as f:
        g = f["data"]["demo_0"]
        obs = {k: g["obs"][k][3] for k in g["obs"]}
        obs["instruction"] = str(g.attrs["instruction"])
    return obs


def test_a_run_with_waypoints_logs_them_and_deploys_without_the_head(tiny_dataset, tmp_path):
    run_dir = tmp_path / "run"
    cfg = tiny_config(tiny_dataset, steps=4, ckpt_every=4, ae_steps=4)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), "pixel_widths": WIDTHS, "pixel_waypoints": 1.0})
    T.run(run_dir, cfg, progress=False)
    wam = wam_records(run_dir)
    assert wam and all(r["way"] > 0 for r in wam)
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert any("val_waypoint_grasp_err_m" in r for r in rows)
    from safetensors.torch import load_file

    exported = load_file(run_dir / "export" / "model.safetensors")
    assert not any("waypoint_head." in k for k in exported)  # the deployed model has no head
    policy = WAMPolicy(run_dir / "export")
    assert policy.act(_observation(tiny_dataset)).shape == (policy.chunk_size, 10)
    saved = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    assert saved.model.pixel_waypoints == 1.0
    assert policy.model.waypoints() is not None  # built from the config, unused at inference
    assert not any("waypoint_head." in k for k in policy.model.inference_state_dict())
    assert any(k.startswith("pixel_encoder.waypoint_head.") for k in policy.model.state_dict())


def test_with_pixel_detach_only_the_waypoint_loss_trains_the_keypoints():
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True)
    model = GeoSemWAM(cfg)
    for p in model.parameters():  # past the zero-initialised gates and heads
        p.data.add_(torch.randn_like(p) * 0.05)
    x = inputs(cfg)
    batch = {**make_batch(cfg, B=2), "pixels": x["pixels"], "waypoints": torch.rand(2, 6) * 2 - 1,
             "waypoints_ahead": torch.ones(2, 2, dtype=torch.bool)}
    out = model(batch)
    conv, proj = model.pixel_encoder.encoders[0].features[0].weight, model.pixel_encoder.proj[0].weight
    out["act"].backward(retain_graph=True)
    assert conv.grad is None or conv.grad.abs().sum() == 0  # the action loss stops at the keypoints
    assert proj.grad.abs().sum() > 0  # and still trains how the experts read them
    model.zero_grad()
    out["way"].backward()
    assert conv.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="pixel_detach"):
        config(pixel_widths=WIDTHS, pixel_detach=True)


def test_a_saved_pathway_clip_loads_only_at_its_kept_value_0():
    """train.pathway_clip was measured and not kept: a config that holds it at 0 (every run that
    left it alone) loads, any other value is refused in one sentence, and it is no override."""
    d = RunConfig.defaults([], "geosem", "tiny").to_dict()
    assert RunConfig.from_dict({**d, "train": {**d["train"], "pathway_clip": 0.0}}) == RunConfig.from_dict(d)
    with pytest.raises(Exception, match="sets train.pathway_clip=1.0, an option this version does not have"):
        RunConfig.from_dict({**d, "train": {**d["train"], "pathway_clip": 1.0}})
    from model.training.runconfig import qualify_key

    with pytest.raises(Exception, match="unknown config key 'pathway_clip'"):
        qualify_key("pathway_clip")


def test_pathway_lr_trains_the_pathway_at_its_own_lr_under_the_same_schedule():
    from model.training.runconfig import TrainConfig
    from model.training.schedule import lr_at, make_optimizer

    model = GeoSemWAM(config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True))
    pathway = {id(p) for p in model.pixel_encoder.parameters()}
    plain = make_optimizer(model, TrainConfig(lr=1e-4))
    assert len(plain.param_groups) == 2 and all(g["lr"] == 1e-4 for g in plain.param_groups)
    opt = make_optimizer(model, TrainConfig(lr=1e-4, pathway_lr=2e-3))
    lr_of = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}
    assert sorted(lr_of) == sorted(id(p) for p in model.parameters())  # every parameter once
    assert all(lr_of[i] == (2e-3 if i in pathway else 1e-4) for i in lr_of)
    assert all(lr_of[id(p)] == 2e-3 for p in model.waypoints().parameters())  # the head trains with it
    assert {g["weight_decay"] for g in opt.param_groups if any(id(p) in pathway for p in g["params"])} == {0.0, 0.01}
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_at(s, 100, 0.05))
    for _ in range(10):
        opt.step()
        sched.step()
    ratios = [g["lr"] / (2e-3 if id(g["params"][0]) in pathway else 1e-4) for g in opt.param_groups]
    assert ratios == pytest.approx([lr_at(10, 100, 0.05)] * 4)
    with pytest.raises(ValueError, match="pathway_lr"):
        TrainConfig(pathway_lr=-1.0)
    d = RunConfig.defaults([], "geosem", "tiny").to_dict()
    d["train"]["pathway_lr"] = 1e-3
    with pytest.raises(Exception, match="pathway_lr needs the pixel pathway"):
        RunConfig.from_dict(d)


def test_the_predicted_waypoints_as_an_input_are_deployed_and_cached_like_the_other_tokens():
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True, pixel_waypoint_input=True)
    model = GeoSemWAM(cfg)
    for p in model.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    assert model.waypoints() is model.pixel_encoder.waypoint_head
    assert any(k.startswith("pixel_encoder.waypoint_head.") for k in model.inference_state_dict())
    x = inputs(cfg)
    tokens, keypoints, _, _ = model.pixel_encoder.encode(x["pixels"])
    assert tokens.shape == (2, len(cfg.cameras) + 1, cfg.text_dim)  # one per camera, then the waypoints
    torch.testing.assert_close(tokens[:, -1], model.pixel_encoder.waypoint_proj(model.waypoints()(keypoints)))
    # the cached path (prefill) reads the same tokens as the joint pass
    s = torch.full((2,), 0.7)
    video = x["latent0"][:, None]
    _, xa, emb, _, _ = model._joint(video, None, x["noise"], s, x["state"], x["text"], x["text_mask"], pixels=x["pixels"])
    joint = model.action_head(xa, emb)
    cache, _ = model.prefill(x["latent0"], x["state"], x["text"], x["text_mask"], pixels=x["pixels"])
    torch.testing.assert_close(model.action_velocity(x["noise"], s, cache), joint, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="pixel_waypoint_input"):
        config(pixel_widths=WIDTHS, pixel_waypoint_input=True)


def test_relative_actions_are_offsets_from_the_predicted_waypoint_of_the_phase():
    way = torch.arange(12.0).view(2, 6)
    # the grasp point while the gripper is open, the place point once it has closed
    assert action_reference(way, torch.tensor([1.0, -1.0])).tolist() == [[0, 1, 2], [9, 10, 11]]
    kw = dict(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True, pixel_waypoint_input=True)
    cfg = config(**kw, pixel_relative=True)
    torch.manual_seed(0)
    rel = randomize(GeoSemWAM(cfg), scale=0.05).eval()  # eval: no pixel shift, the pathway is deterministic
    absolute = GeoSemWAM(config(**kw)).eval()
    absolute.load_state_dict(rel.state_dict())  # the option adds no parameter
    x = inputs(cfg)
    x["state"][:, cfg.gripper_column] = torch.tensor([1.0, -1.0])  # one open, one closed
    ref = action_reference(rel.waypoints()(rel.pixel_encoder.encode(x["pixels"])[1]), x["state"][:, cfg.gripper_column])
    # deployed: the same network's chunk with the reference added to the positions, nothing else
    a, r = predict(absolute, x, x["pixels"]), predict(rel, x, x["pixels"])
    torch.testing.assert_close(r[..., :3], a[..., :3] + ref[:, None], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(r[..., 3:], a[..., 3:])
    ia = absolute.imagine(x["latent0"], x["state"], x["text"], x["text_mask"], x["noise"], pixels=x["pixels"], steps=2)
    ir = rel.imagine(x["latent0"], x["state"], x["text"], x["text_mask"], x["noise"], pixels=x["pixels"], steps=2)
    torch.testing.assert_close(ir["actions"][..., :3], ia["actions"][..., :3] + ref[:, None], atol=1e-5, rtol=1e-5)
    # trained: its loss on a chunk is the absolute model's on the chunk less the reference
    b = {**make_batch(cfg, B=2), "state": x["state"], "pixels": x["pixels"],
         "waypoints": torch.zeros(2, 6), "waypoints_ahead": torch.ones(2, 2, dtype=torch.bool)}
    shifted = b["actions"].clone()
    shifted[..., :3] -= ref[:, None].detach()
    torch.manual_seed(1)
    out = rel(b)
    torch.manual_seed(1)
    expected = absolute({**b, "actions": shifted})
    for k in ("act", "rgb", "way"):
        torch.testing.assert_close(out[k], expected[k], atol=1e-6, rtol=1e-5)
    # the reference carries no gradient: the action loss leaves the head alone
    out["act"].backward()
    assert all(p.grad is None for p in rel.waypoints().parameters())
    with pytest.raises(ValueError, match="pixel_relative"):
        config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_relative=True)


def test_film_conditions_the_keypoints_on_the_instruction_and_starts_as_the_unconditioned_pathway():
    kw = dict(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_detach=True, pixel_waypoint_input=True,
              pixel_relative=True)
    torch.manual_seed(0)
    film = randomize(GeoSemWAM(config(**kw, pixel_film=True)), scale=0.05).eval()
    for enc in film.pixel_encoder.encoders:  # FiLM starts at zero: randomize may not touch it here
        enc.film.weight.data.zero_()
        enc.film.bias.data.zero_()
    plain = GeoSemWAM(config(**kw)).eval()
    plain.load_state_dict(film.state_dict(), strict=False)  # everything but the FiLM projections
    x = inputs(film.config)
    other = {**x, "text": x["text"].flip(0)}  # the two samples swap instructions
    vec = film.instruction_vector(x["text"], x["text_mask"])
    torch.testing.assert_close(vec, x["text"].mean(1))
    torch.testing.assert_close(film.predict_waypoints(x["pixels"], vec), plain.predict_waypoints(x["pixels"]))
    torch.testing.assert_close(predict(film, x, x["pixels"]), predict(plain, x, x["pixels"]))
    # trained, the keypoints follow the instruction; the waypoint loss reaches the FiLM projection
    b = {**make_batch(film.config, B=2), "pixels": x["pixels"], "waypoints": torch.rand(2, 6),
         "waypoints_ahead": torch.ones(2, 2, dtype=torch.bool)}
    film.train()(b)["way"].backward()
    assert all(enc.film.weight.grad.abs().sum() > 0 for enc in film.pixel_encoder.encoders)
    film.eval()
    for enc in film.pixel_encoder.encoders:
        enc.film.weight.data.normal_(0.0, 0.05)
    moved = film.predict_waypoints(x["pixels"], film.instruction_vector(other["text"], other["text_mask"]))
    assert not torch.allclose(moved, film.predict_waypoints(x["pixels"], vec))
    # the deployed path conditions on the same vector: its chunk is the joint pass's, with the offset
    s = torch.full((2,), 0.7)
    _, xa, emb, _, _ = film._joint(x["latent0"][:, None], None, x["noise"], s, x["state"], x["text"], x["text_mask"],
                                   pixels=x["pixels"])
    cache, _ = film.prefill(x["latent0"], x["state"], x["text"], x["text_mask"], pixels=x["pixels"])
    torch.testing.assert_close(film.action_velocity(x["noise"], s, cache), film.action_head(xa, emb), atol=1e-5, rtol=1e-5)
    ref = action_reference(film.predict_waypoints(x["pixels"], vec), x["state"][:, film.config.gripper_column])
    torch.testing.assert_close(cache["reference"], ref)
    with pytest.raises(ValueError, match="instruction"):
        film.pixel_encoder.encode(x["pixels"])
    with pytest.raises(ValueError, match="pixel_film"):
        config(pixel_film=True)


HEAD_FLAGS = {
    "training only": dict(pixel_waypoints=1.0),
    "detached": dict(pixel_waypoints=1.0, pixel_detach=True),
    "an input": dict(pixel_waypoints=1.0, pixel_detach=True, pixel_waypoint_input=True),
    "relative": dict(pixel_waypoints=1.0, pixel_detach=True, pixel_waypoint_input=True, pixel_relative=True),
}


def test_the_waypoint_head_has_one_name_whatever_the_flags():
    names = {}
    for label, flags in HEAD_FLAGS.items():
        model = GeoSemWAM(config(pixel_widths=WIDTHS, **flags))
        names[label] = [k for k in model.state_dict() if "waypoint_head." in k]
        deployed = [k for k in model.inference_state_dict() if "waypoint_head." in k]
        assert deployed == (names[label] if flags.get("pixel_waypoint_input") else [])
    assert names["training only"] and all(k.startswith("pixel_encoder.waypoint_head.") for k in names["training only"])
    assert all(n == names["training only"] for n in names.values())


def _earlier_names(state: dict) -> dict:
    """The tensor names of the layout in which the training-only head was the WAM's `waypoint_head`."""
    return {k.replace("pixel_encoder.waypoint_head.", "waypoint_head."): v for k, v in state.items()}


def test_a_checkpoint_that_named_the_training_only_head_otherwise_loads_with_identical_outputs(tiny_dataset, tmp_path):
    from model.network.autoencoder import ImageAutoencoder

    from geosem_common import schema

    cfg = tiny_config(tiny_dataset)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), "pixel_widths": WIDTHS, "pixel_waypoints": 1.0})
    torch.manual_seed(0)
    model = randomize(GeoSemWAM(cfg.model), scale=0.05).eval()
    old = _earlier_names(model.state_dict())
    assert any(k.startswith("waypoint_head.") for k in old) and old.keys() != model.state_dict().keys()
    channels = cfg.model.autoencoder.latent_channels
    stats = {"action_min": [-1.0] * schema.ACTION_DIM, "action_max": [1.0] * schema.ACTION_DIM,
             "state_min": [-1.0] * schema.STATE_DIM, "state_max": [1.0] * schema.STATE_DIM,
             "latent_mean": [0.0] * channels, "latent_std": [1.0] * channels}
    ae = ImageAutoencoder(cfg.model.autoencoder).state_dict()
    folder = ckpt.save_step(tmp_path / "run", 1, cfg.to_dict(), old, ae, stats, {"step": 1, "model": old})
    ckpt._save_folder(tmp_path / "export", cfg.to_dict(), {k: v for k, v in old.items()
                                                           if not k.startswith(("dense.", "waypoint_head."))}, ae, stats)

    loaded = ckpt.load(folder)
    assert sorted(loaded.model) == sorted(model.state_dict())  # this layout's names
    fresh = GeoSemWAM(cfg.model).eval()
    fresh.load_state_dict(loaded.model)  # strict: every tensor has its place
    x = inputs(cfg.model)
    batch = {**make_batch(cfg.model, B=2), "pixels": x["pixels"], "waypoints": torch.rand(2, 6) * 2 - 1,
             "waypoints_ahead": torch.ones(2, 2, dtype=torch.bool)}
    torch.manual_seed(1)
    want = model(batch)
    torch.manual_seed(1)
    got = fresh(batch)
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert torch.equal(predict(fresh, x, x["pixels"]), predict(model, x, x["pixels"]))
    # the earlier step folder and export deploy; a new export drops the head under its name now
    obs = _observation(tiny_dataset)
    chunks = [WAMPolicy(path, seed=0).predict_chunk(obs) for path in (folder, tmp_path / "export")]
    np.testing.assert_array_equal(chunks[0], chunks[1])
    exported = ckpt.load(ckpt.export(folder, tmp_path / "export2", fresh.training_only_prefixes))
    assert not any("waypoint_head." in k for k in exported.model)
    # its optimizer state follows the earlier parameter order: a resume is refused in one sentence
    with pytest.raises(ckpt.CheckpointError, match="cannot be resumed; its checkpoints still load"):
        ckpt.load_training_state(folder)


def test_the_orientation_at_the_place_point_is_a_third_target_ahead_with_it():
    a = _episode([0, 0, 1, 1, 0, 0])
    a[:, 3:9] = np.arange(6)[:, None] + np.arange(6)[None] / 10  # each frame's rot6d names it
    points, ahead = waypoint_targets(a, np.array([0]), np.array([6]))
    rotated, same = waypoint_targets(a, np.array([0]), np.array([6]), rotation=True)
    assert rotated.shape == (6, 12)
    np.testing.assert_array_equal(rotated[:, :6], points)
    np.testing.assert_array_equal(same, ahead)
    np.testing.assert_array_equal(rotated[:4, 6:], np.tile(a[4, 3:9], (4, 1)))  # the release's orientation
    np.testing.assert_array_equal(rotated[4:, 6:], np.tile(a[5, 3:9], (2, 1)))  # after it: the last action's
    centre, half = np.arange(10, dtype=np.float32), np.full(10, 2.0, np.float32)
    n = normalize_waypoints(rotated, centre, half)
    np.testing.assert_allclose(n[:, :6], normalize_waypoints(points, centre, half))
    np.testing.assert_allclose(n[:, 6:], (rotated[:, 6:] - centre[3:9]) / 2.0)
    # the loss: the orientation counts as a third waypoint, weighted with the place point
    from model.network.waypoints import WaypointHead
    target, pred = torch.zeros(2, 12), torch.zeros(2, 12)
    pred[:, 6:] = 1.0
    both = torch.tensor([[True, True], [False, False]])
    assert WaypointHead.prediction_loss(pred, target, both).item() == pytest.approx(1.0 / 3.0)
    assert WaypointHead.prediction_loss(pred[:, :6], target[:, :6], both).item() == 0.0


def test_a_rotation_head_predicts_and_feeds_twelve_coordinates():
    torch.manual_seed(0)
    cfg = config(pixel_widths=WIDTHS, pixel_waypoints=1.0, pixel_waypoint_input=True, pixel_relative=True,
                 pixel_waypoint_rot=True)
    model = randomize(GeoSemWAM(cfg), scale=0.05)
    assert model.pixel_encoder.waypoint_proj.in_features == 12
    pixels = inputs(cfg)["pixels"]
    way = model.predict_waypoints(pixels)
    assert way.shape == (len(pixels), 12)
    batch = {**make_batch(cfg, B=len(pixels)), "pixels": pixels, "waypoints": torch.rand(len(pixels), 12) * 2 - 1,
             "waypoints_ahead": torch.ones(len(pixels), 2, dtype=torch.bool)}
    out = model(batch)
    assert torch.isfinite(out["way"]) and out["way"] > 0
    with pytest.raises(ValueError, match="pixel_waypoint_rot needs pixel_waypoints"):
        config(pixel_widths=WIDTHS, pixel_waypoint_rot=True)


def test_a_run_with_the_orientation_target_trains_and_deploys_its_head(tiny_dataset, tmp_path):
    run_dir = tmp_path / "run"
    cfg = tiny_config(tiny_dataset, steps=2, ckpt_every=2, ae_steps=2)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), "pixel_widths": WIDTHS, "pixel_waypoints": 1.0,
                                           "pixel_waypoint_input": True, "pixel_relative": True,
                                           "pixel_waypoint_rot": True})
    T.run(run_dir, cfg, progress=False)
    assert all(r["way"] > 0 for r in wam_records(run_dir))
    policy = WAMPolicy(run_dir / "export")
    assert policy.model.config.pixel_waypoint_rot
    assert policy.act(_observation(tiny_dataset)).shape == (policy.chunk_size, 10)
    # the head's grasp point in metres is what the training's normalization maps to the head's output
    obs = _observation(tiny_dataset)
    x = policy.encode_observation(obs)
    way = policy.model.predict_waypoints(x["pixels"], x["context"]["instruction"], x["state"])[0, :3].numpy()
    grasp = policy.grasp_point(obs)
    assert grasp.shape == (3,)
    np.testing.assert_allclose(normalize_waypoints(np.tile(grasp, 2), *policy.stats.action_center_half())[:3], way,
                               rtol=1e-5, atol=1e-6)


def test_the_grasp_hold_keeps_the_point_from_where_the_tcp_came_near_until_the_gripper_closes(tiny_dataset, tmp_path):
    run_dir = tmp_path / "run"
    cfg = tiny_config(tiny_dataset, steps=2, ckpt_every=2, ae_steps=2)
    cfg.model = type(cfg.model).from_dict({**cfg.model.to_dict(), "pixel_widths": WIDTHS, "pixel_waypoints": 1.0,
                                           "pixel_waypoint_input": True, "pixel_relative": True})
    T.run(run_dir, cfg, progress=False)
    first, later = _observation(tiny_dataset), _observation(tiny_dataset)
    later["third_rgb"] = np.ascontiguousarray(later["third_rgb"][::-1])  # another picture: another grasp point
    free = WAMPolicy(run_dir / "export")
    own_first, own_later = free.grasp_point(first), free.grasp_point(later)
    assert np.abs(own_first - own_later).max() > 1e-4

    held = WAMPolicy(run_dir / "export", grasp_hold=100.0)  # every TCP is near: held after the first call
    held.act(first)
    np.testing.assert_allclose(held.grasp_point(later), own_first, atol=1e-6)
    chunk = held.act(later)
    assert not np.allclose(chunk, free.act(later), atol=1e-5)  # the experts were given the held point
    closed = {**later, "gripper_opening": np.zeros(1, np.float32)}
    held.act(closed)  # the gripper closes: released, the head again
    np.testing.assert_allclose(held.grasp_point(later), own_later, atol=1e-6)
    held.act(first)
    held.reset()
    np.testing.assert_allclose(held.grasp_point(later), own_later, atol=1e-6)

    never = WAMPolicy(run_dir / "export", grasp_hold=1e-9)  # no TCP that near: the head's point throughout
    never.act(first)
    np.testing.assert_allclose(never.grasp_point(later), own_later, atol=1e-6)
    with pytest.raises(ValueError, match="without compile"):
        WAMPolicy(run_dir / "export", grasp_hold=0.04, compile=True)

    # grasp_hold_from: the point held is the median of the head's points over the approach
    images = (first["third_rgb"], first["third_rgb"][::-1], first["third_rgb"][:, ::-1])
    frames = [{**first, "third_rgb": np.ascontiguousarray(im)} for im in images]
    for frame, off in zip(frames, (0.2, 0.2, 0.0)):  # within 0.5 m of the head's point twice, then within 0.05
        frame["ee_pos"] = (free.grasp_point(frame) + [off, 0.0, 0.0]).astype(np.float32)
    points = np.stack([free.grasp_point(frame) for frame in frames])
    assert np.abs(points[2] - points[:2]).max() > 1e-4
    voted = WAMPolicy(run_dir / "export", grasp_hold=0.05, grasp_hold_from=0.5)
    for frame in frames[:2]:
        voted.act(frame)
        np.testing.assert_allclose(voted.grasp_point(frame), free.grasp_point(frame), atol=1e-6)  # not held yet
    voted.act(frames[2])
    np.testing.assert_allclose(voted.grasp_point(later), np.median(points, axis=0), atol=1e-5)
    at_once = WAMPolicy(run_dir / "export", grasp_hold=0.05)
    for frame in frames:
        at_once.act(frame)
    np.testing.assert_allclose(at_once.grasp_point(later), points[2], atol=1e-6)  # without it: the last point
    voted.act({**frames[2], "gripper_opening": np.zeros(1, np.float32)})  # closed: the votes are dropped too
    voted.act(frames[2])
    np.testing.assert_allclose(voted.grasp_point(later), points[2], atol=1e-6)
    with pytest.raises(ValueError, match="must be beyond a grasp_hold > 0"):
        WAMPolicy(run_dir / "export", grasp_hold=0.05, grasp_hold_from=0.04)
