"""Image autoencoder: shapes, latent statistics, round trip learning, PSNR."""

import math

import pytest
import torch

from model.network.autoencoder import ImageAutoencoder, psnr
from model.network.config import AutoencoderConfig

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


def _scenes(n: int, gen: torch.Generator):
    """Grey-green mats with a lighter band (the large structure) and one saturated 3x3 px object."""
    x = torch.empty(n, 3, 32, 32)
    x[:] = torch.tensor([0.36, 0.42, 0.38])[:, None, None]
    x[:, :, 24:] = torch.tensor([0.55, 0.4, 0.27])[:, None, None]  # the table edge
    objects = torch.zeros(n, 1, 32, 32)
    for i in range(n):
        r, c = torch.randint(2, 21, (2,), generator=gen).tolist()
        x[i, :, r : r + 3, c : c + 3] = torch.rand(3, generator=gen)[:, None, None] * 0.8 + 0.1
        objects[i, :, r : r + 3, c : c + 3] = 1.0
    return x, objects


def _object_ratio(weight_gain: float, mode: str) -> float:
    """Train a small AE on synthetic scenes; return object-pixel error / whole-image error."""
    import numpy as np

    from model.training import data as D
    from model.training.autoencoder_stage import Foreground, focused_crops

    gen = torch.Generator().manual_seed(0)
    x, objects = _scenes(96, gen)
    store = D.FrameStore(rgb=(x.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy(), depth=None, seg=None,
                         state=np.zeros((96, 1), np.float32), actions=np.zeros((96, 1), np.float32),
                         episode_start=np.array([0]), episode_length=np.array([96]),
                         episode_instruction=np.array([0]), instructions=[""], episode_names=["s"],
                         cameras=("third",), control_hz=10.0, objects=objects[:, 0].bool().numpy())
    frames = np.arange(96)
    torch.manual_seed(0)
    ae = ImageAutoencoder(AutoencoderConfig(latent_channels=4, downsample=4, widths=(16, 16)))
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    fg = Foreground(store, frames, mode, "cpu")
    xs = torch.from_numpy(store.rgb).permute(0, 3, 1, 2).float() / 255
    for _ in range(250):
        idx = rng.choice(frames, 16)
        xb, m = focused_crops(xs[idx], fg.masks(idx, xs[idx]), 16, 4, 0.75 if weight_gain else 0.0, rng)
        loss, _ = ae.reconstruction_loss(xb, 1.0 + weight_gain * m)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        err = (ae(xs) - xs).abs().mean(1, keepdim=True)
    return float(err[objects.bool()].mean() / err.mean())


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["objects", "median"])
def test_foreground_weighting_keeps_small_objects(mode):
    # the plain loss leaves the 9-pixel objects to blur; the weighted one brings their error
    # towards the rest of the image (the same steps, crops and initialization)
    plain, weighted = _object_ratio(0.0, mode), _object_ratio(20.0, mode)
    assert weighted < 0.6 * plain, (plain, weighted)
