"""Where the deployed waypoint head points during a rollout, against where the object is.

    python bench/waypoint_drift.py RUN --eval-info EVAL/eval_info.json --seeds 20 [--scene b1]

For a run whose waypoint head is deployed (`pixel_waypoint_input`), replays the first evaluation
seeds of `eval_info.json` through the evaluation's own loop and prints, per episode, the
horizontal distances from the target object of: the head's grasp point on the first frame, the
head's grasp point at the first gripper close, and the TCP at that close; then their heights above
the object's centre, and that of the position the closing action commands (signed, so that a head that misjudges a table it never saw, scene d, shows
as a shift here and not in the horizontal error), and for a cube the hand's yaw off the cube's
faces at the close (a cube is grasped across two faces; a round object at any yaw); then the
medians over the successes and the failures. A head that is right on the first frame but drifts as the arm
approaches (the gripper hides the object from the third camera; the wrist view alone does not
say where it is in the world) shows as a small first number and a large second one.

Then the head's horizontal error against the TCP's horizontal distance from the object, over
every control step before the first close, binned (the medians for successes and failures): the
distance at which a drifting head leaves the object. For a head that triangulates its grasp
point (`pixel_waypoint_rays`), per camera too: how far (pixels) that camera's image point lies from
the object's projection, and the point's error were that camera's image point the true one, which
says which camera's ray drifts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.policy.policy import WAMPolicy  # noqa: E402
from model.network.cameras import project, triangulate  # noqa: E402
from model.network.waypoints import GRIPPER_CLOSED  # noqa: E402
from sim.env import make_env  # noqa: E402
from sim.experts import TOP_DOWN, face_angle, yaw_of  # noqa: E402
from sim.loop import LoopHooks, run_loop  # noqa: E402


class _HeadAtClose(LoopHooks):
    """The head's grasp point (metres) on the first frame and at the first close, and the TCP then."""

    def __init__(self, env, policy: WAMPolicy, target: np.ndarray):
        self.env, self.policy, self.target = env, policy, target
        self.first = self.at_close = self.tcp = self.command = self.hand = None
        self.trace = []  # (TCP, the head's grasp point, camera_errors or None) per control step until the first close

    def applying(self, step, obs, action):
        if self.at_close is not None:
            return
        (tcp, hand), point = self.env.tcp_pose(), self.policy.grasp_point(obs)  # one pathway pass per step
        self.trace.append((tcp, point, camera_errors(self.policy, obs, self.target)))
        if self.first is None:
            self.first = point
        if action[9] >= GRIPPER_CLOSED:
            self.at_close, self.tcp, self.command = point, tcp, np.asarray(action[:3], float).copy()
            self.hand = hand


