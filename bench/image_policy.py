"""A plain image flow-matching policy (no world model) on a geosem dataset, and its closed loop.

    python bench/image_policy.py DEMOS.hdf5 --demos 50 --steps 6000 --out RUN   # train (resumable)
    python bench/image_policy.py DEMOS.hdf5 --out RUN --eval 30                  # then the closed loop

The reference point for every World Action Model here: per-camera convolutional encoders give
8 x 8 tokens per camera, which share one self-attention stack with the noisy action chunk
(4 layers, width 128), trained end to end by the flow-matching loss alone, EMA weights at
evaluation. If this policy succeeds on a dataset and the WAM does not, the gap is in the WAM;
if it fails too, it is in the data, the task or the action convention.

Training data are the first `--demos` demos of the file; the next `--val` are held out for the
open-loop error printed at each log line (position error of the sampled chunk, cm), over an even
spread of their windows and over their first frames alone (the reach from the home pose). The closed
loop is `geosem eval`'s: the same seeds, step limit and failure reasons (eval_info.json in RUN/eval).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from tqdm import tqdm  # noqa: E402

from geosem_common import schema  # noqa: E402
from geosem_common.policy import Prebuilt  # noqa: E402
from model.network import flow  # noqa: E402
from model.training.data import WindowSpec, compute_stats, load_frames, window_index  # noqa: E402
from model.training.ema import EMA  # noqa: E402
from model.network.layers import timestep_features  # noqa: E402
from model.network.pixel_encoder import random_shift  # noqa: E402
from model.network.preprocess import observation_mosaic  # noqa: E402


def conv_block(c_in: int, c_out: int) -> nn.Sequential:
    """Stride-2 3x3 conv then a 3x3 conv, GroupNorm + GELU after each: halves the resolution."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, 2, 1), nn.GroupNorm(8, c_out), nn.GELU(),
        nn.Conv2d(c_out, c_out, 3, 1, 1), nn.GroupNorm(8, c_out), nn.GELU(),
    )


class ImageFlowPolicyNet(nn.Module):
    """Velocity of the noisy action chunk given the camera images (and optionally the state)."""

    def __init__(self, n_cameras: int, image_hw: tuple[int, int], action_dim: int, chunk: int,
                 state_dim: int = 0, width: int = 128, depth: int = 4, heads: int = 4,
                 widths: tuple[int, ...] = (32, 64, 128)):
        super().__init__()
        self.n_cameras, self.chunk, self.action_dim, self.width = n_cameras, chunk, action_dim, width
        self.encoders = nn.ModuleList(
            nn.Sequential(*[conv_block(a, b) for a, b in zip((3,) + widths[:-1], widths)], nn.Conv2d(widths[-1], width, 1))
            for _ in range(n_cameras)
        )
        down = 2 ** len(widths)
        n_img = n_cameras * (image_hw[0] // down) * (image_hw[1] // down)
        self.img_pos = nn.Parameter(torch.randn(1, n_img, width) * 0.02)
        self.act_in = nn.Linear(action_dim, width)
        self.act_pos = nn.Parameter(torch.randn(1, chunk, width) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(256, width), nn.SiLU(), nn.Linear(width, width))
        self.state_in = nn.Linear(state_dim, width) if state_dim else None
        layer = nn.TransformerEncoderLayer(width, heads, 4 * width, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, action_dim)

    def image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, n*W) in [0, 1], cameras side by side -> (B, n * h * w, width)."""
        views = images.chunk(self.n_cameras, dim=-1)
        toks = [enc(v * 2 - 1).flatten(2).transpose(1, 2) for enc, v in zip(self.encoders, views)]
        return torch.cat(toks, 1) + self.img_pos

    def forward(self, img_tokens, noisy, t, state=None):
        """img_tokens from image_tokens; noisy (B, H, A); t (B,) in [0, 1] -> velocity (B, H, A)."""
        temb = self.time_mlp(timestep_features(t, 256)).unsqueeze(1)
        x = [img_tokens, temb]
        if self.state_in is not None:
            x.append(self.state_in(state).unsqueeze(1))
        acts = self.act_in(noisy) + self.act_pos + temb
        x = self.blocks(torch.cat(x + [acts], 1))
        return self.head(self.norm(x[:, -self.chunk:]))

    @torch.no_grad()
    def sample(self, images, steps: int = 10, state=None, generator=None) -> torch.Tensor:
        """Euler from noise (t = 1) to data (t = 0) -> normalized chunk (B, H, A)."""
        tokens = self.image_tokens(images)
        noise = torch.randn(images.shape[0], self.chunk, self.action_dim, generator=generator)
        return flow.euler_sample(lambda a, t: self.forward(tokens, a, t, state), noise, steps, shift=1.0)


def windows(store, episodes, chunk: int):
    """Start frames of every window of the episodes and their (chunk,) action indices, clamped at
    the episode's end (padding by the last action)."""
    starts = store.frames_of(episodes)
    return starts, window_index(store, starts, WindowSpec(chunk, 1, 1))["act"]


