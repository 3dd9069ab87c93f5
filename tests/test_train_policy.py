"""WAMPolicy on a trained tiny run of a real collected dataset: every checkpoint form, the
observation path equal to the training path, the chunk convention, the aux heads."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from fakes import Ticks
from geosem_common import schema
from geosem_common.policy import Policy
from model.policy import policy as policy_module
from model.training import checkpoint as ckpt
from model.training.distributed import Dist
from model.policy.policy import WAMPolicy
from model.training.runconfig import RunConfig
from model.training.wam_data import prepare_data

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(tiny_run, tiny_dataset):
    """The session's tiny run (tests/conftest.py: 6 steps on 4 collected easy-pick episodes)."""
    return tiny_run[0], tiny_dataset


def observation(path, demo="demo_0", t=3):
    with h5py.File(path) as f:
        g = f["data"][demo]
        obs = {k: g["obs"][k][t] for k in g["obs"]}
        obs["instruction"] = str(g.attrs["instruction"])
        return obs, g["actions"][t]


def test_policy_loads_every_checkpoint_form_and_follows_the_protocol(trained, monkeypatch):
    run_dir, data = trained
    obs, _ = observation(data)
    for path in (run_dir, ckpt.last_step_folder(run_dir), run_dir / "export"):
        policy = WAMPolicy(path)
        assert isinstance(policy, Policy) and policy.last_latency_s is None
        policy.reset()
        clock = Ticks(tick=0.25)
        monkeypatch.setattr(policy_module, "time", clock)
        chunk = policy.act(obs)
        # the whole chunk: how much of it runs is the episode loop's choice
        assert chunk.shape == (policy.chunk_size, schema.ACTION_DIM) == (8, schema.ACTION_DIM)
        assert chunk.dtype == np.float32
        # the latency is the clock's time across the whole call: one reading before, one after
        assert clock.readings == 2 and policy.last_latency_s == 0.25
        monkeypatch.undo()


def test_inference_inputs_equal_the_training_inputs(trained):
    """The policy's latent of a raw observation is the cached training latent of that frame."""
    run_dir, data = trained
    cfg = RunConfig.from_dict(__import__("json").loads((run_dir / "config.json").read_text()))
    wam_data, _, _ = prepare_data(cfg, [data], run_dir, Dist(),
                                    stats=ckpt.load(run_dir).stats, ae=WAMPolicy(run_dir).autoencoder, progress=False)
    policy = WAMPolicy(run_dir)
    obs, _ = observation(data, "demo_1", 5)
    inputs = policy.encode_observation(obs)
    frame = int(wam_data.store.episode_start[1]) + 5
    # mosaics are kept as uint8 in training; that rounding is the only difference
    np.testing.assert_allclose(inputs["latent0"][0].numpy(), wam_data.latents.latents[frame], atol=0.05)
    np.testing.assert_allclose(inputs["state"][0].numpy(), wam_data.stats.normalize_state(wam_data.store.state[frame]),
                               atol=1e-6)


def test_predicted_chunk_is_the_unnormalized_model_output_for_the_same_noise(trained):
    run_dir, data = trained
    policy = WAMPolicy(run_dir)
    obs, _ = observation(data)
    noise = torch.randn(1, 8, schema.ACTION_DIM, generator=torch.Generator().manual_seed(0))
    chunk = policy.predict_chunk(obs, noise=noise)
    inputs = policy.encode_observation(obs)
    raw = policy.model.predict_actions(inputs["latent0"], inputs["state"], inputs["text"], inputs["text_mask"],
                                       noise=noise)[0].numpy()
    np.testing.assert_allclose(chunk, policy.stats.unnormalize_actions(raw), atol=1e-5)
    assert not np.allclose(chunk, policy.predict_chunk(obs, noise=noise * -1))
    # seeded policies repeat themselves
    a, b = WAMPolicy(run_dir, seed=3), WAMPolicy(run_dir, seed=3)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))


@pytest.mark.slow
def test_the_compiled_policy_gives_eager_chunks_for_every_instruction_length(trained):
    """The suite's one inductor test: the policy's own compile options (the C++ wrapper), its code
    generated and run. inductor compiles the tiny run's graphs once, with the instruction's length
    symbolic: instructions of other lengths reuse them. One sampling step, not the default ten:
    the loop is unrolled into the graph, and ten took over two minutes to compile on a fresh cache
    (one: well under one), for the same code."""
    run_dir, data = trained
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    eager, compiled = WAMPolicy(run_dir, steps=1), WAMPolicy(run_dir, steps=1, compile=True)
    assert compiled.compile_s is not None and eager.compile_s is None
    assert compiled.last_latency_s is None  # the compiling call on a blank observation is no chunk
    obs, _ = observation(data)
    for instruction in ("pick up the red cube and put it in the bowl", "pick up the ball", obs["instruction"]):
        obs["instruction"] = instruction
        noise = torch.randn(1, 8, schema.ACTION_DIM)
        np.testing.assert_allclose(compiled.predict_chunk(obs, noise), eager.predict_chunk(obs, noise),
                                   rtol=1e-5, atol=1e-5)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert graphs == 2  # the encoder and the sampling loop, each compiled once


def test_aux_predictions_only_when_the_checkpoint_has_heads(trained):
    run_dir, data = trained
    obs, _ = observation(data)
    full = WAMPolicy(run_dir)
    full.act(obs)
    aux = full.last_aux
    assert full.has_aux and aux["depth"].shape == (2, 16, 32) and aux["seg"].shape == (2, 16, 32)
    assert schema.DEPTH_RANGE[0] <= aux["depth"].min() and aux["depth"].max() <= schema.DEPTH_RANGE[1]
    assert aux["seg"].max() < len(schema.CLASS_NAMES)
    exported = WAMPolicy(run_dir / "export")
    exported.act(obs)
    assert not exported.has_aux and exported.last_aux is None


def test_checkpoint_for_another_layout_is_refused(trained, tmp_path):
    import json
    import shutil

    run_dir, _ = trained
    bad = tmp_path / "bad"
    shutil.copytree(run_dir / "export", bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["layout"]["action_dim"] = 7
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ckpt.CheckpointError, match="another layout: action_dim 7"):
        WAMPolicy(bad)
