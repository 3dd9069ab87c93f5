"""Image autoencoder: shapes, latent statistics, round trip learning, PSNR."""

import math

import pytest
import torch

from model.autoencoder import ImageAutoencoder, psnr
from model.config import AutoencoderConfig

torch.set_num_threads(1)


def test_shapes_and_range():
    ae = ImageAutoencoder(AutoencoderConfig(latent_channels=4, downsample=4, widths=(8, 16)))
    x = torch.rand(2, 3, 16, 32)
    z = ae.encode(x)
    assert z.shape == (2, 4, 4, 8)
    y = ae.decode(z)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    with pytest.raises(ValueError, match=r"divisible by 4; got \(2, 3, 15, 32\)"):
        ae.encode(torch.rand(2, 3, 15, 32))


def test_latent_stats_normalize():
    ae = ImageAutoencoder(AutoencoderConfig(latent_channels=4, downsample=4, widths=(8, 16)))
    z = torch.randn(64, 4, 4, 4) * torch.tensor([1.0, 2.0, 3.0, 4.0])[:, None, None] + 5.0
    ae.set_latent_stats(z)
    zn = ae.normalize(z)
    torch.testing.assert_close(zn.mean((0, 2, 3)), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(zn.std((0, 2, 3)), torch.ones(4), atol=1e-4, rtol=0)
    torch.testing.assert_close(ae.denormalize(zn), z, atol=1e-4, rtol=0)
    # the stats are buffers: they travel with the state dict
    sd = ae.state_dict()
    fresh = ImageAutoencoder(ae.config)
    fresh.load_state_dict(sd)
    torch.testing.assert_close(fresh.normalize(z), zn)


@pytest.mark.slow
def test_round_trip_learns():
    """A short fit on a few structured images must beat the untrained reconstruction clearly."""
    torch.manual_seed(0)
    ae = ImageAutoencoder(AutoencoderConfig(latent_channels=4, downsample=4, widths=(16, 16)))
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 16), torch.linspace(0, 1, 32), indexing="ij")
    x = torch.stack([torch.stack([xx, yy, (xx * yy) ** (1 + i % 3)]) for i in range(8)])  # (8, 3, 16, 32)
    before = psnr(ae(x).detach(), x)
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    for _ in range(150):
        loss, _ = ae.reconstruction_loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = psnr(ae(x).detach(), x)
    assert after > before + 8 and after > 22, (before, after)


def test_psnr():
    a = torch.zeros(1, 3, 4, 4)
    assert psnr(a, a) == math.inf
    assert abs(psnr(a, a + 0.1) - 20.0) < 1e-4
