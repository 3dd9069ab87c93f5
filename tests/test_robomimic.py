"""A fresh dataset read by robomimic's own code: its dataset-info script, its metadata readers and
its SequenceDataset with the default keys (actions, rewards, dones) and depth with a channel axis.

robomimic is installed without its dependencies (scripts/setup.sh): they would replace the
pinned torch. Two of its modules cannot be imported here, and the test says where it works around
them instead of skipping:
- robomimic.utils.file_utils imports robomimic.algo, whose models import torchvision (not
  installed; no torchvision build matches torch 2.13). Its two dataset readers are plain h5py
  functions, so they are taken from file_utils.py's own source and run on the file.
- robomimic.utils.dataset needs termcolor (through log_utils), which the test extra installs.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np
import pytest

from geosem_common import schema

robomimic = pytest.importorskip("robomimic", reason="robomimic is installed by scripts/setup.sh (pip --no-deps)")
ObsUtils = pytest.importorskip("robomimic.utils.obs_utils")

ROOT = Path(robomimic.__file__).parent
LOW_DIM = list(schema.STATE_KEYS)
RGB = [f"{c}_rgb" for c in schema.CAMERAS]
DEPTH = [f"{c}_depth" for c in schema.CAMERAS]
# what robomimic's modalities do not cover (class ids, instance ids, camera poses) is low-dimensional to it
OTHER = [f"{c}_{m}" for c in schema.CAMERAS for m in ("seg", "instance", "extrinsics")]


@pytest.fixture(autouse=True)
def modalities():
    ObsUtils.initialize_obs_modality_mapping_from_dict({"low_dim": LOW_DIM + OTHER, "rgb": RGB, "depth": DEPTH})


def file_utils_function(name: str):
    """A function of robomimic/utils/file_utils.py, compiled from its source (see the module docstring)."""
    source = (ROOT / "utils" / "file_utils.py").read_text()
    node = next(n for n in ast.parse(source).body if isinstance(n, ast.FunctionDef) and n.name == name)
    namespace = {"os": os, "h5py": h5py, "json": json, "np": np, "OrderedDict": OrderedDict, "ObsUtils": ObsUtils}
    exec(compile(ast.Module([node], []), str(ROOT / "utils" / "file_utils.py"), "exec"), namespace)
    return namespace[name]


def test_robomimics_dataset_info_script_reads_a_fresh_dataset(tiny_dataset):
    script = ROOT / "scripts" / "get_dataset_info.py"
    done = subprocess.run([sys.executable, str(script), "--dataset", str(tiny_dataset)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    info = schema.validate(tiny_dataset)
    assert f"total transitions: {sum(info.lengths)}" in done.stdout
    assert f"total trajectories: {len(info.episodes)}" in done.stdout
    assert "filter key train with 3 demos" in done.stdout and "filter key valid with 1 demos" in done.stdout
    assert '"env_name": "easy-pick"' in done.stdout
    assert "observation key third_depth with shape" in done.stdout


def test_robomimics_metadata_readers(tiny_dataset):
    env_meta = file_utils_function("get_env_metadata_from_dataset")(str(tiny_dataset))
    kwargs = env_meta["env_kwargs"]
    assert env_meta["env_name"] == "easy-pick" and env_meta["type"] == schema.ENV_TYPE
    assert (kwargs["task"], kwargs["scene"], kwargs["control_hz"], kwargs["cameras"]) == (
        "easy-pick", "base", 10.0, list(schema.CAMERAS))
    shape_meta = file_utils_function("get_shape_metadata_from_dataset")(str(tiny_dataset))
    res = schema.validate(tiny_dataset).resolution
    assert shape_meta["ac_dim"] == schema.ACTION_DIM and shape_meta["use_images"]
    shapes = shape_meta["all_shapes"]
    assert shapes["third_depth"] == [1, *res] and shapes["wrist_rgb"] == [3, *res]  # channel first, as it processes
    assert shapes["joint_pos"] == [7]


def test_robomimics_sequence_dataset_with_its_default_keys(tiny_dataset):
    pytest.importorskip("termcolor", reason="robomimic.utils.dataset imports termcolor (the test extra has it)")
    from robomimic.utils.dataset import SequenceDataset

    ds = SequenceDataset(str(tiny_dataset), obs_keys=LOW_DIM + RGB + DEPTH,
                         dataset_keys=("actions", "rewards", "dones"), load_next_obs=False, frame_stack=1,
                         seq_length=4, pad_seq_length=True, hdf5_cache_mode=None, filter_by_attribute="train")
    assert ds.n_demos == 3 and len(ds) > 0
    item = ds[len(ds) - 1]  # the last window: the episode's end, where the reward is
    assert item["actions"].shape == (4, schema.ACTION_DIM)
    res = schema.validate(tiny_dataset).resolution
    assert item["obs"]["third_depth"].shape == (4, *res, 1)  # stored (H, W, 1); robomimic moves the channel
    assert ObsUtils.process_obs(item["obs"]["third_depth"], obs_modality="depth").shape == (4, 1, *res)
    with h5py.File(tiny_dataset, "r") as f:
        for name in f["data"]:
            rewards = f[f"data/{name}/rewards"][()]
            assert rewards.sum() == 1.0 and rewards[-1] == 1.0  # sparse success on the last step
        assert f["data"].attrs["total"] == sum(schema.validate(tiny_dataset).lengths)
