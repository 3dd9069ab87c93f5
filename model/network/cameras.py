"""Calibrated cameras in the action normalization's frame, and rays through them (ours).

    calib = calibration_from_dataset("data.hdf5", ("third", "wrist"), (64, 64))   # mounts, intrinsics
    rig = CameraRig(2, S, cfg.tcp_columns); rig.calibrate(**calib, state_center=..., ...)
    cams = rig(state)                       # (B, n, 3, 4) [M | o] for each normalized state
    uv, front = project(points, cams)       # (B, n, P, 2) image coordinates, (B, n, P) in front
    points = triangulate(uv, cams)          # (B, P, 3): where the rays meet

The pixel pathway's keypoints live in image coordinates: x and y in [-1, 1] from the first pixel
centre to the last (model/network/pixel_encoder.py, SpatialSoftmax). A waypoint seen at (x, y) in
one camera lies on that camera's ray through (x, y); seen in two cameras, it lies where the two
rays meet. That point follows the object wherever it stands, at any height, on any table: the
geometry extrapolates where a regression from keypoints to positions, fitted on one table height,
cannot.

A camera is given as one (3, 4) matrix [M | o] in the frame the waypoints are regressed in, the
action normalization's [-1, 1] per position axis (model/training/data.py NormStats):
o = (c - center) / half is its centre, and M = diag(1 / half) R A maps an image coordinate
(x, y, 1) to the direction of its ray, R the camera-to-base rotation (OpenCV axes: x right, y
down, z forward) and A the intrinsics in image coordinates. A point p then projects to
M^-1 (p - o), divided by its third component. The calibration is what a real robot has: the
fixed camera's pose and the wrist camera's mount on the TCP, measured once from a dataset's
recorded extrinsics and TCP poses (`calibration_from_dataset`), the intrinsics the dataset
records, and per frame the TCP pose of the robot state (`CameraRig`).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import torch

from geosem_common.schema import episode_names

# A point counts as in front of a camera (`project`) when it lies this far along the optical axis
# (normalized units, as M^-1 gives them); nearer or behind, its image coordinates mean nothing.
MIN_DEPTH = 1e-3


def pixel_intrinsics(K: np.ndarray, source_hw: tuple[int, int], target_hw: tuple[int, int]) -> np.ndarray:
    """(3, 3) A: image coordinates (x, y, 1) in [-1, 1] of an image resized from source_hw to
    target_hw -> the camera-frame direction (X / Z, Y / Z, 1). K: the pixel intrinsics at
    source_hw (pixel centres at integer coordinates)."""
    (sh, sw), (th, tw) = source_hw, target_hw
    fx, fy = K[0, 0] * tw / sw, K[1, 1] * th / sh
    cx, cy = (K[0, 2] + 0.5) * tw / sw - 0.5, (K[1, 2] + 0.5) * th / sh - 0.5
    # pixel u = (x + 1) (W - 1) / 2, and X / Z = (u - cx) / fx
    return np.array([[(tw - 1) / (2 * fx), 0.0, ((tw - 1) / 2 - cx) / fx],
                     [0.0, (th - 1) / (2 * fy), ((th - 1) / 2 - cy) / fy],
                     [0.0, 0.0, 1.0]], np.float64)


def project(points: torch.Tensor, cameras: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, P, 3) normalized points, (B, n, 3, 4) cameras -> (B, n, P, 2) image coordinates and
    (B, n, P) bool whether each point lies in front of the camera."""
    M, o = cameras[..., :3].double(), cameras[..., 3].double()  # (B, n, 3, 3), (B, n, 3)
    rel = points.double()[:, None] - o[:, :, None]  # (B, n, P, 3)
    local = torch.linalg.solve(M[:, :, None], rel[..., None])[..., 0]  # (B, n, P, 3): (x Z, y Z, Z)
    depth = local[..., 2]
    front = depth > MIN_DEPTH
    uv = local[..., :2] / torch.where(front, depth, torch.ones_like(depth))[..., None]
    return uv.to(points.dtype), front