def image_points(policy: WAMPolicy, obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """A triangulating head's (1, n, 2) image point of the grasp in each camera, and the (1, n, 3, 4)
    cameras it triangulates through (bench/wrist_follow.py uses it too)."""
    enc = policy.model.pixel_encoder
    x = policy.encode_observation(obs)
    with torch.inference_mode():
        keypoints = enc.encode(x["pixels"], instruction=x["context"]["instruction"], state=x["state"])[1]
        return enc.waypoint_head.image_points(keypoints), enc.rig(x["state"])


def projection(policy: WAMPolicy, point: np.ndarray, cameras: torch.Tensor) -> torch.Tensor:
    """(1, n, 2) where each camera sees a point given in metres (the action convention's frame)."""
    centre, half = (v[:3] for v in policy.stats.action_center_half())
    return project(torch.as_tensor((point - centre) / half, dtype=torch.float32)[None, None], cameras)[0][:, :, 0]


def camera_errors(policy: WAMPolicy, obs: dict, target: np.ndarray) -> np.ndarray | None:
    """For a triangulating head: (n, 2) per camera, its image point's distance (pixels) from the
    target's projection, and the triangulated point's horizontal error (m) with that camera's image
    point replaced by the projection; None for a head without rays."""
    enc = policy.model.pixel_encoder
    if enc.waypoint_head.rays is None:
        return None
    centre, half = (v[:3] for v in policy.stats.action_center_half())
    uv, cameras = image_points(policy, obs)
    true_uv = projection(policy, target, cameras)
    px = (policy.model_cfg.image_size[0] - 1) / 2  # image coordinates span [-1, 1] over the first to the last pixel centre
    out = []
    for c in range(uv.shape[1]):
        mixed = uv.clone()
        mixed[:, c] = true_uv[:, c]
        point = triangulate(mixed[:, :, None], cameras)[0, 0].double().numpy() * half + centre
        out.append((float((uv[0, c] - true_uv[0, c]).norm()) * px, float(np.linalg.norm((point - target)[:2]))))
    return np.array(out)


def face_yaw_error(env, obj: int, hand: np.ndarray) -> float | None:
    """Degrees between the hand's yaw and the nearest face-aligned yaw of a cube (in [-45, 45]);
    None for a round object, which any yaw grasps."""
    if env.episode.layout.objects[obj].kind != "cube":
        return None
    return float(np.degrees(face_angle(yaw_of(hand @ TOP_DOWN.T) - yaw_of(env.object_mat(obj)))))


DISTANCE_BINS = (0.0, 0.03, 0.06, 0.10, 0.15, 0.25, np.inf)  # m, the TCP's horizontal distance from the object


def print_by_distance(steps: list, cameras: tuple[str, ...]) -> None:
    """The head's median horizontal error per bin of the TCP's distance, successes and failures;
    with per-camera errors, those too."""
    if not steps:
        return
    ok, dist, err = (np.array(c, dtype=float) for c in list(zip(*steps))[:3])
    per_camera = None if steps[0][3] is None else np.stack([s[3] for s in steps])  # (steps, n, 2)
    print("the head's horizontal error (median, cm) by the TCP's horizontal distance from the object, per control step"
          + ("; then per camera, its image point's error (px) and the point's error (cm) with that camera's "
             "image point the true one" if per_camera is not None else "") + ":")
    for want, name in ((1.0, "successes"), (0.0, "failures")):
        if not (ok == want).any():
            print(f"  {name}: none")
            continue
        cells = []
        for lo, hi in zip(DISTANCE_BINS[:-1], DISTANCE_BINS[1:]):
            sel = (ok == want) & (dist >= lo) & (dist < hi)
            span = f"{lo * 100:.0f}-{hi * 100:.0f} cm" if np.isfinite(hi) else f">{lo * 100:.0f} cm"
            if not sel.any():
                cells.append(f"{span}: -")
                continue
            cell = f"{span}: {np.median(err[sel]) * 100:.1f} ({sel.sum()})"
            if per_camera is not None:
                med = np.median(per_camera[sel], axis=0)
                cell += " [" + ", ".join(f"{c} {m[0]:.1f} px -> {m[1] * 100:.1f}" for c, m in zip(cameras, med)) + "]"
            cells.append(cell)
        print(f"  {name}:\n    " + "\n    ".join(cells))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--eval-info", required=True, help="eval_info.json: replay its first seeds")
    ap.add_argument("--scene", default="base", help="the cell's scene to replay (the file may hold several)")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--limit", type=int, default=120)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    policy = WAMPolicy(args.run, seed=0)
    if not policy.model_cfg.pixel_waypoint_input:
        raise SystemExit(f"error: {args.run} deploys no waypoint head (train it with pixel_waypoint_input=true)")
    episodes = [r for r in json.loads(Path(args.eval_info).read_text())["episodes"] if r["variant"] == args.scene]
    if not episodes:
        raise SystemExit(f"error: {args.eval_info} has no episode in scene {args.scene!r}")
    episodes = episodes[: args.seeds]
    env = make_env(episodes[0]["task"], args.scene, policy.resolution)
    rows, yaws, by_distance = [], [], []  # by_distance: (success, TCP's distance, head's error) per step
    for r in episodes:
        env.reset(r["seed"])
        target = env.object_pos(env.episode.goals[0].obj).copy()
        hook = _HeadAtClose(env, policy, target)
        ok = run_loop(env, r["seed"], policy, max_steps=args.limit, hooks=hook).success
        by_distance += [(ok, np.linalg.norm((tcp - target)[:2]), np.linalg.norm((head - target)[:2]), cams)
                        for tcp, head, cams in hook.trace]
        if hook.at_close is None:  # where the TCP came nearest the object, and where the head pointed then
            tcp, head = (np.array(c) for c in list(zip(*hook.trace))[:2])
            i = int(np.argmin(np.linalg.norm((tcp - target)[:, :2], axis=1)))
            print(f"seed {r['seed']}: {'succeeded' if ok else 'failed'}, the gripper never closed; nearest the object "
                  f"(step {i}) the TCP was {np.linalg.norm((tcp[i] - target)[:2]) * 100:.1f} cm from it at "
                  f"{(tcp[i, 2] - target[2]) * 100:+.1f} cm, the head's point {np.linalg.norm((head[i] - target)[:2]) * 100:.1f} cm "
                  f"at {(head[i, 2] - target[2]) * 100:+.1f} cm; at the end the TCP at {(tcp[-1, 2] - target[2]) * 100:+.1f} cm")
            continue
        d = [float(np.linalg.norm((p - target)[:2])) for p in (hook.first, hook.at_close, hook.tcp)]
        dz = [float(p[2] - target[2]) for p in (hook.at_close, hook.tcp, hook.command)]
        rows.append((ok, *d, *dz))
        yaw = face_yaw_error(env, env.episode.goals[0].obj, hook.hand)
        print(f"seed {r['seed']}: {'succeeded' if ok else 'failed   '}  head on the first frame {d[0] * 100:4.1f} cm, "
              f"head at the close {d[1] * 100:4.1f} cm, TCP at the close {d[2] * 100:4.1f} cm from the object; "
              f"heights above it: head {dz[0] * 100:+5.1f} cm, TCP {dz[1] * 100:+5.1f} cm, commanded {dz[2] * 100:+5.1f} cm"
              + (f"; a cube, the hand {yaw:+5.1f} deg off its faces" if yaw is not None else "; round"))
        if yaw is not None:
            yaws.append((ok, abs(yaw)))
    table = np.array(rows, dtype=float).reshape(-1, 7)
    print_by_distance(by_distance, policy.cameras)
    for ok, name in ((1.0, "successes"), (0.0, "failures")):
        sel = table[table[:, 0] == ok]
        if len(sel):
            first, close, tcp, head_z, tcp_z, cmd_z = np.median(sel[:, 1:], axis=0) * 100
            print(f"{name} ({len(sel)}), medians: head on the first frame {first:.1f} cm, at the close {close:.1f} cm, "
                  f"TCP at the close {tcp:.1f} cm; heights above the object at the close: head {head_z:+.1f} cm, "
                  f"TCP {tcp_z:+.1f} cm, commanded {cmd_z:+.1f} cm")
        cube = [y for o, y in yaws if o == ok]
        if cube:
            print(f"  their cubes ({len(cube)}): the hand a median {np.median(cube):.1f} deg off the faces at the close "
                  f"(at most {max(cube):.1f})")


if __name__ == "__main__":
    main()
