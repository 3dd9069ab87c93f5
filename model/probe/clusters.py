"""Token clustering on one layer: class labels of the tokens, metrics fitted on training
episodes and queried on held-out ones, and the 2D embedding of the figure."""

from __future__ import annotations

import numpy as np

from geosem_common import schema
from model.probe.clustering import ClusterConfig, balanced_pick, cluster_metrics, embed_2d, token_labels
from model.probe.samples import SampleSet


def probe_clusters(tokens: np.ndarray, grid, seg: np.ndarray, samples: SampleSet, cfg: ClusterConfig):
    """-> (metrics, (xy, labels) of the embedding drawn in the figure)."""
    S, N, D = tokens.shape
    labels, _ = token_labels(seg, grid, len(schema.CLASS_NAMES), cfg.purity)  # (S, N), -1 = dropped
    tr, te = samples.train_idx, samples.heldout_idx
    fit_x, fit_y = tokens[tr].reshape(-1, D), labels[tr].reshape(-1)
    q_x, q_y = tokens[te].reshape(-1, D), labels[te].reshape(-1)
    fit_x, fit_y = fit_x[fit_y >= 0], fit_y[fit_y >= 0]
    q_x, q_y = q_x[q_y >= 0], q_y[q_y >= 0]
    metrics = cluster_metrics(fit_x, fit_y, q_x, q_y, cfg)
    metrics["tokens_total"] = int(S * N)
    metrics["tokens_kept"] = int((labels >= 0).sum())
    metrics["kept_fraction"] = float((labels >= 0).mean())
    # The figure shows held-out tokens only, a class-balanced seeded subset.
    pick = balanced_pick(q_y, cfg.embed_tokens_per_class, cfg.seed)
    xy = embed_2d(q_x[pick], cfg.embed, cfg.seed) if len(pick) else np.zeros((0, 2))
    return metrics, (xy, q_y[pick])
