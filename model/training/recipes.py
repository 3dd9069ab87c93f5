"""Named training recipes: the overrides of a run that does one known thing, under one name.

    RECIPES["pathway"].overrides       # {"train.steps": 3200, ..., "model.pixel_relative": True}
    resolve_run_config(data, "geosem", "tiny", recipe="pathway")   # model/training/runconfig.py

A recipe sits between the size preset and the user's own settings: preset -> recipe -> the
`--config` file -> `key=value` overrides and flags, so `--steps`, `--batch-size` and any
override still apply on top of it. Its keys are the dotted keys the override machinery resolves
(model/training/overrides.py), fully qualified. The variant is not part of a recipe: it keeps
its own flag and default. A run records its recipe's name in RUN_DIR/config.json; a config
written without one (a run from before recipes, or a library call without a recipe) records
None, and its keys alone say what it trains.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Recipe:
    """A named set of config overrides and the line `geosem train --help` shows for it."""

    name: str
    summary: str
    overrides: dict[str, object]


PATHWAY: dict[str, object] = {
    "train.steps": 3200,
    "train.batch_size": 64,
    "model.image_size": (64, 64),
    "model.aux_size": (32, 64),
    "model.pixel_widths": (32, 64, 64),
    "model.pixel_shift": 2,
    "model.pixel_waypoints": 1,
    "model.pixel_detach": True,
    "model.pixel_waypoint_input": True,
    "model.pixel_relative": True,
    "model.loss.future_fraction": 0.25,
    "train.pathway_lr": 2e-3,
}

# The robust family builds on itself (each recipe's comment below says what its step adds).
ROBUST: dict[str, object] = {**PATHWAY, "model.pixel_waypoint_rays": True, "train.augment_background": 1.0,
                             "train.augment_background_cells": 64, "train.augment_stream": True}
ROBUST_SEG: dict[str, object] = {**ROBUST, "model.pixel_widths": (64, 128, 128), "model.pixel_seg": 0.1,
                                 "model.dense.depth_prior_offset": True}
ROBUST_IMAGENET: dict[str, object] = {**ROBUST_SEG, "model.pixel_backbone": "efficientnet-lite0", "train.steps": 2600}
GROUNDED: dict[str, object] = {**PATHWAY, "model.pixel_film": True, "model.pixel_waypoint_rot": True,
                                "train.augment_recolor": 1.0, "train.augment_stream": True}
ROBUST_SHARP: dict[str, object] = {**ROBUST_IMAGENET, "model.state_height": "waypoint",
                                   "train.augment_background_sharp": 0.5}
GROUNDED_SHARP: dict[str, object] = {**ROBUST_SHARP, "model.pixel_film": True, "model.pixel_film_phases": 3,
                                     "model.pixel_waypoint_rot": True, "train.augment_recolor": 1.0}

# Named recipes. Measured runs (scripts/demo.sh's command on 200 easy-pick demos at 64 px,
# tiny geosem, seed 0, 2 CPU cores; docs/history.md, "3200 steps, inside 45 minutes"):
RECIPES: dict[str, Recipe] = {
    # The policy that works: the frame also enters through the pixel pathway: 64 px images,
    # three stride-2 stages to 32 spatial-softmax keypoints per camera (shifted by up to 2 px in
    # training), trained by the waypoint loss alone (detached) at its own lr 2e-3; the predicted
    # grasp and place points are an input, and the action chunk's positions are relative to them;
    # a quarter of each batch carries the future frames. 3200 steps at batch 64 (205k samples),
    # about 33 min stage 1 included: easy-pick base 45/50 = 90% [79, 96].
    "pathway": Recipe(
        "pathway",
        "the frame also through a keypoint pathway that predicts grasp and place (90% on easy-pick)",
        PATHWAY,
    ),
    # The pathway recipe with the grasp point triangulated through the calibrated cameras
    # (pixel_waypoint_rays, model/network/cameras.py): the raised table (d) no longer costs the
    # localiser its height. Tiny geosem, seed 0, 200 demos: easy-pick base 48/50 = 96% [87, 99],
    # d 42/50 = 84% [71, 92] (the pathway recipe: 94%, 40%); 41 min of training.
    "rays": Recipe(
        "rays",
        "pathway, with the grasp point triangulated through the calibrated cameras (96% base, 84% raised table)",
        {**PATHWAY, "model.pixel_waypoint_rays": True},
    ),
    # The pathway recipe made to hold up under the scene shifts (docs/results.md): the grasp point
    # triangulated through the calibrated cameras (pixel_waypoint_rays; a table height it never saw),
    # and beside every clean batch its copy with the background (empty background, table, mat)
    # replaced by random textures, a second stream for the waypoint loss only (SVEA). The
    # background copy reads the recorded segmentation: a labelled arm, the same for every variant.
    "robust": Recipe(
        "robust",
        "pathway, with the grasp triangulated and random backgrounds beside each batch (uses the segmentation)",
        ROBUST,
    ),
    # The robust recipe with a pathway twice as wide that also segments the frame it localises in:
    # convolutions of 64, 128, 128 channels, and its own segmentation loss (pixel_seg 0.1: background
    # / object / robot of the current frame, on both streams; a labelled arm), and the geometry
    # head's per-pixel prior offset. Tiny geosem, seed 0, 200 demos, 54.8 min with stage 1: base
    # 46/50 = 92% [81, 97], b1 22/50 = 44% [31, 58], b2 1/50 = 2% [0, 10], d 26/50 = 52% [39, 65];
    # held-out depth AbsRel third 0.078 (prior 0.096), wrist 0.41 (prior 1.42).
    "robust-seg": Recipe(
        "robust-seg",
        "robust, wider, with the pathway's own segmentation loss (uses the segmentation; 44% on the yellow mat)",
        ROBUST_SEG,
    ),
    # robust-seg with the pathway's convolutions replaced by the stem and first five blocks of
    # ImageNet EfficientNet-Lite0 (weights from a registry package, fine-tuned at the pathway's lr;
    # model/network/pretrained.py), and 2600 steps (166k samples) so that its slower step fits the
    # hour. Tiny geosem, seed 0, 200 demos, 58.9 min with stage 1: base 49/50 = 98% [90, 100],
    # b1 36/50 = 72% [58, 83], b2 3/50 = 6% [2, 16], d 17/50 = 34% [22, 48].
    "robust-imagenet": Recipe(
        "robust-imagenet",
        "robust-seg with an ImageNet EfficientNet-Lite0 pathway, fine-tuned (uses the segmentation; 72% on the yellow mat)",
        ROBUST_IMAGENET,
    ),
    # robust-imagenet with the experts reading the TCP's height above the predicted reference
    # point (model.state_height=waypoint: the grasp while the gripper is open, the place once
    # closed) instead of its absolute height, so that a raised table no longer leaves the arm
    # hovering above an object the localiser found. Tiny geosem, seed 0, 200 demos: base 49/50 =
    # 98% [90, 100], b1 27/50 = 54% [40, 67], b2 1/50 = 2% [0, 10], d 48/50 = 96% [87, 99]; seed 1:
    # 92%, 78%, 0%, 72%.
    "robust-height": Recipe(
        "robust-height",
        "robust-imagenet, the experts reading the TCP's height above the predicted point (uses the segmentation; 96% on the raised table)",
        {**ROBUST_IMAGENET, "model.state_height": "waypoint"},
    ),
    # robust-height with half of the random background textures thresholded to two full-contrast
    # colours (train.augment_background_sharp=0.5: hard edges of random cells, a pattern of no
    # particular mat; model/training/augment.py). Chosen on the selection scenes (v1, v2, v3: 238
    # successes of 300 against robust-height's 232). Tiny geosem, seed 0, 200 demos: base 49/50 =
    # 98% [90, 100], b1 29/50 = 58% [44, 71], b2 18/50 = 36% [24, 50], d 45/50 = 90% [79, 96];
    # seed 1: 96%, 84%, 50%, 82%.
    "robust-sharp": Recipe(
        "robust-sharp",
        "robust-height, half of its random backgrounds sharp two-colour cells (uses the segmentation; 36% on the checker mat)",
        ROBUST_SHARP,
    ),
    # One recipe for every task of the suite (docs/results.md, "One recipe for the suite"): the
    # pathway recipe with its convolutions FiLM-conditioned on the instruction, the waypoint head
    # also regressing the orientation at the place point (pick-pour's tilt; for a pick-and-place,
    # the hand's pose at the release), and beside every clean batch a recoloured copy whose
    # instruction names the permuted colours (train.augment_recolor: the pathway must read which
    # colour the words name). The recolouring reads the recorded instance ids: a labelled arm.
    "grounded": Recipe(
        "grounded",
        "pathway, instruction-conditioned, with recoloured copies whose words follow the colours, and the pour's tilt (uses the instance ids)",
        GROUNDED,
    ),
    # robust-sharp with grounded's instruction levers: FiLM on the clause of the grasp phase
    # (pixel_film_phases=3), the orientation at the place point, and the recoloured stream, whose
    # copies also get the random backgrounds. Tiny geosem, seed 0: easy-pick from 200 base demos,
    # base 48/50 = 96% [87, 99], b1 31/50 = 62% [48, 74], b2 31/50 = 62% [48, 74], d 45/50 = 90%
    # [79, 96] (robust-sharp: 98, 58, 36, 90); multi-goal from 500 demos 3/50 = 6% [2, 16], goals
    # met 23% (grounded from 200: 0/50, 11%).
    "grounded-sharp": Recipe(
        "grounded-sharp",
        "robust-sharp, instruction-conditioned on the clause of each grasp, with recoloured copies and the pour's tilt (uses the segmentation and instance ids)",
        GROUNDED_SHARP,
    ),
    # grounded-sharp with the cameras' depth as the pathway's fourth input channel (model.pixel_depth):
    # an RGB-D arm, labelled (the paper's model sees RGB only). Tiny geosem, easy-pick from 200 base
    # demos, seed 0: base 98%, b1 84%, b2 74%, d 86%; seed 1: 90, 18, 36, 84 (docs/history.md): over
    # both seeds level with grounded-sharp.
    "grounded-rgbd": Recipe(
        "grounded-rgbd",
        "grounded-sharp with the cameras' depth as the pathway's fourth channel: an RGB-D arm (uses depth at inference)",
        {**GROUNDED_SHARP, "model.pixel_depth": True},
    ),
    # The paper's path: no pixel pathway, the current frame enters only as the frozen latent; the
    # preset's sizes and training defaults as they are. Its tiny policies reach for where objects
    # usually are, and stay near 0% on easy-pick.
    "paper": Recipe(
        "paper",
        "the paper's path: the frame only as the frozen latent (near 0% on easy-pick)",
        {},
    ),
}


DEFAULT_RECIPE = "pathway"


def recipe_overrides(name: str | None) -> dict[str, object]:
    """The overrides of the recipe `name` (none for None); an unknown name is a ValueError that
    lists the known ones."""
    if name is None:
        return {}
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; expected one of {', '.join(RECIPES)}")
    return dict(RECIPES[name].overrides)
