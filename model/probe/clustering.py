"""Token clustering: do a frozen backbone's tokens separate by semantic class?

The paper's Figure 3(a, b) shows a 2D embedding of middle-layer video tokens coloured by class
and reads "clearer class clustering" off it. This module turns that into numbers computed the
same way for every checkpoint:

1. `token_labels`: each token gets the majority semantic class of the pixels it covers; tokens
   whose majority covers less than `purity` of their pixels straddle a boundary and are dropped
   (the count kept is reported, so two checkpoints with different token grids stay comparable).
2. `cluster_metrics`: silhouette score of the held-out tokens, k-nearest-neighbour accuracy with
   training-episode tokens as the reference set and held-out-episode tokens as the queries, and
   the accuracy of a linear (logistic-regression) probe fitted on training tokens only. The
   majority-class rate of the query set is reported next to them as the chance level. Tabletop
   images are mostly table, so plain accuracy starts high; the balanced accuracy (mean recall
   per class, chance = 1 / classes) is reported too and is the one to compare.
3. `embed_2d` + `plot_embeddings`: the figure, PCA by default (fast, deterministic), t-SNE on
   request.

Features are standardized per channel with training-token statistics before any metric, so the
arbitrary scale of one checkpoint's activations does not favour it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

# sklearn and matplotlib are imported inside the functions that use them: together they take
# seconds to import, and only a probe run (not training or the policy) reaches this module.

EMBEDDINGS = ("pca", "tsne")


@dataclass
class ClusterConfig:
    purity: float = 0.75  # a token is labelled only if >= 75% of its pixels share one class
    knn_k: int = 10
    # Caps keep the sklearn fits at seconds on a CPU: tokens are subsampled (seeded) beyond them.
    max_fit_tokens: int = 20000
    max_silhouette_tokens: int = 4000
    embed: str = "pca"
    embed_tokens_per_class: int = 200  # per class, so rare objects are visible next to the table
    seed: int = 0

    def __post_init__(self):
        if not 0.0 < self.purity <= 1.0:
            raise ValueError(f"purity ({self.purity}) must be in (0, 1]")
        if self.knn_k < 1:
            raise ValueError(f"knn_k ({self.knn_k}) must be >= 1")
        if self.max_fit_tokens < 2 or self.max_silhouette_tokens < 2:
            raise ValueError(
                f"max_fit_tokens ({self.max_fit_tokens}) and max_silhouette_tokens "
                f"({self.max_silhouette_tokens}) must be >= 2"
            )
        if self.embed not in EMBEDDINGS:
            raise ValueError(f"embed ({self.embed!r}) must be one of {EMBEDDINGS}")
        if self.embed_tokens_per_class < 1:
            raise ValueError(f"embed_tokens_per_class ({self.embed_tokens_per_class}) must be >= 1")


def token_pixel_index(height: int, width: int, grid: tuple[int, int]) -> np.ndarray:
    """(H, W) int64: the row-major index of the token whose cell covers each pixel.

    The token grid (h, w) tiles the image mosaic evenly; when H or W is not a multiple of the
    grid, cell borders fall at floor(y * h / H), which is what a strided patch embedding on a
    resized image covers.
    """
    h, w = grid
    rows = (np.arange(height) * h) // height  # (H,)
    cols = (np.arange(width) * w) // width  # (W,)
    return rows[:, None] * w + cols[None, :]  # (H, W)


def token_labels(seg: np.ndarray, grid: tuple[int, int], num_classes: int, purity: float):
    """Majority class per token.

    seg: (S, H, W) integer class ids of the mosaic each token grid tiles.
    Returns (labels, purities): (S, N) int64 with -1 where the majority share is below
    `purity`, and (S, N) float32 majority shares.
    """
    S, H, W = seg.shape
    N = grid[0] * grid[1]
    cell = token_pixel_index(H, W, grid)  # (H, W)
    # One bincount over (sample, token, class) instead of a one-hot (S, H, W, C) tensor.
    flat = (np.arange(S)[:, None, None] * N + cell[None]) * num_classes + seg.astype(np.int64)
    counts = np.bincount(flat.ravel(), minlength=S * N * num_classes).reshape(S, N, num_classes)
    majority = counts.argmax(-1)  # (S, N)
    share = counts.max(-1) / np.maximum(counts.sum(-1), 1)  # (S, N)
    labels = np.where(share >= purity, majority, -1)
    return labels.astype(np.int64), share.astype(np.float32)


def _subsample(n: int, cap: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, cap, replace=False)) if n > cap else np.arange(n)


def standardize(fit: np.ndarray, *others: np.ndarray):
    """Per-channel z-score with statistics of `fit` only (the held-out set never shapes them)."""
    mean = fit.mean(0, keepdims=True)
    std = fit.std(0, keepdims=True) + 1e-6
    return tuple((x - mean) / std for x in (fit, *others))


def cluster_metrics(
    fit_x: np.ndarray, fit_y: np.ndarray, query_x: np.ndarray, query_y: np.ndarray, cfg: ClusterConfig
) -> dict:
    """Class separability of labelled tokens.

    fit_x (Nf, D), fit_y (Nf,): tokens of training episodes (kNN reference set, probe fit set).
    query_x (Nq, D), query_y (Nq,): tokens of held-out episodes, only ever predicted.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score, silhouette_score
    from sklearn.neighbors import KNeighborsClassifier

    rng = np.random.default_rng(cfg.seed)
    out = {
        "fit_tokens": int(len(fit_y)),
        "query_tokens": int(len(query_y)),
        "classes": sorted(int(c) for c in np.unique(np.concatenate([fit_y, query_y]))),
    }
    if len(fit_y) < 2 or len(query_y) < 1 or len(np.unique(fit_y)) < 2:
        # Nothing to separate: every metric is undefined rather than perfect.
        out.update(silhouette=float("nan"), knn_acc=float("nan"), knn_bal_acc=float("nan"),
                   linear_acc=float("nan"), linear_bal_acc=float("nan"), chance_acc=float("nan"),
                   chance_bal_acc=float("nan"))
        return out
    keep = _subsample(len(fit_y), cfg.max_fit_tokens, rng)
    fit_x, fit_y = fit_x[keep], fit_y[keep]
    fit_x, query_x = standardize(fit_x.astype(np.float64), query_x.astype(np.float64))

    knn = KNeighborsClassifier(n_neighbors=min(cfg.knn_k, len(fit_y))).fit(fit_x, fit_y)
    knn_pred = knn.predict(query_x)
    # lbfgs on standardized features converges in a few hundred iterations on these sizes;
    # C=1.0 is sklearn's default L2 strength, kept fixed so every checkpoint gets the same probe.
    lin = LogisticRegression(max_iter=300, C=1.0).fit(fit_x, fit_y)
    lin_pred = lin.predict(query_x)
    values, counts = np.unique(fit_y, return_counts=True)
    majority = values[counts.argmax()]

    with warnings.catch_warnings():
        # A class present in the fit set but absent from the held-out episodes is expected here.
        warnings.filterwarnings("ignore", message="y_pred contains classes not in y_true")
        knn_bal = float(balanced_accuracy_score(query_y, knn_pred))
        lin_bal = float(balanced_accuracy_score(query_y, lin_pred))

    sil = float("nan")
    if len(np.unique(query_y)) >= 2:
        pick = _subsample(len(query_y), cfg.max_silhouette_tokens, rng)
        if len(np.unique(query_y[pick])) >= 2:
            sil = float(silhouette_score(query_x[pick], query_y[pick], metric="euclidean"))
    out.update(
        silhouette=sil,
        knn_acc=float((knn_pred == query_y).mean()),
        knn_bal_acc=knn_bal,
        linear_acc=float((lin_pred == query_y).mean()),
        linear_bal_acc=lin_bal,
        chance_acc=float((query_y == majority).mean()),
        # Balanced accuracy of any constant or label-blind guess is 1 / (classes in the query set).
        chance_bal_acc=float(1.0 / len(np.unique(query_y))),
    )
    return out


