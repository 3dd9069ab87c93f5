"""Videos of evaluation episodes: both cameras side by side, one frame per observation."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geosem_common.schema import CAMERAS


def video_frame(obs: dict, scale: int = 3) -> np.ndarray:
    """Both cameras side by side, upscaled for viewing: (scale*H, scale*n_cam*W, 3) uint8 RGB."""
    images = [obs[f"{c}_rgb"] for c in CAMERAS if f"{c}_rgb" in obs]
    frame = np.concatenate(images, axis=1)  # (H, n_cam*W, 3)
    return np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Write RGB frames to an mp4 (MPEG-4 Part 2, which OpenCV's wheels encode without extras)."""
    import cv2  # heavy, and only needed when videos are asked for

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    tmp = path.with_suffix(".tmp.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an mp4 to {tmp}")
    try:
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    os.replace(tmp, path)
    return path
