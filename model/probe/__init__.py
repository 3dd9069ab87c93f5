"""Frozen-backbone probing: does a checkpoint's video expert encode depth and object classes?

The paper's representation analysis (Fig. 3 and the paragraph after Table 2) freezes the
backbone, reads the tokens of an intermediate video block, trains "a simple depth probe" on them
and shows that the tokens cluster by semantic class. This package makes both measurable and
comparable across checkpoints:

    dataset ─ select_samples ─> SampleSet (train / held-out *episodes*, seeded)       samples.py
            └ load_targets ───> RGB, depth and segmentation mosaics of those samples
    checkpoint ─ TokenExtractor (cached by FeatureCache) ─> {layer: (S, N, D)}          features.py
                 current-frame tokens, computed as the deployed policy computes them
                 (no future frame, no noise)
    tokens + depth ─ fit_depth_probe / probe_depth ─> AbsRel, RMSE, delta < 1.25^k      depth.py
    tokens + seg   ─ probe_clusters (model.probe.clustering) ─> silhouette, kNN, linear acc   clusters.py
    run_probe: every checkpoint on the identical samples with the identical probe       report.py
               recipe, figures (plots.py) and probe.json; ProbeConfig in config.py.

Only training-episode samples ever fit anything (feature standardization, probe weights, kNN
reference set, logistic regression); held-out-episode samples are only predicted.
"""

from model.training.checkpoint import file_fingerprint  # re-exported: the probe's cache keys use it
from model.probe.clusters import probe_clusters
from model.probe.config import PROBES, DepthProbeConfig, ProbeConfig, ProbeInputError, parse_layer, resolve_layers
from model.probe.depth import (
    DEPTH_METRICS,
    FittedDepthProbe,
    camera_metrics,
    depth_metrics,
    depth_prior,
    fit_depth_probe,
    probe_depth,
)
from model.probe.features import (
    EXTRACTION_VERSION,
    FeatureCache,
    TokenExtractor,
    TokenFeatures,
    checkpoint_fingerprint,
    dataset_fingerprint,
    default_cache_dir,
    features_for,
)
from model.probe.report import CheckpointResult, format_table, probe_checkpoints, run_probe
from model.probe.samples import (
    SampleSet,
    Targets,
    depth_size,
    load_targets,
    read_observations,
    resize_depth,
    select_samples,
    valid_depth,
)

__all__ = [
    "PROBES", "DEPTH_METRICS", "EXTRACTION_VERSION", "CheckpointResult", "DepthProbeConfig", "FeatureCache",
    "FittedDepthProbe", "ProbeConfig", "ProbeInputError", "SampleSet", "Targets", "TokenExtractor",
    "TokenFeatures", "camera_metrics", "checkpoint_fingerprint", "dataset_fingerprint", "default_cache_dir",
    "depth_metrics", "depth_prior", "depth_size", "features_for", "file_fingerprint", "fit_depth_probe",
    "format_table", "load_targets", "parse_layer", "probe_checkpoints", "probe_clusters", "probe_depth",
    "read_observations", "resize_depth", "resolve_layers", "run_probe", "select_samples", "valid_depth",
]