def triangulate(uv: torch.Tensor, cameras: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """(B, n, P, 2) image coordinates of P points in each of n >= 2 cameras, (B, n, 3, 4) cameras
    -> (B, P, 3) the points nearest to all n rays in the least-squares sense (the normalized
    frame's distances), differentiable in uv."""
    M, o = cameras[..., :3], cameras[..., 3]  # (B, n, 3, 3), (B, n, 3)
    ones = torch.ones_like(uv[..., :1])
    d = torch.einsum("bnij,bnpj->bnpi", M.to(uv.dtype), torch.cat([uv, ones], dim=-1)).double()  # (B, n, P, 3)
    d = d / d.norm(dim=-1, keepdim=True)
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    proj = eye - d[..., :, None] * d[..., None, :]  # (B, n, P, 3, 3): removes the component along the ray
    A = proj.sum(1) + eps * eye  # (B, P, 3, 3)
    b = torch.einsum("bnpij,bnj->bpi", proj, o.double())  # (B, P, 3)
    return torch.linalg.solve(A, b).to(uv.dtype)


def rot6d_matrix(r6: torch.Tensor) -> torch.Tensor:
    """(..., 6) the first two columns of a rotation, column-major (schema ee_rot6d) -> (..., 3, 3),
    by Gram-Schmidt (as sim.robot.rot6d_to_matrix)."""
    a, b = r6[..., :3], r6[..., 3:6]
    x = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.stack([x, y, torch.linalg.cross(x, y)], dim=-1)


def calibration_from_dataset(path, cameras: tuple[str, ...], image_hw: tuple[int, int], episode: str | None = None
                             ) -> dict[str, np.ndarray]:
    """A dataset's camera calibration, as CameraRig.calibrate takes it: per camera its mount
    (4, 4) (the camera-to-base transform of a fixed camera, or the camera-to-TCP transform of one
    that rides on the arm), whether it rides on the arm, and its `pixel_intrinsics` at image_hw.
    Read from the first episode's recorded extrinsics and TCP poses (schema.py); a camera that
    is neither fixed nor rigid on the TCP is a ValueError."""
    with h5py.File(path, "r") as f:
        data = f["data"]
        K, res = json.loads(data.attrs["intrinsics"]), tuple(json.loads(data.attrs["resolution"]))
        obs = data[episode or episode_names(data)[0]]["obs"]
        tcp = np.tile(np.eye(4), (len(obs["ee_pos"]), 1, 1))
        tcp[:, :3, :3] = rot6d_matrix(torch.from_numpy(np.asarray(obs["ee_rot6d"][()], np.float64))).numpy()
        tcp[:, :3, 3] = obs["ee_pos"][()]
        mounts, on_arm = [], []
        for cam in cameras:
            T = np.asarray(obs[f"{cam}_extrinsics"][()], np.float64)  # (T, 4, 4) camera-to-base
            rel = np.linalg.inv(tcp) @ T  # camera-to-TCP
            fixed, rigid = np.abs(T - T[0]).max(), np.abs(rel - rel[0]).max()
            if min(fixed, rigid) > 1e-4:
                raise ValueError(f"{path}: camera {cam!r} is neither fixed nor rigid on the arm "
                                 f"(moves {fixed:.3g} / {rigid:.3g}); its rays cannot be calibrated")
            on_arm.append(rigid < fixed)
            mounts.append(rel[0] if rigid < fixed else T[0])
    return {"mount": np.stack(mounts), "on_arm": np.asarray(on_arm),
            "intrinsics": np.stack([pixel_intrinsics(np.asarray(K[c]), res, image_hw) for c in cameras])}


class CameraRig(torch.nn.Module):
    """Each camera's normalized [M | o] (module docstring) for a batch of normalized robot states:
    a fixed camera's from its calibration, an arm camera's through the TCP pose of the state.
    The calibration and the normalizations are buffers, so a checkpoint carries them."""

    def __init__(self, cameras: int, state_dim: int, tcp_columns: tuple[int, ...]):
        super().__init__()
        self.tcp_columns = tcp_columns  # ee_pos (3) then ee_rot6d (6) in the state vector
        self.register_buffer("mount", torch.eye(4).repeat(cameras, 1, 1))
        self.register_buffer("on_arm", torch.zeros(cameras, dtype=torch.bool))
        self.register_buffer("intrinsics", torch.eye(3).repeat(cameras, 1, 1))
        self.register_buffer("state_center", torch.zeros(state_dim))
        self.register_buffer("state_half", torch.ones(state_dim))
        self.register_buffer("position_center", torch.zeros(3))
        self.register_buffer("position_half", torch.ones(3))
        self.register_buffer("calibrated", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def calibrate(self, mount, on_arm, intrinsics, state_center, state_half, position_center, position_half) -> None:
        """Set the calibration (`calibration_from_dataset`) and the state's and the positions'
        normalization (NormStats: centre and half-range)."""
        for name, value in (("mount", mount), ("on_arm", on_arm), ("intrinsics", intrinsics),
                            ("state_center", state_center), ("state_half", state_half),
                            ("position_center", position_center), ("position_half", position_half)):
            buf = getattr(self, name)
            buf.copy_(torch.as_tensor(np.asarray(value), dtype=buf.dtype))
        self.calibrated.fill_(True)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """(B, S) normalized states -> (B, n, 3, 4) cameras."""
        if not bool(self.calibrated):
            raise RuntimeError("the camera rig is not calibrated: CameraRig.calibrate before training")
        if state is None:
            raise ValueError("this waypoint head triangulates through the cameras: pass the robot state")
        cols = list(self.tcp_columns)
        s = state.double()[:, cols] * self.state_half[cols].double() + self.state_center[cols].double()  # (B, 9)
        tcp = torch.eye(4, dtype=s.dtype, device=s.device).repeat(len(s), 1, 1)
        tcp[:, :3, :3], tcp[:, :3, 3] = rot6d_matrix(s[:, 3:9]), s[:, :3]
        mount = self.mount.double()
        T = torch.where(self.on_arm[None, :, None, None], tcp[:, None] @ mount[None], mount[None])  # (B, n, 4, 4)
        half, center = self.position_half.double(), self.position_center.double()
        M = (T[..., :3, :3] @ self.intrinsics.double()) / half[:, None]
        o = (T[..., :3, 3] - center) / half
        return torch.cat([M, o[..., None]], dim=-1).to(state.dtype)
