"""Validation of the WAM stage on held-out windows: per-branch losses, the sampled chunk's error
against the demonstration, and the heads' depth AbsRel and segmentation accuracy / mIoU.

    metrics = validate(ema_model, data, train_cfg, device)   # {"val_loss": ..., "val_depth_absrel": ...}

The heads are scored as they are trained: on the future latents noised to level DENSE_LEVEL (the
training levels are shifted-uniform, median 0.83; clean latents, s = 0, are almost never
sampled, and there the heads are off their training distribution), with depth AbsRel on valid
pixels (model/probe: strictly inside the clip range), pooled and per camera
(`val_depth_absrel_<camera>`), beside the per-pixel mean-depth prior of the training windows
(`val_depth_prior_absrel_<camera>`, model.probe.depth_prior): a head that does not beat it has not
learnt where things are.
"""

from __future__ import annotations

import numpy as np
import torch

from geosem_common import schema
from model.network import flow
from model.network.dpt import dense_predictions
from model.network.waypoints import YAW_WIDTH, folded_yaw_error
from model.probe.samples import valid_depth
from model.training.wam_data import WAMData, depth_prior_of, to_torch

LOSS_KEYS = ("rgb", "geo", "sem", "act")
DENSE_LEVEL = 0.5  # the video noise level the dense heads are validated at


def loss_terms(out: dict) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.ndim == 0}


@torch.no_grad()
def validate(model, data: WAMData, cfg, device) -> dict:
    """Per-branch losses and the sampled chunk's error against the demonstration on held-out windows.

    Noise is drawn from a fixed generator inside a forked RNG so validation is comparable across
    steps and leaves the training RNG untouched (resume equality depends on it). cfg: the run's
    TrainConfig (val_windows, batch_size, seed).
    """
    starts = data.val_starts(cfg.val_windows)
    if len(starts) == 0:
        return {}
    model.eval()
    sums: dict[str, float] = {}
    pos_err, rot_err, grip_err, grip_acc, n_act = 0.0, 0.0, 0.0, 0.0, 0
    seg_hits = seg_total = 0
    cams = model.config.cameras
    absrel = {c: [0.0, 0] for c in ("all",) + tuple(cams)}
    prior_absrel = {c: [0.0, 0] for c in cams}
    prior = depth_prior_of(data, cfg.seed) if model.dense is not None and data.with_depth else None
    grasp_err, place_err, yaw_err = [], [], []
    n_cls = len(schema.CLASS_NAMES)
    inter, union = np.zeros(n_cls), np.zeros(n_cls)
    # ours: position, rot6d, gripper; Meta-World's: a move, the gripper effort
    suite = schema.SUITES[model.config.suite]
    grip, closed = suite.gripper_action, suite.gripper_closed
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed + 0x7A1)
        for i in range(0, len(starts), cfg.batch_size):
            s = starts[i : i + cfg.batch_size]
            b = to_torch(data.batch(s), device)
            out = model(b)
            for k, v in loss_terms(out).items():
                sums[k] = sums.get(k, 0.0) + v * len(s)
            context = None
            if "film" in b:  # pixel_film_phases: the clause vector of each window's grasp phase
                context = {**model.instruction_context(b["text"], b["text_mask"]), "instruction": b["film"]}
            pred = model.predict_actions(b["latents"][:, 0], b["state"], b["text"], b["text_mask"],
                                         context=context, pixels=b.get("pixels"))  # (B, H, A)
            pred = data.stats.unnormalize_actions(pred.float().cpu().numpy())
            true = data.stats.unnormalize_actions(b["actions"].cpu().numpy())
            m = b["action_mask"].cpu().numpy()  # (B, H)
            pos_err += np.linalg.norm(pred[..., 0:3] - true[..., 0:3], axis=-1)[m].sum()
            rot_err += np.abs(pred[..., 3:grip] - true[..., 3:grip]).mean(-1)[m].sum() if grip > 3 else 0.0
            grip_err += np.abs(pred[..., grip] - true[..., grip])[m].sum()
            grip_acc += ((pred[..., grip] > closed) == (true[..., grip] > closed))[m].sum()
            n_act += int(m.sum())
            if model.waypoints() is not None:
                g, p, y = _waypoint_errors(model, b, data)
                grasp_err.append(g)
                place_err.append(p)
                yaw_err.append(y)
            fut = b["latents"][:, 1:]
            level = torch.full((len(s),), DENSE_LEVEL, device=fut.device, dtype=fut.dtype)
            noisy = flow.interpolate(fut, torch.randn_like(fut), level)
            heads = dense_predictions(model, b["latents"][:, 0], noisy, b["state"], b["text"],
                                      b["text_mask"], pixels=b.get("pixels"), s_video=level)
            fm = b["frame_mask"].cpu().numpy()  # (B, K)
            if "depth" in heads and "depth" in b:
                dp, dt = heads["depth"].float().cpu().numpy()[fm], b["depth"].cpu().numpy()[fm]  # (n, Ho, Wo)
                _add_absrel(absrel, dp, dt, cams)
                if prior is not None:
                    _add_absrel(prior_absrel, np.broadcast_to(prior, dt.shape), dt, cams)
            if "seg" in heads and "seg" in b:
                sp, st = heads["seg"].cpu().numpy()[fm], b["seg"].cpu().numpy()[fm]
                seg_hits += int((sp == st).sum())
                seg_total += st.size
                for c in range(n_cls):
                    inter[c] += np.logical_and(sp == c, st == c).sum()
                    union[c] += np.logical_or(sp == c, st == c).sum()
    model.train()
    n = len(starts)
    metrics = {f"val_{k}": float(v / n) for k, v in sums.items()}
    metrics.update({
        "val_action_pos_err_m": float(pos_err / max(n_act, 1)),
        "val_action_rot6d_err": float(rot_err / max(n_act, 1)),
        "val_action_gripper_err": float(grip_err / max(n_act, 1)),
        "val_action_gripper_acc": float(grip_acc / max(n_act, 1)),
    })
    if grasp_err:
        for name, errs in (("grasp", np.concatenate(grasp_err)), ("place", np.concatenate(place_err))):
            if len(errs):
                metrics[f"val_waypoint_{name}_err_m"] = float(np.median(errs))
        if model.config.pixel_waypoint_yaw and len(yaws := np.concatenate(yaw_err)):
            metrics["val_waypoint_yaw_err_deg"] = float(np.median(yaws))
    for name, (total, count) in absrel.items():
        if count:
            metrics["val_depth_absrel" if name == "all" else f"val_depth_absrel_{name}"] = float(total / count)
    for name, (total, count) in prior_absrel.items():
        if count:
            metrics[f"val_depth_prior_absrel_{name}"] = float(total / count)
    if seg_total:
        present = union > 0
        metrics["val_seg_pixel_acc"] = float(seg_hits / seg_total)
        metrics["val_seg_miou"] = float((inter[present] / union[present]).mean())
    return metrics


