"""Shared fixtures: small real datasets collected with the project's own writer.

`tiny_dataset` is 4 easy-pick episodes at 48x48 (both cameras, every modality), collected once
per test session; training and probe tests read it like any user dataset.
`tiny_dataset_factory(task=..., episodes=..., resolution=..., scene=..., seed=...)` collects
(and caches for the session) other small datasets.
`tiny_run` is the tests' tiny model (tests/fakes.py) trained 6 steps on `tiny_dataset`, once per
session: (run folder, TrainSummary), for tests that read a trained run and leave it as it is.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, as the CLI does

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_dataset_factory(tmp_path_factory):
    from sim.collect import CollectConfig, collect

    cache: dict = {}

    def make(task: str = "easy-pick", episodes: int = 4, resolution: int = 48, scene: str = "base",
             seed: int = 0):
        key = (task, episodes, resolution, scene, seed)
        if key not in cache:
            folder = tmp_path_factory.mktemp("datasets")
            out = folder / f"{task}-{scene}-{episodes}x{resolution}-s{seed}.hdf5"
            collect(CollectConfig(task, episodes, out, scene=scene, workers=1, seed=seed,
                                  resolution=resolution))
            cache[key] = out
        return cache[key]

    return make


@pytest.fixture(scope="session")
def tiny_dataset(tiny_dataset_factory):
    """Path of a 4-episode easy-pick dataset at 48x48 (base scene, seed 0)."""
    return tiny_dataset_factory()


@pytest.fixture(scope="session")
def tiny_run(tiny_dataset, tmp_path_factory):
    import torch

    from fakes import tiny_config
    from model.training import train as T

    torch.set_num_threads(1)
    run_dir = tmp_path_factory.mktemp("tiny_run") / "run"
    summary = T.run(run_dir, tiny_config(tiny_dataset, steps=6, ckpt_every=6), progress=False)
    return run_dir, summary
