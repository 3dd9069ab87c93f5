"""Frozen MiniLM text encoder: shapes, masks, cache."""

import pytest
import torch

from model.network.text import HIDDEN_SIZE, TextEncoder

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def encoder():
    return TextEncoder()


def test_states_mask_and_cache(encoder):
    a, b = "pick up the red cube", "put the small ball into the blue bowl on the left"
    states, mask = encoder([a, b, a])
    assert states.shape[0] == 3 and states.shape[2] == HIDDEN_SIZE == encoder.dim
    assert mask.dtype == torch.bool and mask[1].sum() > mask[0].sum()
    assert torch.equal(states[0], states[2]) and torch.equal(mask[0], mask[2])
    assert (states[0][~mask[0]] == 0).all()  # padding is zero
    assert encoder.cache_size == 2
    # a cached string gives exactly what a fresh encoding of it gives, and nothing is re-encoded
    calls = []
    orig = encoder.model.forward
    encoder.model.forward = lambda *x, **k: calls.append(1) or orig(*x, **k)
    try:
        again, _ = encoder([a])
    finally:
        encoder.model.forward = orig
    assert calls == [] and torch.equal(again[0, : mask[0].sum()], states[0, : mask[0].sum()])


def test_different_instructions_differ_and_weights_are_frozen(encoder):
    s, m = encoder(["pick up the cube", "pick up the ball"])
    n = int(min(m[0].sum(), m[1].sum()))
    assert (s[0, :n] - s[1, :n]).abs().max() > 0.1
    assert not any(p.requires_grad for p in encoder.model.parameters())


def test_missing_model_dir_is_reported():
    with pytest.raises(FileNotFoundError, match="does not exist"):
        TextEncoder("/nonexistent/minilm")