def _add_absrel(acc: dict, pred: np.ndarray, gt: np.ndarray, cameras) -> None:
    """Add |d - d*| / d* over the valid pixels of (n, Ho, Wo) maps to acc[camera] (the mosaic's
    width splits evenly among the cameras) and to acc["all"] when it has one."""
    W, n = gt.shape[-1], len(cameras)
    for i, cam in enumerate(cameras):
        d, g = pred[..., i * W // n: (i + 1) * W // n], gt[..., i * W // n: (i + 1) * W // n]
        m = valid_depth(g)
        err = float((np.abs(np.clip(d[m], *schema.DEPTH_RANGE) - g[m]) / g[m]).sum())
        for key in (cam, "all"):
            if key in acc:
                acc[key][0] += err
                acc[key][1] += int(m.sum())


def _waypoint_errors(model, b: dict, data: WAMData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances (m) of the waypoint head's grasp and place positions from the demo's, over the
    windows where each is still ahead, and with pixel_waypoint_yaw the grasp yaw's error (degrees,
    modulo a quarter turn: the angle between the folded pairs, over 4) where the grasp is ahead."""
    pred = model.predict_waypoints(b["pixels"], model.instruction_vector(b["text"], b["text_mask"], b.get("film")), b["state"])
    pred, true = pred.float().cpu().numpy(), b["waypoints"].cpu().numpy()
    half = data.stats.action_center_half()[1][:3]
    dist = np.linalg.norm((pred - true)[:, :6].reshape(-1, 2, 3) * half, axis=-1)  # (B, 2), normalized -> metres
    ahead = b["waypoints_ahead"].cpu().numpy()
    yaw = np.zeros(0)
    if model.config.pixel_waypoint_yaw:
        yaw = folded_yaw_error(pred[:, -YAW_WIDTH:], true[:, -YAW_WIDTH:])[ahead[:, 0]]
    return dist[ahead[:, 0], 0], dist[ahead[:, 1], 1], yaw
