"""Waypoint supervision of the pixel pathway (ours, not the paper's).

    points, ahead = waypoint_targets(store.actions, store.episode_start, store.episode_length)  # (N, 6) m, (N, 2)
    points, ahead = waypoint_targets(..., rotation=True)  # (N, 12): and the orientation at the place point
    points, ahead = waypoint_targets(..., yaw=True)       # (N, 8) or (N, 14): and the hand's yaw at the grasp
    head = WaypointHead(in_dim)                           # cfg.pixel_waypoints > 0
    loss = head.loss(keypoints, batch["waypoints"], batch["waypoints_ahead"])  # PixelEncoder.encode's keypoints
    loss = WaypointHead.prediction_loss(pred, batch["waypoints"], batch["waypoints_ahead"])  # a prediction made already

Why. The action loss teaches the pathway where the object is only through the few windows whose
chunk heads for it from a pose that does not already say so (the reach from the home pose is
1-2% of the windows), and the policies trained on it reach for where objects usually are
(docs/history.md). The same conv encoder and spatial softmax, regressing the grasp point
directly, localise the object to about 2 cm on held-out layouts within minutes of CPU
(`bench/object_position_probe.py --net keypoints --shift 2`). So the pathway's keypoints are
also asked, at every window, for the episode's next two waypoints: the TCP position of the next
gripper close (the grasp) and of the release that follows (the place), read from the
demonstration's own actions, each for as long as it lies ahead. No simulator label is involved:
every variant has its actions, so `rgb` and `plain` can use it as much as `geosem`. With
`pixel_waypoint_rot` the head also regresses the commanded orientation (rot6d) at the place
point: the tilt of pick-pour's pour, whose side depends on where the bowl stands; for a
pick-and-place, the hand's pose at the release. With `pixel_waypoint_yaw` it also regresses the
hand's yaw at the grasp, as (cos 4y, sin 4y): folded by a quarter turn, so that a cube, which the
demos grasp across two faces from either of its face-aligned yaws, has one continuous target
where the commanded yaw jumps by 90 degrees (at 45 degrees); a round object's is its grasp's.

The head lives in the pathway (`pixel_encoder.waypoint_head`, whatever the other flags). Like
the dense heads of the paper it is training only (`GeoSemWAM.training_only_prefixes`), unless
`pixel_waypoint_input` makes its prediction an input: it is then deployed.

`pixel_relative` goes one step further: the action chunk's positions become offsets from the
predicted waypoint (`action_reference`: the grasp point while the gripper is open, the place
point once it has closed), so the experts denoise where to go relative to the point the head
localised, rather than carry its absolute coordinates through the flow. The prediction adds the
point back (`shift_positions`); the reference never carries gradient into the head.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from .cameras import triangulate

# The gripper command (action dim 9, schema convention: 0 open, 1 closed) counts as closed at or above this.
GRIPPER_CLOSED = 0.5
GRIPPER_DIM = 9


ROT = slice(3, 9)  # the action's rot6d columns (schema convention)
YAW_WIDTH = 2  # (cos 4y, sin 4y) of the hand's yaw y at the grasp (pixel_waypoint_yaw), the targets' last columns


def waypoint_width(rotation: bool = False, yaw: bool = False) -> int:
    """The width of a waypoint target or prediction: grasp and place positions (6), the rot6d at
    the place point (6, `rotation`), the folded yaw at the grasp (YAW_WIDTH, `yaw`)."""
    return 6 + 6 * bool(rotation) + YAW_WIDTH * bool(yaw)


def waypoint_parts(width: int) -> tuple[bool, bool]:
    """(rotation, yaw) of a waypoint width (`waypoint_width`'s inverse)."""
    for rotation in (False, True):
        for yaw in (False, True):
            if waypoint_width(rotation, yaw) == width:
                return rotation, yaw
    raise ValueError(f"no waypoint layout is {width} wide")


def folded_yaw(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) commanded orientations -> (..., 2) (cos 4y, sin 4y) of the hand's yaw y (the angle
    of its x axis in the base's xy plane: the first rot6d column's)."""
    y = np.arctan2(rot6d[..., 1], rot6d[..., 0])
    return np.stack([np.cos(4 * y), np.sin(4 * y)], axis=-1)


def folded_yaw_error(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(..., 2) predicted and target folded yaws -> (...,) the yaw error in degrees, modulo a
    quarter turn: the angle between the (cos 4y, sin 4y) pairs, over 4 (0 .. 45)."""
    turn = np.arctan2(pred[..., 1], pred[..., 0]) - np.arctan2(target[..., 1], target[..., 0])
    return np.degrees(np.abs(np.arctan2(np.sin(turn), np.cos(turn))) / 4)


