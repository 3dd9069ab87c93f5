"""Open-loop action error of a trained run, by chunk step, on its training and its held-out demos.

    python bench/action_error.py RUN [--windows 256] [--seed 0] [--first-frames]

Where a policy's chunk goes wrong tells which lever to pull: a large error at chunk step 0 (which
the current state nearly fixes) means the state is not read; an error growing with the step on
held-out demos only means the image does not tell the model where the object is (it memorised
the training demos). Prints mean position error (cm) per step, train and held-out, and the
gripper accuracy; one forward per window, with the sampler's fixed noise. --first-frames takes
each demo's first frame only: the chunk from the home pose, where the reach is decided (an
even spread of windows sits mostly in slow phases, where any guess stays near the pose), and
then also prints how the chunk's last position follows the demo's across layouts: the spread
(standard deviation) of both, the regression slope and the correlation r per axis. r near 0
means the chunk from the home pose does not depend on where the object is: the model samples a
typical reach and the images are ignored there; r high on train only means memorised layouts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.training import checkpoint as ckpt  # noqa: E402
from model.training.distributed import Dist  # noqa: E402
from model.policy.policy import _build_autoencoder, _build_model  # noqa: E402
from model.training.runconfig import RunConfig  # noqa: E402
from model.training.wam_data import prepare_data, to_torch  # noqa: E402


@torch.no_grad()
def chunk_errors(model, data, starts: np.ndarray, batch: int = 64, ends: list | None = None) -> tuple[np.ndarray, float]:
    """(H,) mean position error in metres per chunk step, and the gripper accuracy. `ends`, if
    given, receives (predicted, true) xyz of each window's last valid chunk step."""
    err, n, grip_hits, grip_n = 0.0, 0.0, 0, 0
    gen = torch.Generator().manual_seed(0)
    for i in range(0, len(starts), batch):
        b = to_torch(data.batch(starts[i : i + batch]), "cpu")
        noise = torch.randn(b["actions"].shape, generator=gen)
        pred = model.predict_actions(b["latents"][:, 0], b["state"], b["text"], b["text_mask"], noise=noise,
                                     pixels=b.get("pixels"))
        pred = data.stats.unnormalize_actions(pred.float().numpy())
        true = data.stats.unnormalize_actions(b["actions"].numpy())
        m = b["action_mask"].numpy().astype(np.float64)  # (B, H)
        if ends is not None:
            last = m.shape[1] - 1 - np.argmax(m[:, ::-1] > 0, axis=1)  # (B,)
            rows = np.arange(len(last))
            ends.append((pred[rows, last, :3], true[rows, last, :3]))
        err = err + (np.linalg.norm(pred[..., :3] - true[..., :3], axis=-1) * m).sum(0)
        n = n + m.sum(0)
        hit = (pred[..., 9] > 0.5) == (true[..., 9] > 0.5)
        grip_hits += int((hit * m).sum())
        grip_n += int(m.sum())
    return err / np.maximum(n, 1), grip_hits / max(grip_n, 1)


def reach_fit(ends: list) -> list[tuple[str, float, float, float, float]]:
    """Per axis x, y: (axis, true std, predicted std, slope of predicted on true, correlation r)."""
    pred = np.concatenate([p for p, _ in ends])
    true = np.concatenate([t for _, t in ends])
    out = []
    for d, axis in enumerate("xy"):
        t, p = true[:, d].astype(np.float64), pred[:, d].astype(np.float64)
        slope = float(np.polyfit(t, p, 1)[0]) if t.std() > 0 else float("nan")
        r = float(np.corrcoef(t, p)[0, 1]) if t.std() > 0 and p.std() > 0 else float("nan")
        out.append((axis, float(t.std()), float(p.std()), slope, r))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a run folder (its newest checkpoint) or a checkpoint folder")
    p.add_argument("--windows", type=int, default=256, help="windows per split, evenly spaced")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--first-frames", action="store_true", help="only each demo's first frame (up to --windows)")
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    c = ckpt.load(a.run)
    config = RunConfig.from_dict(c.config)
    model, _ = _build_model(ckpt.model_config(c.config, c.folder), c.model, c.folder)
    model.eval()
    ae = _build_autoencoder(config.model, c.autoencoder, c.folder)
    data, _, _ = prepare_data(config, config.data, None, Dist(), c.stats, ae, progress=False, reuse_stats=True)
    rows, fits = {}, {}
    for split, eps in (("train", data.train_eps), ("held-out", data.val_eps)):
        frames = data.store.episode_start[eps] if a.first_frames else data.store.frames_of(eps)
        starts = frames[np.linspace(0, len(frames) - 1, min(a.windows, len(frames))).astype(np.int64)]
        ends = [] if a.first_frames else None
        rows[split] = chunk_errors(model, data, starts, ends=ends)
        if ends:
            fits[split] = reach_fit(ends)
    H = len(rows["train"][0])
    print(f"{c.folder}: position error (cm) by chunk step, {len(data.train_eps)} train / {len(data.val_eps)} held-out demos")
    print("step      " + " ".join(f"{h:>5d}" for h in range(H)) + "   mean  gripper acc")
    for split, (err, grip) in rows.items():
        print(f"{split:<9} " + " ".join(f"{100 * e:5.1f}" for e in err) + f"  {100 * err.mean():5.2f}  {grip:.3f}")
    if fits:
        print("the chunk's last position across layouts (cm): split, axis, demo spread, predicted spread, slope, r")
        for split, rows_ in fits.items():
            for axis, ts, ps, slope, r in rows_:
                print(f"{split:<9} {axis}  {100 * ts:5.1f}  {100 * ps:5.1f}  {slope:5.2f}  {r:5.2f}")


if __name__ == "__main__":
    main()
