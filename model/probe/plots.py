"""The probe's figures: depth predictions next to the ground truth, per-layer curves.

matplotlib is imported inside the functions: it is only needed when a figure is drawn, and it
must be switched to the Agg backend before pyplot is imported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geosem_common import schema
from model.probe.samples import valid_depth


def plot_depth(rgb: np.ndarray, preds: list[np.ndarray], gt: np.ndarray, names: list[str], path: Path):
    """Rows: held-out samples; columns: RGB | probe depth per checkpoint | ground truth (Fig. 3c).

    One colour scale per row, from the ground truth's valid pixels, so the columns compare.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, cols = len(gt), 2 + len(preds)
    aspect = gt.shape[2] / gt.shape[1]
    fig, axes = plt.subplots(n, cols, figsize=(cols * 1.6 * aspect, n * 1.6 + 0.4), squeeze=False)
    for i in range(n):
        valid = valid_depth(gt[i])
        lo, hi = (np.percentile(gt[i][valid], [1, 99]) if valid.any() else schema.DEPTH_RANGE)
        panels = [("RGB", rgb[i], None)] + [(nm, p[i], "d") for nm, p in zip(names, preds)] + [("ground truth", gt[i], "d")]
        for j, (title, img, kind) in enumerate(panels):
            ax = axes[i][j]
            if kind is None:
                ax.imshow(img)
            else:
                ax.imshow(img, cmap="magma_r", vmin=lo, vmax=hi, interpolation="nearest")
            if i == 0:
                ax.set_title(title, fontsize=7)
            ax.axis("off")
    fig.suptitle("depth probe on frozen video tokens, held-out episodes", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")  # the path may be a partial name, without .png
    plt.close(fig)


def plot_layer_curves(results: list, path: Path):
    """Per-layer AbsRel and kNN accuracy, one line per checkpoint (`--layer all`); results: the
    report's CheckpointResult of each checkpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for r in results:
        layers = sorted(r.layers)
        for ax, part, key in ((axes[0], "depth", "abs_rel"), (axes[1], "cluster", "knn_acc")):
            ys = [r.layers[k].get(part, {}).get(key, float("nan")) for k in layers]
            ax.plot(layers, ys, marker="o", label=r.name)
    axes[0].set_title("depth probe AbsRel (lower is better)", fontsize=9)
    axes[1].set_title("kNN class accuracy (higher is better)", fontsize=9)
    for ax in axes:
        ax.set_xlabel("video block")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")  # the path may be a partial name, without .png
    plt.close(fig)
