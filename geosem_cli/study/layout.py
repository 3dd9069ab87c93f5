"""The study folder: where each stage's outputs lie, and what the report reads back from them."""

from __future__ import annotations

import json
from pathlib import Path

from sim.tasks import SCENES  # every scene is evaluated

from geosem_cli.study.options import StudyOptions, alt_label


class StudyFolder:
    """The study folder of a set of options: data, run folders, evaluation groups, the stage log."""

    def __init__(self, options: StudyOptions):
        self.options = options
        self.out = options.out
        self.out.mkdir(parents=True, exist_ok=True)
        self.stages_file = self.out / "stages.json"
        self.stages = json.loads(self.stages_file.read_text()) if self.stages_file.exists() else {}

    def data(self, task: str) -> Path:
        return self.out / "data" / f"{task}.hdf5"

    def arms(self) -> list[str]:
        """What the report compares: every variant, then every --alternative (a geosem variant)."""
        return [*self.options.variants, *(alt_label(name) for name, _ in self.options.alternatives)]

    def runs(self) -> list[tuple[str, int, Path]]:
        """(arm, seed, run folder) of every training run: every variant at every seed, then every
        --alternative at the first seed."""
        o = self.options
        runs = [(v, s, self.run_dir(v, s)) for v in o.variants for s in o.seeds]
        seed = o.seeds[0]
        return runs + [(alt_label(name), seed, self.run_dir(alt_label(name), seed)) for name, _ in o.alternatives]

    def run_dir(self, arm: str, seed: int) -> Path:
        return self.out / "runs" / f"{arm}-s{seed}"

    def stage1(self, seed: int) -> Path:
        """The run that trains the stage-1 autoencoder of a seed: the first variant's. Every other
        variant of that seed reuses it (`geosem train --autoencoder`), as the paper's variants share
        one frozen VAE, so their differences are the WAM stage's alone."""
        return self.run_dir(self.options.variants[0], seed)

    def eval_groups(self) -> list[tuple[tuple[str, ...], int, Path]]:
        """(scenes, episodes per cell, output folder) of every evaluation call: one for all scenes,
        or, with --shifted-episodes, the base scenes and the shifted ones (b1, b2, d) apart."""
        o = self.options
        shifted = o.shifted_episodes
        if shifted is None or shifted == o.eval_episodes:
            return [(SCENES, o.eval_episodes, self.out / "eval")]
        return [(("base",), o.eval_episodes, self.out / "eval"),
                (tuple(s for s in SCENES if s != "base"), shifted, self.out / "eval-shifted")]

    def records(self) -> list[dict]:
        """Every evaluated episode of every evaluation call (eval_info.json's records, version 1)."""
        files = [out / "eval_info.json" for _, _, out in self.eval_groups()]
        return [r for f in files if f.exists() for r in json.loads(f.read_text())["episodes"]]
