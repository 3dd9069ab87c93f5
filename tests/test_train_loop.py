"""The trainer end to end on tiny configs: losses fall, resume == uninterrupted, bad input, plain."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from fakes import TINY_MODEL, TINY_TRAIN, tiny_config
from test_data_pipeline import write_synthetic

from geosem_common import schema
from model.training import checkpoint as ckpt
from model.training import train as T
from model.training.distributed import Dist
from model.training.runconfig import RunConfig
from model.network.wam import GeoSemWAM
from model.training.wam_data import prepare_data, to_torch

torch.set_num_threads(1)


def wam_records(run_dir, split=None):
    recs = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [r for r in recs if r.get("stage") == "wam" and r.get("split") == split]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("data") / "synth.hdf5", episodes=6, length=14)


@pytest.fixture(scope="module")
def geosem_run(tiny_dataset, tmp_path_factory):
    """A few steps on a real collected dataset (tests/conftest.py: 4 easy-pick episodes)."""
    run_dir = tmp_path_factory.mktemp("runs") / "geosem"
    summary = T.run(run_dir, tiny_config(tiny_dataset, steps=40, val_every=40, ckpt_every=20, ae_steps=40), progress=False)
    return run_dir, summary


@pytest.mark.slow
def test_training_lowers_every_loss_term(geosem_run):
    run_dir, summary = geosem_run
    val = wam_records(run_dir, "val")
    first, last = val[0], val[-1]
    assert first["step"] == 0 and last["step"] == 40
    for term in ("val_rgb", "val_geo", "val_sem", "val_act", "val_loss"):
        assert last[term] < first[term], (term, first[term], last[term])
    # validation reports the sampled chunk's error in metres and the heads' dense metrics
    for key in ("val_action_pos_err_m", "val_action_gripper_err", "val_depth_absrel", "val_seg_pixel_acc",
                "val_seg_miou"):
        assert math.isfinite(last[key])
    recs = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    ae = [r for r in recs if r.get("stage") == "autoencoder" and "loss" in r]
    first_ae, last_ae = np.mean([r["loss"] for r in ae[:5]]), np.mean([r["loss"] for r in ae[-5:]])
    assert last_ae < first_ae and math.isfinite(summary.ae_psnr)
    train = wam_records(run_dir)
    assert [r["step"] for r in train] == list(range(1, 41))
    assert all({"rgb", "geo", "sem", "act", "lr", "samples_per_s"} <= set(r) for r in train)


def test_run_folder_layout_and_stats(tiny_run):
    run_dir, summary = tiny_run
    last = ckpt.last_step_folder(run_dir)
    assert last.name == "step_0000006" and summary.checkpoint == last
    for name in ckpt.REQUIRED + (ckpt.TRAINING_STATE,):
        assert (last / name).is_file()
    stats = json.loads((last / ckpt.STATS).read_text())
    assert len(stats["action_min"]) == schema.ACTION_DIM and len(stats["state_max"]) == schema.STATE_DIM
    assert len(stats["latent_mean"]) == TINY_MODEL["autoencoder"]["latent_channels"]
    assert set(stats["split"]["train"]).isdisjoint(stats["split"]["val"]) and stats["split"]["val"]
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["layout"]["cameras"] == list(schema.CAMERAS) and saved["train"]["steps"] == 6
    # the file says how the 48 px data meets the 32 px network
    assert saved["layout"]["image_resize"] == "downsampled (area) from the data's 48x48 to model.image_size 32x32 per camera"
    assert (run_dir / "export" / ckpt.MODEL).is_file() and not (run_dir / "export" / ckpt.TRAINING_STATE).exists()


@pytest.mark.slow
def test_resumed_run_reproduces_the_uninterrupted_loss_curve(data, tmp_path):
    cfg = tiny_config(data)
    full = T.run(tmp_path / "full", cfg, progress=False)
    T.run(tmp_path / "cut", cfg, progress=False, stop_after=6)
    assert ckpt.last_step_folder(tmp_path / "cut").name == "step_0000006"
    resumed = T.run(tmp_path / "cut", cfg, resume=True, progress=False)
    a = [(r["step"], r["loss"], r["act"], r["rgb"]) for r in wam_records(tmp_path / "full")]
    b = [(r["step"], r["loss"], r["act"], r["rgb"]) for r in wam_records(tmp_path / "cut")]
    assert len(a) == 12 and a == b  # bit-identical: same data order, noise and optimizer state
    fa = ckpt.load(tmp_path / "full" / "checkpoints" / "step_0000012").model
    fb = ckpt.load(tmp_path / "cut" / "checkpoints" / "step_0000012").model
    assert all(torch.equal(fa[k], fb[k]) for k in fa)
    assert resumed.steps == full.steps == 12


@pytest.mark.slow
def test_a_time_limit_stops_at_a_step_boundary_with_a_checkpoint_that_resumes_bit_identically(data, tmp_path,
                                                                                              monkeypatch):
    cfg = tiny_config(data)
    T.run(tmp_path / "full", cfg, progress=False)
    checks = []

    def out_of_time(deadline, dist, device, step, every):  # the clock, read before every step: late before step 5
        checks.append(deadline)
        return len(checks) == 5

    monkeypatch.setattr(T, "_out_of_time", out_of_time)
    cut = T.run(tmp_path / "cut", cfg, progress=False, time_limit_s=60.0)
    assert cut.steps == 4 and cut.export is None and not (tmp_path / "cut" / "export").exists()
    assert ckpt.last_step_folder(tmp_path / "cut").name == "step_0000004"  # between the 6-step checkpoints
    monkeypatch.undo()
    T.run(tmp_path / "cut", cfg, resume=True, progress=False)
    a = [(r["step"], r["loss"]) for r in wam_records(tmp_path / "full")]
    b = [(r["step"], r["loss"]) for r in wam_records(tmp_path / "cut")]
    assert len(a) == 12 and a == b
    fa = ckpt.load(tmp_path / "full" / "export").model
    fb = ckpt.load(tmp_path / "cut" / "export").model
    assert fa.keys() == fb.keys() and all(torch.equal(fa[k], fb[k]) for k in fa)


@pytest.mark.slow
def test_non_finite_loss_stops_naming_the_step_and_keeps_the_last_checkpoint(data, tmp_path, monkeypatch):
    real = T.GeoSemWAM

    class Poisoned(torch.nn.Module):
        """The real network, whose loss turns NaN from the 5th call on."""

        def __init__(self, cfg):
            super().__init__()
            self.inner, self.calls = real(cfg), 0
            self.config = self.inner.config

        @property
        def dense(self):
            return self.inner.dense

        def forward(self, batch):
            out = self.inner(batch)
            self.calls += 1
            if self.calls >= 5 and self.training:
                out = {**out, "loss": out["loss"] * float("nan")}
            return out

        def predict_actions(self, *a, **k):
            return self.inner.predict_actions(*a, **k)

        def predict_dense(self, *a, **k):
            return self.inner.predict_dense(*a, **k)

        def waypoints(self):
            return self.inner.waypoints()

    monkeypatch.setattr(T, "GeoSemWAM", Poisoned)
    run_dir = tmp_path / "nan"
    with pytest.raises(T.NonFiniteLoss, match=r"non-finite at step 4; the last good checkpoint is .*step_0000004"):
        T.run(run_dir, tiny_config(data, ckpt_every=2), progress=False)
    last = ckpt.last_step_folder(run_dir)
    assert last.name == "step_0000004"
    assert all(torch.isfinite(v).all() for v in ckpt.load(last).model.values())


@pytest.mark.slow
def test_geosem_export_has_exactly_the_tensors_of_an_rgb_export(tiny_dataset, geosem_run, tmp_path):
    run_dir, _ = geosem_run
    T.run(tmp_path / "rgb", tiny_config(tiny_dataset, "rgb", steps=2, ckpt_every=2), progress=False)
    geo = ckpt.load(run_dir / "export").model
    rgb = ckpt.load(tmp_path / "rgb" / "export").model
    assert {k: tuple(v.shape) for k, v in geo.items()} == {k: tuple(v.shape) for k, v in rgb.items()}
    # while the geosem step folder still has its heads
    full = ckpt.load(run_dir).model
    assert any(k.startswith("dense.") for k in full) and not any(k.startswith("dense.") for k in geo)


@pytest.mark.slow
def test_plain_computes_no_video_or_aux_loss_and_needs_no_depth(tmp_path):
    path = write_synthetic(tmp_path / "rgb_only.hdf5", episodes=5, depth=False, seg=False)
    with pytest.raises(schema.SchemaError, match="no depth"):
        tiny_config(path, "geosem")
    run_dir = tmp_path / "plain"
    T.run(run_dir, tiny_config(path, "plain", steps=6, ckpt_every=6), progress=False)
    recs = wam_records(run_dir)
    assert len(recs) == 6
    assert all(r["rgb"] == 0.0 and r["geo"] == 0.0 and r["sem"] == 0.0 and r["loss"] == r["act"] > 0 for r in recs)
    sd = ckpt.load(run_dir).model
    assert not any(k.startswith(("dense.", "video_head.")) for k in sd)
    # the trainer never hands the network future-frame targets it could learn from
    saved = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    data = prepare_data(saved, [path], None, Dist(), progress=False)[0]
    assert not data.with_depth and not data.with_seg and data.store.depth is None


def test_plain_loss_does_not_depend_on_future_frames_but_trains_the_video_expert(tmp_path):
    path = write_synthetic(tmp_path / "d.hdf5", episodes=4)
    cfg = tiny_config(path, "plain", ae_steps=0)
    data = prepare_data(cfg, [path], None, Dist(), progress=False)[0]
    wam = GeoSemWAM(cfg.model)
    batch = to_torch(data.batch(np.arange(8)), "cpu")
    # a few steps first: adaLN-Zero gates start at 0, so at initialization no gradient reaches the trunk
    opt = torch.optim.AdamW(wam.parameters(), lr=1e-3)
    for _ in range(3):
        T.forward_backward(wam, opt, batch, Dist())
        opt.step()
    losses = []
    for future in (torch.randn_like(batch["latents"][:, 1:]) * 10, torch.zeros_like(batch["latents"][:, 1:])):
        batch["latents"][:, 1:] = future
        torch.manual_seed(0)
        wam.zero_grad()
        out = wam(batch)
        out["loss"].backward()
        losses.append(out["loss"].detach())
    assert torch.equal(losses[0], losses[1])  # the future frames never enter the network
    grads = {n: p.grad for n, p in wam.named_parameters() if p.grad is not None}
    # the video expert still learns, through the action objective alone
    assert grads["patch_embed.weight"].abs().sum() > 0
    assert any(n.startswith("blocks.0.video.") and g.abs().sum() > 0 for n, g in grads.items())


@pytest.fixture(scope="module")
def rgb_run(data, tmp_path_factory):
    """A 2-step rgb run whose stage 1 the next runs reuse (`--autoencoder RUN`)."""
    run_dir = tmp_path_factory.mktemp("rgb") / "rgb"
    T.run(run_dir, tiny_config(data, "rgb", steps=2, ckpt_every=2), progress=False)
    return run_dir


def test_a_reused_autoencoder_gives_bit_identical_latents(data, rgb_run, tmp_path):
    """`--autoencoder RUN`: stage 1 of another run, with its latent statistics, not a new one."""
    first = rgb_run
    second = tmp_path / "geosem"
    T.run(second, tiny_config(data, "geosem", steps=2, ckpt_every=2, ae_steps=0, autoencoder_from=str(first)),
          progress=False)
    a, b = (np.load(r / "cache" / "latents.npy") for r in (first, second))
    assert np.array_equal(a, b)
    from safetensors.torch import load_file

    wa, wb = (load_file(str(r / "autoencoder.safetensors")) for r in (first, second))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    recs = [json.loads(line) for line in (second / "metrics.jsonl").read_text().splitlines()]
    assert {"stage": "autoencoder", "reused": str(first)} in [{k: r[k] for k in r if k != "elapsed_s"} for r in recs]
    assert not any(r.get("stage") == "autoencoder" and "loss" in r for r in recs)  # no stage 1 was trained
    # a resume keeps the reused statistics
    T.run(second, tiny_config(data, "geosem", steps=4, ckpt_every=2, ae_steps=0, autoencoder_from=str(first)),
          resume=True, progress=False)
    assert np.array_equal(a, np.load(second / "cache" / "latents.npy"))


def test_an_autoencoder_for_other_images_is_refused(data, rgb_run, tmp_path):
    from model.training.overrides import ConfigError

    other = tiny_config(data, "rgb", steps=1, autoencoder_from=str(rgb_run))
    other.model.image_size = (48, 48)
    with pytest.raises(ConfigError, match=r"trained with image_size \[32, 32\], but this run has \[48, 48\]"):
        T.run(tmp_path / "other", other, progress=False)
    missing = tiny_config(data, "rgb", steps=1, autoencoder_from=str(tmp_path / "nothing"))
    with pytest.raises(ConfigError, match="has no autoencoder.safetensors"):
        T.run(tmp_path / "other2", missing, progress=False)


def test_a_resume_before_the_first_checkpoint_repeats_no_metrics_record(data, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    cfg = tiny_config(data, steps=4, ckpt_every=100, ae_steps=2)
    T.run(run_dir, cfg, progress=False, stop_after=2)
    # as if killed before the first save: no checkpoint, a half-written save, a line cut short
    shutil.rmtree(run_dir / "checkpoints")
    (run_dir / "checkpoints" / "step_0000002.partial").mkdir(parents=True)
    with open(run_dir / "metrics.jsonl", "a") as f:
        f.write('{"stage": "wam", "st')
    T.run(run_dir, cfg, resume=True, progress=False)
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]  # every line parses
    keys = [(r["stage"], r.get("split"), r.get("step")) for r in recs]
    assert len(keys) == len(set(keys)), keys
    assert [r["step"] for r in wam_records(run_dir)] == [1, 2, 3, 4]
    assert not list((run_dir / "checkpoints").glob("*.partial"))
    # the weights are as readable as the JSON beside them
    last = ckpt.last_step_folder(run_dir)
    modes = {p.name: p.stat().st_mode & 0o777 for p in [*last.iterdir(), run_dir / "autoencoder.safetensors"]}
    assert modes[ckpt.MODEL] == modes[ckpt.CONFIG] == modes["autoencoder.safetensors"], modes


@pytest.mark.slow
def test_a_longer_run_after_resume_stretches_the_cosine_of_every_optimizer_group(data, tmp_path):
    from model.training.schedule import lr_at

    T.run(tmp_path / "run", tiny_config(data), progress=False, stop_after=6)
    T.run(tmp_path / "run", tiny_config(data, steps=24), resume=True, progress=False)
    recs = wam_records(tmp_path / "run")
    assert [r["step"] for r in recs] == list(range(1, 25))
    # the logged lr is the one for the next step: the preset's lr times the schedule over the new total
    for r in recs[6:]:
        assert r["lr"] == pytest.approx(TINY_TRAIN["lr"] * lr_at(r["step"], 24, 0.05))
    # every group, not only the first (over the old total of 12 steps the lr would be 0 by now)
    state = ckpt.load_training_state(tmp_path / "run" / "checkpoints" / "step_0000018")
    groups = state["optimizer"]["param_groups"]
    assert state["step"] == 18 and len(groups) == 2
    assert [g["lr"] for g in groups] == pytest.approx([TINY_TRAIN["lr"] * lr_at(18, 24, 0.05)] * 2)
