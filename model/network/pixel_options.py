"""Validation of the pixel pathway's options (ModelConfig's pixel_* fields; model/network/pixel_encoder.py)."""

from __future__ import annotations

PIXEL_FUSE = ("none", "add", "replace")
PIXEL_BACKBONES = ("conv", "efficientnet-lite0", "efficientnet-lite0-frozen")
STATE_HEIGHTS = ("absolute", "waypoint")


def check_pixel_pathway(cfg) -> None:
    """Raise ValueError on pixel_* options of a ModelConfig that cannot train together;
    normalizes pixel_waypoints to a float."""
    if cfg.pixel_widths and (min(cfg.pixel_widths) < 1 or 2 ** len(cfg.pixel_widths) > min(cfg.image_size)):
        raise ValueError(f"pixel_widths {cfg.pixel_widths} must be positive, at most one stride-2 stage "
                         f"per factor 2 of image_size {cfg.image_size}")
    if cfg.pixel_fuse not in PIXEL_FUSE:
        raise ValueError(f"pixel_fuse ({cfg.pixel_fuse!r}) must be one of {', '.join(PIXEL_FUSE)}")
    if cfg.pixel_backbone not in PIXEL_BACKBONES:
        raise ValueError(f"pixel_backbone ({cfg.pixel_backbone!r}) must be one of {', '.join(PIXEL_BACKBONES)}")
    if cfg.suite != "geosem" and (cfg.pixel_waypoints or cfg.pixel_relative):
        raise ValueError(f"pixel_waypoints and pixel_relative read our absolute TCP-pose actions; the {cfg.suite} "
                         "suite's actions are not poses: train it with `--recipe paper`")
    if cfg.pixel_depth and not cfg.pixel_widths:
        raise ValueError("pixel_depth needs the pixel pathway (pixel_widths): it is the pathway's input")
    if cfg.pixel_fuse != "none" and not cfg.pixel_widths:
        raise ValueError("pixel_fuse needs the pixel pathway (pixel_widths)")
    cfg.pixel_seg = float(cfg.pixel_seg)
    if cfg.pixel_seg < 0 or (cfg.pixel_seg > 0 and not cfg.pixel_widths):
        raise ValueError(f"pixel_seg ({cfg.pixel_seg}) must be >= 0, and > 0 only with the pixel pathway (pixel_widths)")
    if cfg.state_height not in STATE_HEIGHTS:
        raise ValueError(f"state_height ({cfg.state_height!r}) must be one of {', '.join(STATE_HEIGHTS)}")
    if cfg.state_height != "absolute" and not (cfg.pixel_waypoint_rays and cfg.state_input != "none"):
        raise ValueError("state_height 'waypoint' needs pixel_waypoint_rays (the calibrated rig's normalization) and a state input")
    if cfg.pixel_seg_gate and cfg.pixel_seg <= 0:
        raise ValueError("pixel_seg_gate needs pixel_seg > 0: the gate is the pathway's segmentation head")
    if not 0.0 <= cfg.pixel_fuse_grad <= 1.0:
        raise ValueError(f"pixel_fuse_grad ({cfg.pixel_fuse_grad}) must lie in [0, 1]")
    if cfg.pixel_shift < 0:
        raise ValueError(f"pixel_shift ({cfg.pixel_shift}) must be >= 0")
    cfg.pixel_waypoints = float(cfg.pixel_waypoints)
    if cfg.pixel_waypoints < 0:
        raise ValueError(f"pixel_waypoints ({cfg.pixel_waypoints}) must be >= 0")
    if cfg.pixel_waypoints > 0 and not cfg.pixel_widths:
        raise ValueError("pixel_waypoints needs the pixel pathway (pixel_widths)")
    if cfg.pixel_detach and cfg.pixel_waypoints <= 0:
        raise ValueError("pixel_detach needs pixel_waypoints > 0: nothing else would train the pathway")
    if cfg.pixel_waypoint_rot and cfg.pixel_waypoints <= 0:
        raise ValueError("pixel_waypoint_rot needs pixel_waypoints > 0 (the waypoint head)")
    if cfg.pixel_waypoint_yaw and cfg.pixel_waypoints <= 0:
        raise ValueError("pixel_waypoint_yaw needs pixel_waypoints > 0 (the waypoint head)")
    if cfg.pixel_waypoint_input and cfg.pixel_waypoints <= 0:
        raise ValueError("pixel_waypoint_input needs pixel_waypoints > 0 (the waypoint head)")
    if cfg.pixel_relative and not cfg.pixel_waypoint_input:
        raise ValueError("pixel_relative needs pixel_waypoint_input (the deployed waypoint head)")
    if cfg.pixel_film and not cfg.pixel_widths:
        raise ValueError("pixel_film needs the pixel pathway (pixel_widths)")
    if cfg.pixel_film_phases < 0:
        raise ValueError(f"pixel_film_phases ({cfg.pixel_film_phases}) must be >= 0")
    if cfg.pixel_film_phases and not cfg.pixel_film:
        raise ValueError("pixel_film_phases needs pixel_film (it chooses what FiLM reads)")
    if cfg.pixel_keypoints < 1:
        raise ValueError(f"pixel_keypoints ({cfg.pixel_keypoints}) must be positive")
    if cfg.pixel_waypoint_rays and not cfg.pixel_waypoint_input:
        raise ValueError("pixel_waypoint_rays needs pixel_waypoint_input (the head that triangulates is deployed)")
    if cfg.pixel_waypoint_rays and len(cfg.cameras) < 2:
        raise ValueError("pixel_waypoint_rays needs two cameras or more: one ray alone does not meet another")
