"""Videos of evaluation episodes: both cameras side by side, one frame per observation."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

from geosem_common.outputs import disk_writes, free_space
from geosem_common.schema import CAMERAS


def video_frame(obs: dict, scale: int = 3) -> np.ndarray:
    """Both cameras side by side, upscaled for viewing: (scale*H, scale*n_cam*W, 3) uint8 RGB."""
    images = [obs[f"{c}_rgb"] for c in CAMERAS if f"{c}_rgb" in obs]
    frame = np.concatenate(images, axis=1)  # (H, n_cam*W, 3)
    return np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Write RGB frames to an mp4 (MPEG-4 Part 2, which OpenCV's wheels encode without extras).

    Through .NAME.partial-PID.mp4 (OpenCV picks the container by the extension), renamed when
    complete. OpenCV reports no failed write: a file that could not be opened, or one that ended
    with no space left on its disk, is taken for a full disk (DiskFull) and removed.
    """
    import cv2  # heavy, and only needed when videos are asked for

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    with disk_writes(path, what=f"{len(frames)} frames", partial=tmp):
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            _raise_if_full(tmp)
            raise RuntimeError(f"OpenCV cannot write an mp4 to {tmp}")
        try:
            for f in frames:
                writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        _raise_if_full(tmp)
        os.replace(tmp, path)
    return path


def _raise_if_full(tmp: Path) -> None:
    """ENOSPC when the disk of `tmp` has no byte left: what a write OpenCV cut short leaves."""
    if free_space(tmp) == 0:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))
