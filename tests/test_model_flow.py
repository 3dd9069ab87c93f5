"""Rectified flow helpers."""

import torch

from model.network import flow


def test_shift_moves_mass_to_high_noise():
    u = torch.linspace(0, 1, 101)
    s = flow.shift_levels(u, 5.0)
    assert s[0] == 0 and s[-1] == 1 and (s[1:] > s[:-1]).all()
    assert abs(flow.shift_levels(torch.tensor(0.5), 5.0).item() - 5 / 6) < 1e-6
    torch.manual_seed(0)
    assert flow.sample_levels(20000, 5.0).mean() > 0.7  # vs 0.5 unshifted


def test_interpolation_and_target():
    x, eps = torch.randn(4, 3, 2), torch.randn(4, 3, 2)
    s = torch.tensor([0.0, 0.25, 0.5, 1.0])
    xs = flow.interpolate(x, eps, s)
    torch.testing.assert_close(xs[0], x[0])
    torch.testing.assert_close(xs[3], eps[3])
    # moving from xs along -v by s lands on the data
    torch.testing.assert_close(xs - s[:, None, None] * flow.velocity_target(x, eps), x)


def test_bell_weight_normalized_and_peaked():
    w = flow.bell_weight(flow.shift_levels(torch.linspace(1, 0, 1000, dtype=torch.float64), 5.0), 5.0)
    assert abs(w.mean().item() - 1.0) < 1e-9 and w.min().item() == 0.0
    mid, edge = flow.bell_weight(torch.tensor([0.5, 0.999]), 5.0)
    assert mid > edge


def test_euler_recovers_data_under_the_exact_velocity():
    x0 = torch.randn(3, 5)
    eps = torch.randn(3, 5)
    out = flow.euler_sample(lambda x, s: eps - x0, eps.clone(), steps=7, shift=5.0)
    torch.testing.assert_close(out, x0)
    sched = flow.sample_schedule(10, 5.0)
    assert sched[0] == 1 and sched[-1] == 0 and (sched[1:] < sched[:-1]).all()
