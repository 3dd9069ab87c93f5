"""Does a run's frozen stage-1 latent keep where the object is? Can a small CNN find the object
in the pixels at all? A probe regresses the grasp position from frames of the demos.

    python bench/object_position_probe.py DATA.hdf5 --run RUN [--seconds 120] [--held-out 0.1]
    python bench/object_position_probe.py DATA.hdf5 --net keypoints --first-frames [--shift 2] [--demos 200]

The target of each frame is the demo's TCP xy at its first close command (where the expert
grasps, i.e. the object), for every other frame before that close, or (`--first-frames`) for
each demo's first frame only: the home pose, where the images alone say where the object is.
The split is by episode, so held-out frames show layouts the probe never saw. Each probe trains
for the same wall time. With `--run`, the frozen latent is probed beside the pixels: if it is
far worse, stage 1 loses the object. If both are far worse on held-out layouts than on training
ones, the number of distinct layouts limits localisation.

`--net pool` (default): stride-2 convolutions, average pooling and an MLP. `--net keypoints`:
the pixel pathway's form (model/network/pixel_encoder.py: per camera, stride-2 3x3 convolutions with
GroupNorm and GELU over RGB and coordinates, 32 spatial-softmax keypoints), an MLP on the
keypoints of both cameras: what `pixel_waypoints` trains. `--shift N`: random shifts of up to N
pixels per sample and camera in training (the pathway's `pixel_shift`).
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

from model.training.autoencoder_stage import load_autoencoder  # noqa: E402
from model.network.pixel_encoder import CameraEncoder, random_shift  # noqa: E402
from model.training.runconfig import RunConfig  # noqa: E402


def pre_grasp_frames(path: Path, first_only: bool = False, demos: int | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """(N, 3, H, 2W) float mosaics (third | wrist), (N, 2) grasp xy, (N,) episode index: every
    other frame before the first close, or each demo's first frame; the first `demos` demos."""
    images, targets, episodes = [], [], []
    with h5py.File(path, "r") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[1]))[:demos]
        for e, name in enumerate(names):
            g = f["data"][name]
            actions = g["actions"][:]
            t = int(np.argmax(actions[:, 9] >= 0.5))
            frames = slice(0, 1) if first_only else slice(0, t, 2)
            mosaic = np.concatenate([g["obs/third_rgb"][frames], g["obs/wrist_rgb"][frames]], axis=2)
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


class KeypointProbe(nn.Module):
    """The pixel pathway's per-camera keypoint encoders (model/network/pixel_encoder.py), an MLP on the
    keypoints of both cameras."""

    def __init__(self, cameras: int = 2, widths=(32, 64, 64), keypoints: int = 32):
        super().__init__()
        self.cameras = cameras
        self.encoders = nn.ModuleList(CameraEncoder(tuple(widths), keypoints) for _ in range(cameras))
        self.head = nn.Sequential(nn.Linear(cameras * 2 * keypoints, 128), nn.GELU(), nn.Linear(128, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        views = x.chunk(self.cameras, dim=-1)
        return self.head(torch.cat([enc(v) for enc, v in zip(self.encoders, views)], dim=1))


def fit(x: torch.Tensor, y: torch.Tensor, train: torch.Tensor, seconds: float, downsample: bool,
        keypoints: bool = False, shift: int = 0) -> tuple[nn.Module, int]:
    net = KeypointProbe() if keypoints else probe_net(x.shape[1], downsample)
    opt = torch.optim.AdamW(net.parameters(), 1e-3 if keypoints else 2e-3)
    xs, ys = x[train], y[train]
    t0, steps = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        idx = torch.randint(0, len(xs), (64,))
        inp = xs[idx]
        if shift:  # each camera's image, as the pathway's pixel_shift
            inp = torch.cat([random_shift(v, shift) for v in inp.chunk(2, dim=-1)], dim=-1)
        loss = ((net(inp) - ys[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
    return net.eval(), steps


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, help="a dataset of pick demos (at the run's resolution with --run)")
    p.add_argument("--run", type=Path, help="also probe this run's frozen stage-1 latent (autoencoder.safetensors)")
    p.add_argument("--seconds", type=float, default=120.0, help="training time of each probe")
    p.add_argument("--held-out", type=float, default=0.1, help="share of episodes held out")
    p.add_argument("--net", choices=("pool", "keypoints"), default="pool", help="the pixel probe's network")
    p.add_argument("--first-frames", action="store_true", help="each demo's first frame only (the home pose)")
    p.add_argument("--shift", type=int, default=0, help="random shifts of up to N pixels in training")
    p.add_argument("--demos", type=int, help="the first N demos of the file (default: all)")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    x, y, ep = pre_grasp_frames(a.data, a.first_frames, a.demos)
    probes = []
    if a.run is not None:
        config = RunConfig.from_dict(json.loads((a.run / "config.json").read_text()))
        ae = load_autoencoder(a.run, config.model, "cpu")
        if ae is None:
            sys.exit(f"error: {a.run} has no finished stage 1 (autoencoder.safetensors)")
        if tuple(x.shape[-2:]) != (config.model.image_size[0], 2 * config.model.image_size[1]):
            sys.exit(f"error: {a.data} is at {x.shape[-2]} px; the run's stage 1 was trained at {config.model.image_size[0]}")
        with torch.no_grad():
            z = torch.cat([ae.eval().encode(x[i:i + 256]) for i in range(0, len(x), 256)])
        z = (z - z.mean((0, 2, 3), keepdim=True)) / z.std((0, 2, 3), keepdim=True)
        probes.append(("frozen latent", z, False, False))
    probes.append((f"pixels ({a.net}{f', shift {a.shift}' if a.shift else ''})", x, True, a.net == "keypoints"))
    n_eps = int(ep.max()) + 1
    cut = n_eps - max(1, round(a.held_out * n_eps))
    train, test = torch.from_numpy(ep < cut), torch.from_numpy(ep >= cut)
    mean, std = y[train].mean(0), y[train].std(0)
    target = (y - mean) / std
    kind = "first frames" if a.first_frames else "pre-grasp frames"
    print(f"{len(x)} {kind} of {n_eps} demos ({cut} train, {n_eps - cut} held out); "
          f"pixels {tuple(x.shape[1:])}; {a.seconds:.0f} s per probe")
    baseline = 100 * (y[test] - mean).norm(dim=1)
    print(f"{'predicting the mean':<16} held-out median {baseline.median():.1f} cm")
    for name, inp, down, keypoints in probes:
        shift = a.shift if inp is x else 0
        net, steps = fit(inp, target, train, a.seconds, down, keypoints, shift)
        with torch.no_grad():
            err = {s: 100 * (net(inp[m][:2000]) * std + mean - y[m][:2000]).norm(dim=1) for s, m in
                   (("train", train), ("held-out", test))}
        print(f"{name:<16} {steps} steps: grasp xy error, train median {err['train'].median():.2f} cm, "
              f"held-out median {err['held-out'].median():.2f} cm (mean {err['held-out'].mean():.2f})")


if __name__ == "__main__":
    main()
