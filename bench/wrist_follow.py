"""Does a triangulating waypoint head's camera image point follow the object, on demo frames?

    python bench/wrist_follow.py RUN DATA.hdf5 [DATA.hdf5 ...] [--camera wrist] [--demos 20] [--shift 6]

For every frame of the first demos whose TCP lies within 10 cm (horizontally) of the grasp still
ahead (the waypoint head's target, model/network/waypoints.py waypoint_targets), binned by that distance: the camera's image point's
error against the grasp's projection (pixels), how far that projection lies from the image centre,
and how far the image point moves when the camera's image is translated by --shift pixels (each
of four directions, the border replicated), as a share of the shift: 1 for a point that follows the
image, 0 for one that ignores it. A point that follows only in part leans toward where the demos
put the object in that view, which holds on the demos' own path and not off it
(docs/history.md, "Where the new mat's grasps drift").
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.network.waypoints import waypoint_targets  # noqa: E402
from model.policy.policy import WAMPolicy  # noqa: E402
from waypoint_drift import image_points, projection  # noqa: E402

BINS = ((0.0, 0.03), (0.03, 0.06), (0.06, 0.10))  # m, the TCP's horizontal distance from the grasp


def translated(image: np.ndarray, dx: int, dy: int) -> np.ndarray:
    shift = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, shift, (image.shape[1], image.shape[0]), borderMode=cv2.BORDER_REPLICATE)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("data", nargs="+")
    ap.add_argument("--camera", default="wrist")
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--shift", type=int, default=6, help="pixels")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    policy = WAMPolicy(args.run, seed=0)
    head = getattr(getattr(policy.model, "pixel_encoder", None), "waypoint_head", None)
    if head is None or head.rays is None:
        raise SystemExit(f"error: {args.run} has no triangulating waypoint head (pixel_waypoint_rays)")
    if args.camera not in policy.cameras:
        raise SystemExit(f"error: {args.run} reads the cameras {list(policy.cameras)}, not {args.camera!r}")
    c = policy.cameras.index(args.camera)
    px = (policy.model_cfg.image_size[0] - 1) / 2  # image coordinates span [-1, 1] over the pixel centres
    for path in args.data:
        rows = {b: [] for b in BINS}
        with h5py.File(path) as f:
            for name in list(f["data"].keys())[: args.demos]:
                g = f["data"][name]
                actions, ee = g["actions"][:], g["obs"]["ee_pos"][:]
                targets, ahead = waypoint_targets(actions, [0], [len(actions)])
                for i in np.flatnonzero(ahead[:, 0]):
                    grasp = targets[i, :3].astype(np.float64)
                    d = float(np.linalg.norm(ee[i, :2] - grasp[:2]))
                    b = next((b for b in BINS if b[0] <= d < b[1]), None)
                    if b is None:
                        continue
                    obs = {k: g["obs"][k][i] for k in g["obs"]}
                    obs["instruction"] = str(g.attrs["instruction"])
                    uv, cameras = image_points(policy, obs)
                    uv, true = uv[0].numpy(), projection(policy, grasp, cameras)[0, c].numpy()
                    follows = []
                    for dx, dy in ((args.shift, 0), (-args.shift, 0), (0, args.shift), (0, -args.shift)):
                        moved = dict(obs)
                        moved[f"{args.camera}_rgb"] = translated(obs[f"{args.camera}_rgb"], dx, dy)
                        axis = 0 if dx else 1
                        follows.append((float(image_points(policy, moved)[0][0, c, axis]) - uv[c, axis]) * px / (dx or dy))
                    rows[b].append((np.linalg.norm(uv[c] - true) * px, np.linalg.norm(true) * px, np.mean(follows)))
        for (lo, hi), v in rows.items():
            if v:
                err, off, follow = np.median(np.array(v), axis=0)
                print(f"{path}, TCP {lo * 100:.0f}-{hi * 100:.0f} cm from the grasp ({len(v)} frames): {args.camera} "
                      f"image point {err:.1f} px off, the grasp {off:.1f} px from the image centre, "
                      f"the point moves {follow:.2f} of a {args.shift} px translation")


if __name__ == "__main__":
    main()