def shift(images: torch.Tensor, pad: int, n_cameras: int) -> torch.Tensor:
    """Each camera of the mosaic shifted on its own (model.network.pixel_encoder.random_shift, DrQ)."""
    if pad <= 0:
        return images
    return torch.cat([random_shift(v, pad) for v in images.chunk(n_cameras, dim=-1)], -1)


class ImagePolicy:
    """The policy protocol around a trained net: observation -> unnormalized chunk (H, A)."""

    def __init__(self, net, stats, image_hw, cameras, use_state: bool, steps: int = 10):
        self.net, self.stats, self.image_hw, self.cameras = net.eval(), stats, image_hw, cameras
        self.use_state, self.steps, self.gen = use_state, steps, torch.Generator().manual_seed(0)

    def reset(self, seed: int = 0):
        self.gen.manual_seed(int(seed))

    def act(self, obs):
        img = observation_mosaic(obs, self.image_hw, self.cameras)
        state = None
        if self.use_state:
            s = self.stats.normalize_state(schema.state_vector({k: obs[k] for k in schema.STATE_KEYS})[None])
            state = torch.from_numpy(s)
        a = self.net.sample(img, self.steps, state, self.gen)[0].numpy()
        return self.stats.unnormalize_actions(a)


def build(args, store):
    hw = (store.rgb.shape[1], store.rgb.shape[2] // len(store.cameras))
    net = ImageFlowPolicyNet(len(store.cameras), hw, store.actions.shape[1], args.chunk,
                             state_dim=store.state.shape[1] if args.state else 0, width=args.width, depth=args.depth)
    return net, hw


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--out", required=True)
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--val", type=int, default=10)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--shift", type=int, default=0, help="random-shift augmentation (pixels)")
    ap.add_argument("--state", action="store_true", help="also read the robot state")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--eval", type=int, default=0, help="closed-loop episodes on easy-pick base (0: train only)")
    ap.add_argument("--task", default="easy-pick")
    ap.add_argument("--n-action-steps", type=int, default=None)
    ap.add_argument("--train-layouts", type=int, default=0, help="closed loop on the first N training demos' seeds")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    store = load_frames([args.data], load_depth=False, load_seg=False)
    if store.num_episodes < args.demos + args.val:
        sys.exit(f"{args.data} has {store.num_episodes} demos; --demos {args.demos} + --val {args.val} needs more")
    out.mkdir(parents=True, exist_ok=True)
    train_eps, val_eps = np.arange(args.demos), np.arange(args.demos, args.demos + args.val)
    stats = compute_stats(store, train_eps)
    net, hw = build(args, store)
    ema = EMA(net, 0.999)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 500) * 0.5 * (1 + math.cos(math.pi * min(s, args.steps) / args.steps)))
    ckpt, step = out / "policy.pt", 0
    if ckpt.exists():
        blob = torch.load(ckpt, weights_only=False)
        net.load_state_dict(blob["net"]), ema.load_state_dict(blob["ema"]), opt.load_state_dict(blob["opt"])
        sched.load_state_dict(blob["sched"])
        step = blob["step"]
    print(f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f}M parameters; {len(train_eps)} train demos, "
          f"{len(val_eps)} held out; step {step}/{args.steps}", flush=True)

    starts, idx = windows(store, train_eps, args.chunk)
    vstarts, vidx = windows(store, val_eps, args.chunk)
    rgb = torch.from_numpy(store.rgb)
    acts = torch.from_numpy(stats.normalize_actions(store.actions))
    state = torch.from_numpy(stats.normalize_state(store.state))
    half = torch.from_numpy((stats.action_max - stats.action_min) / 2)

    def batch(st, ix, rows):
        img = rgb[st[rows]].permute(0, 3, 1, 2).float() / 255
        return img, acts[ix[rows]], state[st[rows]]

    def val_error(rows) -> float:
        img, a, s = batch(vstarts, vidx, rows)
        pred = ema.model.sample(img, 10, s if args.state else None, torch.Generator().manual_seed(0))
        err = ((pred - a) * half)[..., :3].norm(dim=-1)
        return float(err.mean()) * 100

    # an even spread of held-out windows, and each held-out demo's first frame: the chunk from the
    # home pose, where the reach is decided (an even spread sits mostly in slow phases)
    spread = np.linspace(0, len(vstarts) - 1, min(256, len(vstarts))).astype(int)
    firsts = np.searchsorted(vstarts, store.episode_start[val_eps])

    rng = np.random.default_rng([args.seed, step])
    bar = tqdm(total=args.steps, initial=step, desc="train", dynamic_ncols=True)
    t0, step0, losses = time.time(), step, []
    while step < args.steps:
        net.train()
        rows = rng.integers(0, len(starts), args.batch_size)
        img, a, s = batch(starts, idx, rows)
        img = shift(img, args.shift, len(store.cameras))
        t = flow.sample_levels(len(rows), shift=1.0)
        noise = torch.randn_like(a)
        v = net(net.image_tokens(img), flow.interpolate(a, noise, t), t, s if args.state else None)
        loss = F.mse_loss(v, flow.velocity_target(a, noise))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        ema.update(net)
        step += 1
        losses.append(loss.item())
        bar.update(1)
        if step % 500 == 0 or step == args.steps:
            msg = (f"step {step} loss {np.mean(losses):.4f} val pos err {val_error(spread):.2f} cm "
                   f"(first frames {val_error(firsts):.2f} cm) "
                   f"{(step - step0) * args.batch_size / max(time.time() - t0, 1e-9):.0f} samples/s (this session)")
            tqdm.write(msg)
            losses = []
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"net": net.state_dict(), "ema": ema.state_dict(), "opt": opt.state_dict(),
                        "sched": sched.state_dict(), "step": step, "args": vars(args)}, tmp)
            os.replace(tmp, ckpt)
    bar.close()

    policy = ImagePolicy(ema.model, stats, hw, store.cameras, args.state)
    if args.train_layouts:
        import h5py
        from sim.env import make_env
        from sim.loop import run_loop
        with h5py.File(args.data, "r") as f:
            seeds = [int(f["data"][n.split(":")[1]].attrs["seed"]) for n in store.episode_names[: args.train_layouts]]
        env, ok = make_env(args.task, "base", resolution=hw[0]), 0
        for seed in seeds:
            r = run_loop(env, seed, policy, args.n_action_steps)
            ok += r.success
            print(f"seed {seed}: {'success' if r.success else r.reason}, first close "
                  f"{'-' if r.close_offset is None else f'{100 * r.close_offset:.1f} cm'} from the object", flush=True)
        print(f"succeeded on {ok}/{len(seeds)} training layouts")
    if args.eval:
        from sim.evaluation.config import EvalConfig
        from sim.evaluation.evaluate import evaluate
        cfg = EvalConfig(tasks=(args.task,), scenes=("base",), episodes=args.eval, workers=1,
                         resolution=hw[0], n_action_steps=args.n_action_steps)
        label = f"image-policy-{step}"
        suffix = f"-n{args.n_action_steps}" if args.n_action_steps else ""
        res = evaluate(cfg, {label + suffix: Prebuilt(policy)}, out / f"eval{suffix}")
        print(res.table)
        print(f"episodes and failure reasons: {res.path}")


if __name__ == "__main__":
    main()
