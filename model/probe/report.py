"""The whole probe: every checkpoint on identical samples with the identical recipe, probe.json,
the figures and the table."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from geosem_common import schema
from geosem_common.lifetime import partial_path
from geosem_common.outputs import disk_writes, remove_quietly
from model.probe.clustering import plot_embeddings
from model.training.device import check_device
from model.probe.clusters import probe_clusters
from model.probe.config import ProbeConfig, ProbeInputError, resolve_layers
from model.probe.depth import camera_metrics, depth_metrics, depth_prior, probe_depth
from model.probe.features import FeatureCache, TokenExtractor, dataset_fingerprint, default_cache_dir, features_for
from model.probe.plots import plot_depth, plot_layer_curves
from model.probe.samples import SampleSet, Targets, load_targets, read_observations, select_samples


@dataclass
class CheckpointResult:
    name: str
    fingerprint: str
    num_layers: int
    grid: tuple[int, int]
    dim: int
    layers: dict[int, dict] = field(default_factory=dict)  # layer -> {"depth": {...}, "cluster": {...}}
    extracted: bool = True
    figure_layer: int | None = None
    seconds: dict = field(default_factory=dict)  # wall time of extraction, depth probe, clustering


def _label(name: str) -> str:
    """The checkpoint as the user named it: unique where the folder names are not
    (runA/export and runB/export)."""
    return str(name).rstrip("/") or str(name)


def _skipped(info: schema.DatasetInfo, log) -> dict:
    """What this dataset cannot be probed for (and why); nothing at all is an error."""
    if not (info.has_depth or info.has_seg):
        raise ProbeInputError(
            f"{info.path} has neither depth nor segmentation observations, so there is nothing to probe"
        )
    skipped = {}
    if not info.has_depth:
        skipped["depth"] = f"{info.path.name} has no depth observations"
        log(f"note: depth probe skipped: {skipped['depth']}")
    if not info.has_seg:
        skipped["cluster"] = f"{info.path.name} has no segmentation observations"
        log(f"note: token clustering skipped: {skipped['cluster']}")
    return skipped


@dataclass
class _Shared:
    """What every checkpoint of one probe run is probed on and with, and what the figures collect
    (held-out depth predictions and cluster panels at each checkpoint's figure layer)."""

    cfg: ProbeConfig
    samples: SampleSet
    samples_key: str
    targets: Targets
    cameras: tuple[str, ...]
    observations: object  # () -> the samples' observations, read once when first needed
    cache: FeatureCache | None
    bar: object  # tqdm factory or None
    depth_preds: list = field(default_factory=list)
    panels: list = field(default_factory=list)


def _probe_layer(res: CheckpointResult, layer: int, tok: np.ndarray, grid, run: _Shared) -> dict:
    """Depth probe and clustering of one layer's tokens; their wall times go to res.seconds."""
    entry = {}
    t_d = time.perf_counter()
    if run.targets.depth is not None:
        pb = run.bar(total=run.cfg.depth.steps, desc=f"depth probe {res.name} L{layer}") if run.bar else None
        entry["depth"], pred = probe_depth(tok, grid, run.targets.depth, run.samples, run.cfg.depth, pb,
                                           cameras=run.cameras)
        if pb is not None:
            pb.close()
        if layer == res.figure_layer:
            run.depth_preds.append(pred)
    t_c = time.perf_counter()
    res.seconds["depth"] += t_c - t_d
    if run.targets.seg is not None:
        entry["cluster"], panel = probe_clusters(tok, grid, run.targets.seg, run.samples, run.cfg.cluster)
        if layer == res.figure_layer:
            run.panels.append((f"{res.name} (layer {layer})", *panel))
    res.seconds["cluster"] += time.perf_counter() - t_c
    return entry


def _probe_checkpoint(ex, layers: list[int], run: _Shared) -> CheckpointResult:
    """Tokens of one checkpoint (cached or extracted), then every requested layer probed."""
    t_ex = time.perf_counter()
    feats, extracted = features_for(ex, layers, run.samples, run.samples_key, run.observations, run.cache,
                                    run.cfg.extract_batch, run.bar)
    res = CheckpointResult(_label(ex.name), ex.fingerprint, feats.num_layers, feats.grid,
                           int(next(iter(feats.tokens.values())).shape[-1]), extracted=extracted)
    res.seconds = {"extract": time.perf_counter() - t_ex, "depth": 0.0, "cluster": 0.0}
    res.figure_layer = layers[len(layers) // 2] if run.cfg.layer == "all" else layers[0]
    for layer in layers:
        res.layers[layer] = _probe_layer(res, layer, feats.tokens[layer], feats.grid, run)
    return res


FIGURES = {"depth": "probe_depth.png", "clusters": "probe_clusters.png", "layers": "probe_layers.png"}


def _draw_figures(out: Path, results: list[CheckpointResult], run: _Shared) -> dict:
    """probe_depth.png (held-out rows), probe_clusters.png, probe_layers.png (several layers),
    each drawn to its partial_path; run_probe renames them with probe.json."""
    targets, cfg = run.targets, run.cfg
    names = {}
    held = run.samples.heldout_idx
    if targets.depth is not None:
        rows = held[np.linspace(0, len(held) - 1, min(cfg.figure_rows, len(held))).round().astype(int)]
        pos = np.searchsorted(held, rows)
        names["depth"] = FIGURES["depth"]
        plot_depth(targets.rgb[rows], [p[pos] for p in run.depth_preds], targets.depth[rows],
                   [f"{r.name} L{r.figure_layer}" for r in results], partial_path(out / names["depth"]))
    if targets.seg is not None:
        names["clusters"] = FIGURES["clusters"]
        plot_embeddings(run.panels, schema.CLASS_NAMES, partial_path(out / names["clusters"]), cfg.cluster.embed)
    if any(len(r.layers) > 1 for r in results):
        names["layers"] = FIGURES["layers"]
        plot_layer_curves(results, partial_path(out / names["layers"]))
    return names


def _prior_row(targets: Targets, samples: SampleSet, cameras) -> dict | None:
    """The token-free per-pixel prior's metrics on the held-out frames (the table's last row)."""
    if targets.depth is None:
        return None
    held = samples.heldout_idx
    prior_pred = np.broadcast_to(depth_prior(targets.depth[samples.train_idx]), targets.depth[held].shape)
    prior = depth_metrics(prior_pred, targets.depth[held])
    prior["per_camera"] = camera_metrics(prior_pred, targets.depth[held], cameras)
    return prior


def run_probe(
    checkpoints: list[str | Path],
    data: str | Path,
    out: str | Path,
    cfg: ProbeConfig,
    cache_dir: Path | None = None,
    extractor_factory=TokenExtractor,
    progress: bool = True,
    log=print,
) -> dict:
    """Probe every checkpoint on identical samples with identical probe recipes; write the report.

    Returns the probe.json content. `extractor_factory(path, device)` builds a TokenExtractor
    (tests pass one with planted features).
    """
    t0 = time.perf_counter()
    out = Path(out)
    info = schema.validate(data)
    extractors = [extractor_factory(Path(c), cfg.device) for c in checkpoints]  # no weights loaded yet
    for ex in extractors:
        trained = getattr(ex, "resolution", None)
        if trained is not None and (trained, trained) != tuple(info.resolution):
            raise ProbeInputError(
                f"{_label(ex.name)} was trained on {trained}x{trained} images, but {info.path} holds "
                f"{info.resolution[0]}x{info.resolution[1]}; probe it on data collected at its resolution")
    skipped = _skipped(info, log)

    samples = select_samples(info, cfg.samples, cfg.heldout_fraction, cfg.seed)
    targets = load_targets(info, samples, cfg.depth.height)
    observations = None

    def get_obs():  # read from the file only when some checkpoint misses the cache
        nonlocal observations
        if observations is None:
            observations = read_observations(info.path, samples, info.cameras)
        return observations

    bar = (lambda **kw: tqdm(**kw, leave=False)) if progress else None
    # Check every layer request before any extraction, so a typo fails in seconds.
    plan = [resolve_layers(cfg.layer, ex.num_layers, _label(ex.name)) for ex in extractors]
    run = _Shared(cfg, samples, samples.key(dataset_fingerprint(info.path)), targets, info.cameras, get_obs,
                  FeatureCache(cache_dir) if cache_dir is not None else None, bar)
    results = [_probe_checkpoint(ex, layers, run) for ex, layers in zip(extractors, plan)]

    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)  # only now: a refused input leaves no folder behind
    staged = [partial_path(out / name) for name in ("probe.json", *FIGURES.values())]
    try:
        with disk_writes(out, kept="nothing was written (free some space and run it again)"):
            drawn = _draw_figures(out, results, run)
            report = {
                "dataset": str(info.path),
                "config": asdict(cfg),
                "samples": samples.to_dict() | {"num_train": int(len(samples.train_idx)),
                                                "num_heldout": int(len(samples.heldout_idx))},
                "depth_resolution": list(targets.depth.shape[1:]) if targets.depth is not None else None,
                "skipped": skipped,
                "depth_prior": _prior_row(targets, samples, info.cameras),
                "checkpoints": [_result_dict(r) for r in results],
                "figures": drawn,
                "seconds": round(time.perf_counter() - t0, 2),
            }
            staged[0].write_text(json.dumps(_nan_to_none(report), indent=2, default=_json_default))
        for name in drawn.values():  # all or nothing: renames take no space
            os.replace(partial_path(out / name), out / name)
        os.replace(staged[0], out / "probe.json")
    except BaseException:
        for p in staged:
            remove_quietly(p)
        if made and not any(out.iterdir()):
            out.rmdir()
        raise
    return report


def probe_checkpoints(checkpoints: list[str | Path], data: str | Path, out: str | Path, cfg: ProbeConfig,
                      cache: Path | None = None, use_cache: bool = True, threads: int = 0, progress: bool = True,
                      log=print) -> dict:
    """`geosem probe`: torch threads, the device check, the feature cache (default
    ~/.cache/geosem/probe), then run_probe."""
    if threads < 0:
        raise ProbeInputError(f"--threads must be >= 0, got {threads}")
    if threads:
        torch.set_num_threads(threads)
    try:
        check_device(cfg.device)
    except ValueError as e:
        raise ProbeInputError(str(e)) from None
    cache_dir = (cache or default_cache_dir()) if use_cache else None
    return run_probe(checkpoints, data, out, cfg, cache_dir=cache_dir, progress=progress, log=log)


def _nan_to_none(o):
    """Undefined metrics (a single class, no valid pixel) become JSON null, not the non-standard NaN."""
    if isinstance(o, dict):
        return {k: _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _result_dict(r: CheckpointResult) -> dict:
    return {
        "name": r.name,
        "fingerprint": r.fingerprint,
        "num_layers": r.num_layers,
        "token_grid": list(r.grid),
        "token_dim": r.dim,
        "extracted": r.extracted,
        "figure_layer": r.figure_layer,
        "layers": {str(k): v for k, v in r.layers.items()},
        "seconds": {k: round(v, 2) for k, v in r.seconds.items()},
    }


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


# --------------------------------------------------------------------------------------------
# Table and figures


def format_table(report: dict) -> str:
    """Rows: checkpoint (x layer); columns: depth metrics, then clustering metrics."""
    cols = [("AbsRel", "depth", "abs_rel", "{:.3f}"), ("RMSE", "depth", "rmse", "{:.3f}"),
            ("d<1.25", "depth", "delta1", "{:.3f}"), ("d<1.25^2", "depth", "delta2", "{:.3f}"),
            ("d<1.25^3", "depth", "delta3", "{:.3f}"), ("silh", "cluster", "silhouette", "{:.3f}"),
            ("kNN", "cluster", "knn_acc", "{:.3f}"), ("kNN-bal", "cluster", "knn_bal_acc", "{:.3f}"),
            ("lin", "cluster", "linear_acc", "{:.3f}"), ("lin-bal", "cluster", "linear_bal_acc", "{:.3f}"),
            ("chance", "cluster", "chance_acc", "{:.3f}"), ("bal-chance", "cluster", "chance_bal_acc", "{:.3f}"),
            ("kept", "cluster", "kept_fraction", "{:.2f}")]
    rows = []
    for ck in report["checkpoints"]:
        for layer, entry in ck["layers"].items():
            cells = [ck["name"], str(layer), f"{ck['token_grid'][0]}x{ck['token_grid'][1]}"]
            for _, part, key, fmt in cols:
                v = entry.get(part, {}).get(key)
                cells.append("-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v))
            rows.append(cells)
    if report.get("depth_prior"):
        prior = report["depth_prior"]
        cells = ["(per-pixel mean depth)", "-", "-"]
        for _, part, key, fmt in cols:
            v = prior.get(key) if part == "depth" else None
            cells.append("-" if v is None else fmt.format(v))
        rows.append(cells)
    header = ["checkpoint", "layer", "grid"] + [c[0] for c in cols]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])