def balanced_pick(labels: np.ndarray, per_class: int, seed: int) -> np.ndarray:
    """Indices of at most `per_class` items of each label (seeded), sorted."""
    rng = np.random.default_rng(seed)
    picks = []
    for c in np.unique(labels):
        idx = np.flatnonzero(labels == c)
        picks.append(rng.choice(idx, min(per_class, len(idx)), replace=False))
    return np.sort(np.concatenate(picks)) if picks else np.zeros(0, np.int64)


def embed_2d(x: np.ndarray, method: str = "pca", seed: int = 0) -> np.ndarray:
    """(n, D) -> (n, 2) embedding for the figure (standardized first, as the metrics are)."""
    if method not in EMBEDDINGS:
        raise ValueError(f"embedding {method!r} is not one of {EMBEDDINGS}")
    x = standardize(x.astype(np.float64))[0]
    if len(x) < 3:
        return np.zeros((len(x), 2))
    if method == "pca":
        from sklearn.decomposition import PCA

        return PCA(n_components=2, random_state=seed).fit_transform(x)
    from sklearn.manifold import TSNE

    # Perplexity must stay below n / 3 for sklearn; 30 is its default for larger sets.
    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3.0)))
    return TSNE(n_components=2, init="pca", perplexity=perplexity, random_state=seed).fit_transform(x)


def plot_embeddings(panels: list[tuple[str, np.ndarray, np.ndarray]], class_names, path, method: str):
    """One scatter panel per checkpoint: panels = [(title, xy (n, 2), labels (n,))]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    present = sorted({int(c) for _, _, y in panels for c in np.unique(y)})
    for ax, (title, xy, y) in zip(axes[0], panels):
        for c in present:
            m = y == c
            if m.any():
                ax.scatter(xy[m, 0], xy[m, 1], s=6, color=cmap(c % 10), label=class_names[c], alpha=0.7)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    handles, labels = axes[0][0].get_legend_handles_labels()
    for ax in axes[0][1:]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 9), fontsize=8, markerscale=2)
    fig.suptitle(f"video tokens, {method.upper()} embedding, coloured by class", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(path, dpi=110, format="png")  # the path may be a partial name, without .png
    plt.close(fig)
