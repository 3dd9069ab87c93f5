"""bench/image_policy.py: the plain image flow policy every World Action Model is compared with."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent.parent / "bench"))

import image_policy as IP  # noqa: E402


def test_tokens_carry_their_image_position():
    """The same patch at two places of the image gives different tokens (learnt positions), and
    the velocity depends on the image: the policy can read where an object is."""
    torch.manual_seed(0)
    net = IP.ImageFlowPolicyNet(2, (48, 48), 10, 16).eval()
    img = torch.zeros(2, 3, 48, 96)
    img[0, :, 4:12, 4:12] = 1.0  # a bright square, top left of the first camera
    img[1, :, 30:38, 30:38] = 1.0  # the same square elsewhere
    tokens = net.image_tokens(img)
    assert tokens.shape == (2, 2 * 6 * 6, 128)
    noisy, t = torch.zeros(2, 16, 10), torch.full((2,), 0.5)
    v = net(tokens, noisy, t)
    assert v.shape == (2, 16, 10)
    assert not torch.allclose(v[0], v[1], atol=1e-4)


def test_sampling_replays_with_the_episode_seed(tiny_dataset):
    from model.training.data import compute_stats, load_frames

    store = load_frames([tiny_dataset], load_depth=False, load_seg=False)
    stats = compute_stats(store, np.arange(store.num_episodes))
    net = IP.ImageFlowPolicyNet(2, (48, 48), 10, 16)
    policy = IP.ImagePolicy(net, stats, (48, 48), store.cameras, use_state=False, steps=3)
    obs = {"third_rgb": store.rgb[0, :, :48], "wrist_rgb": store.rgb[0, :, 48:]}
    policy.reset(seed=7)
    a = policy.act(obs)
    policy.reset(seed=7)
    b = policy.act(obs)
    policy.reset(seed=8)
    c = policy.act(obs)
    assert a.shape == (16, 10) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_trains_resumes_and_refuses_too_few_demos(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = [str(tiny_dataset), "--out", str(out), "--demos", "3", "--val", "1", "--batch-size", "4",
            "--width", "32", "--depth", "1", "--threads", "1"]
    IP.main(args + ["--steps", "2"])
    first = torch.load(out / "policy.pt", weights_only=False)
    assert first["step"] == 2
    IP.main(args + ["--steps", "3"])
    second = torch.load(out / "policy.pt", weights_only=False)
    assert second["step"] == 3
    log = capsys.readouterr().out
    assert "step 2/3" in log  # resumed, not restarted
    assert re.search(r"step 3 loss [\d.]+ val pos err [\d.]+ cm \(first frames [\d.]+ cm\)", log)
    with pytest.raises(SystemExit, match="has 4 demos"):
        IP.main([str(tiny_dataset), "--out", str(tmp_path / "other"), "--demos", "4", "--val", "1"])
    assert not (tmp_path / "other").exists()


def test_state_input_and_shift_train(tiny_dataset, tmp_path):
    IP.main([str(tiny_dataset), "--out", str(tmp_path / "run"), "--demos", "3", "--val", "1", "--batch-size", "4",
             "--width", "32", "--depth", "1", "--threads", "1", "--steps", "1", "--state", "--shift", "2"])
    blob = torch.load(tmp_path / "run" / "policy.pt", weights_only=False)
    assert "state_in.weight" in blob["net"]
