"""Does a run's frozen stage-1 latent keep where the object is? A small CNN regresses the grasp
position from pre-grasp frames, once from the latent and once from the raw pixels.

    python bench/object_position_probe.py RUN DATA.hdf5 [--seconds 120] [--held-out 0.1]

The target of each frame is the demo's TCP xy at its first close command (where the expert
grasps, i.e. the object), for every other frame before that close. The split is by episode, so
held-out frames show layouts the probe never saw. Each probe trains for the same wall time. The
printed medians compare the two inputs: if the latent is far worse than the pixels, stage 1
loses the object; if both are far worse on held-out layouts than on training ones, the number
of distinct layouts limits localisation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.autoencoder_stage import load_autoencoder  # noqa: E402
from model.runconfig import RunConfig  # noqa: E402


def pre_grasp_frames(path: Path) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """(N, 3, H, 2W) float mosaics (third | wrist), (N, 2) grasp xy, (N,) episode index."""
    images, targets, episodes = [], [], []
    with h5py.File(path, "r") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[1]))
        for e, name in enumerate(names):
            g = f["data"][name]
            actions = g["actions"][:]
            t = int(np.argmax(actions[:, 9] >= 0.5))
            mosaic = np.concatenate([g["obs/third_rgb"][:t:2], g["obs/wrist_rgb"][:t:2]], axis=2)
            images.append(mosaic)
            targets += [actions[t, :2]] * len(mosaic)
            episodes += [e] * len(mosaic)
    x = torch.from_numpy(np.concatenate(images)).permute(0, 3, 1, 2).float() / 255
    return x, torch.tensor(np.array(targets)), np.array(episodes)


def probe_net(channels: int, downsample: bool) -> nn.Sequential:
    """Four stride-2 convs for pixels, two convs (one stride 2) for a latent, then a small MLP."""
    layers, c = [], channels
    widths = [32, 64, 64, 64] if downsample else [32, 64]
    for i, w in enumerate(widths):
        layers += [nn.Conv2d(c, w, 3, 2 if (downsample or i == 0) else 1, 1), nn.GELU()]
        c = w
    return nn.Sequential(*layers, nn.AdaptiveAvgPool2d((2, 4)), nn.Flatten(), nn.Linear(c * 8, 128), nn.GELU(),
                         nn.Linear(128, 2))


def fit(x: torch.Tensor, y: torch.Tensor, train: torch.Tensor, seconds: float, downsample: bool) -> tuple[nn.Module, int]:
    net = probe_net(x.shape[1], downsample)
    opt = torch.optim.AdamW(net.parameters(), 2e-3)
    xs, ys = x[train], y[train]
    t0, steps = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        idx = torch.randint(0, len(xs), (64,))
        loss = ((net(xs[idx]) - ys[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
    return net.eval(), steps


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a run folder with a finished stage 1 (autoencoder.safetensors)")
    p.add_argument("data", type=Path, help="a dataset of pick demos at the run's resolution")
    p.add_argument("--seconds", type=float, default=120.0, help="training time of each probe")
    p.add_argument("--held-out", type=float, default=0.1, help="share of episodes held out")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    config = RunConfig.from_dict(json.loads((a.run / "config.json").read_text()))
    ae = load_autoencoder(a.run, config.model, "cpu")
    if ae is None:
        sys.exit(f"error: {a.run} has no finished stage 1 (autoencoder.safetensors)")
    x, y, ep = pre_grasp_frames(a.data)
    if tuple(x.shape[-2:]) != (config.model.image_size[0], 2 * config.model.image_size[1]):
        sys.exit(f"error: {a.data} is at {x.shape[-2]} px; the run's stage 1 was trained at {config.model.image_size[0]}")
    with torch.no_grad():
        z = torch.cat([ae.eval().encode(x[i:i + 256]) for i in range(0, len(x), 256)])
    z = (z - z.mean((0, 2, 3), keepdim=True)) / z.std((0, 2, 3), keepdim=True)
    n_eps = int(ep.max()) + 1
    cut = n_eps - max(1, round(a.held_out * n_eps))
    train, test = torch.from_numpy(ep < cut), torch.from_numpy(ep >= cut)
    mean, std = y[train].mean(0), y[train].std(0)
    target = (y - mean) / std
    print(f"{len(x)} pre-grasp frames of {n_eps} demos ({cut} train, {n_eps - cut} held out); "
          f"pixels {tuple(x.shape[1:])}, latent {tuple(z.shape[1:])}; {a.seconds:.0f} s per probe")
    baseline = 100 * (y[test] - mean).norm(dim=1)
    print(f"{'predicting the mean':<16} held-out median {baseline.median():.1f} cm")
    for name, inp, down in (("frozen latent", z, False), ("pixels", x, True)):
        net, steps = fit(inp, target, train, a.seconds, down)
        with torch.no_grad():
            err = {s: 100 * (net(inp[m][:2000]) * std + mean - y[m][:2000]).norm(dim=1) for s, m in
                   (("train", train), ("held-out", test))}
        print(f"{name:<16} {steps} steps: grasp xy error, train median {err['train'].median():.1f} cm, "
              f"held-out median {err['held-out'].median():.1f} cm (mean {err['held-out'].mean():.1f})")


if __name__ == "__main__":
    main()