def waypoint_targets(actions: np.ndarray, episode_start: np.ndarray, episode_length: np.ndarray,
                     rotation: bool = False, yaw: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per frame t: (N, 6) float32 the commanded TCP positions (m, base frame) at the start of the
    first closed-gripper phase that has not ended by t (the grasp) and at its end (the release;
    the episode's last action when the gripper never reopens), and (N, 2) bool whether each is
    still ahead of t. Once the gripper holds the object its grasp point lies in the past and the
    image no longer shows it; after the last release neither is ahead: those entries are masked
    (their positions are the last phase's, or the episode's last action). With `rotation`, (N, 12):
    then the commanded rot6d at the place point, ahead while the place point is. With `yaw`, last:
    the folded yaw (`folded_yaw`) of the commanded orientation at the grasp, ahead with the grasp."""
    out = np.empty((len(actions), waypoint_width(rotation, yaw)), np.float32)
    ahead = np.zeros((len(actions), 2), bool)
    for start, length in zip(np.asarray(episode_start), np.asarray(episode_length)):
        a = actions[start : start + length]
        closed = a[:, GRIPPER_DIM] >= GRIPPER_CLOSED
        edges = np.diff(closed.astype(np.int8), prepend=0, append=0)
        closes, opens = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # phase k: [closes[k], opens[k])
        def pair(c: int, o: int) -> np.ndarray:
            return np.concatenate([a[c, :3], a[o, :3]] + ([a[o, ROT]] if rotation else [])
                                  + ([folded_yaw(a[c, ROT])] if yaw else []))

        points = np.tile(pair(length - 1, length - 1), (length, 1))
        mask = np.zeros((length, 2), bool)
        t = np.arange(length)
        # Walk the phases backwards so that the earliest unfinished phase wins for each frame.
        for c, o in zip(closes[::-1], opens[::-1]):
            before_end = t < o
            points[before_end] = pair(c, min(o, length - 1))
            mask[before_end] = np.stack([t[before_end] <= c, np.ones(before_end.sum(), bool)], axis=1)
        out[start : start + length], ahead[start : start + length] = points, mask
    return out, ahead


# The grasp phase (pixel_film_phases: FiLM reads that clause; pixel_encoder.py) is read from the gripper's
# opening (the schema's metres, 0 .. 0.08): below OPENING_OPEN the gripper is closed, and a closed
# spell counts as a hold once it reopens if its narrowest observed opening stayed at or above
# OPENING_HOLD (the fingers closed on an object, not on nothing: a missed grasp is not a step done).
OPENING_OPEN, OPENING_HOLD = 0.07, 0.01


class GraspPhase:
    """The holds completed so far, from the gripper openings (m) observed in order: per frame of
    a demo (`grasp_phases`), per call of a policy (model/policy/policy.py)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.count, self.narrowest = 0, None

    def update(self, opening: float) -> int:
        if opening < OPENING_OPEN:
            self.narrowest = opening if self.narrowest is None else min(self.narrowest, opening)
        elif self.narrowest is not None:  # reopened: a hold if it closed on something
            self.count += int(self.narrowest >= OPENING_HOLD)
            self.narrowest = None
        return self.count


def grasp_phases(opening: np.ndarray, episode_start: np.ndarray, episode_length: np.ndarray) -> np.ndarray:
    """(N,) gripper openings (m) of the frames of whole episodes -> (N,) int64: per frame, the
    holds its episode has completed up to and including it (GraspPhase)."""
    out = np.zeros(len(opening), np.int64)
    for start, length in zip(np.asarray(episode_start), np.asarray(episode_length)):
        counter = GraspPhase()
        out[start: start + length] = [counter.update(float(o)) for o in opening[start: start + length]]
    return out


def normalize_waypoints(points: np.ndarray, action_center: np.ndarray, action_half: np.ndarray) -> np.ndarray:
    """(..., 6) metres -> the action normalization's [-1, 1] of the position dims, twice; (..., 12)
    also the rot6d's of the place point; a folded yaw (already in [-1, 1]) is kept as it is."""
    rotation, yaw = waypoint_parts(points.shape[-1])
    c, h = np.tile(action_center[:3], 2), np.tile(action_half[:3], 2)
    if rotation:
        c, h = np.concatenate([c, action_center[ROT]]), np.concatenate([h, action_half[ROT]])
    if yaw:
        c, h = np.concatenate([c, np.zeros(YAW_WIDTH)]), np.concatenate([h, np.ones(YAW_WIDTH)])
    return ((points - c) / h).astype(np.float32)


# Under pixel_relative, a normalized gripper opening (min/max over the training data: -1 the
# narrowest seen, +1 fully open) below this counts as closed: the place point is then the reference.
OPEN_LEVEL = 0.8


def action_reference(way: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
    """(B, 6 or 12) normalized grasp and place predictions, (B,) normalized gripper opening -> (B, 3):
    the grasp point while the gripper is open, the place point while it is closed."""
    return torch.where((gripper < OPEN_LEVEL)[:, None], way[:, 3:6], way[:, :3])


def shift_positions(actions: torch.Tensor, reference: torch.Tensor, sign: float) -> torch.Tensor:
    """(B, H, A) normalized actions with sign * reference (B, 3) added to the position dims."""
    pos = actions[..., :3] + sign * reference[:, None].to(actions.dtype)
    return torch.cat([pos, actions[..., 3:]], dim=-1)


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                         nn.Linear(hidden, out_dim))


class WaypointHead(nn.Module):
    """(B, n_cameras * 2K) keypoint coordinates -> (B, 6) normalized grasp and place positions
    (with `rotation`, (B, 12): and the rot6d at the place point; with `yaw`, 2 more: the folded
    yaw at the grasp).

    With `rays` (the number of cameras, pixel_waypoint_rays), each camera's keypoints also give
    the image coordinates at which that camera sees the grasp point, and the grasp point is where
    the cameras' rays through them meet (model/network/cameras.py): a position the geometry
    carries to any table height, where the regression has only seen one. The place point is
    still regressed: while the object is carried it lies beside or behind the wrist camera."""

    def __init__(self, in_dim: int, hidden: int = 256, rays: int = 0, rotation: bool = False, yaw: bool = False):
        super().__init__()
        self.net = _mlp(in_dim, hidden, waypoint_width(rotation, yaw))
        self.rays = nn.ModuleList(_mlp(in_dim // rays, hidden, 2) for _ in range(rays)) if rays else None

    def forward(self, keypoints: torch.Tensor, cameras: torch.Tensor | None = None,
                moved: torch.Tensor | None = None) -> torch.Tensor:
        """cameras (B, n, 3, 4) (CameraRig) and moved (B, n, 2) (the random shift's, or None):
        needed with rays only."""
        out = self.net(keypoints)
        if self.rays is None:
            return out
        if cameras is None:
            raise ValueError("this waypoint head triangulates the grasp point: pass the cameras")
        return torch.cat([triangulate(self.image_points(keypoints, moved)[:, :, None], cameras)[:, 0], out[:, 3:]], -1)

    def image_points(self, keypoints: torch.Tensor, moved: torch.Tensor | None = None) -> torch.Tensor:
        """(B, n * 2K) -> (B, n, 2) where each camera sees the grasp point, in the unshifted image."""
        uv = torch.stack([ray(k) for ray, k in zip(self.rays, keypoints.chunk(len(self.rays), dim=-1))], dim=1)
        return uv if moved is None else uv - moved.to(uv.dtype)

    def loss(self, keypoints: torch.Tensor, target: torch.Tensor, ahead: torch.Tensor) -> torch.Tensor:
        """`prediction_loss` of this head's prediction from `keypoints`."""
        return self.prediction_loss(self.forward(keypoints), target, ahead)

    @staticmethod
    def prediction_loss(pred: torch.Tensor, target: torch.Tensor, ahead: torch.Tensor) -> torch.Tensor:
        """Squared error per coordinate of a (B, 6) prediction, averaged over the waypoints still
        ahead (`ahead` (B, 2)); 0 for a batch with none. A (B, 12) one's orientation counts as a
        third waypoint, ahead with the place point; a folded yaw as one more, ahead with the grasp."""
        sq = (pred.float() - target.float()).pow(2)
        rotation, yaw = waypoint_parts(sq.shape[-1])
        err = sq[:, :6].reshape(-1, 2, 3).mean(-1)  # (B, 2)
        w = ahead.to(err.dtype)
        if rotation:
            err, w = torch.cat([err, sq[:, 6:12].mean(-1, keepdim=True)], 1), torch.cat([w, w[:, 1:2]], 1)
        if yaw:
            err, w = torch.cat([err, sq[:, -YAW_WIDTH:].mean(-1, keepdim=True)], 1), torch.cat([w, w[:, :1]], 1)
        return (err * w).sum() / w.sum().clamp_min(1.0)
