"""The grasp phase (waypoints.GraspPhase) and the clause FiLM reads for it (pixel_film_phases)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.network.config import make_config
from model.network.pixel_encoder import instruction_vector
from model.network.waypoints import GRIPPER_DIM, GraspPhase, grasp_phases

torch.set_num_threads(1)


def test_a_hold_counts_once_the_gripper_reopens_and_a_missed_grasp_never():
    counter = GraspPhase()
    openings = [0.08, 0.08, 0.044, 0.044, 0.079, 0.08, 0.0, 0.0, 0.08, 0.041, 0.08]
    assert [counter.update(o) for o in openings] == [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 2]
    counter.reset()
    assert counter.update(0.08) == 0


def test_the_phases_of_a_scripted_multi_goal_episode_step_at_each_release(tiny_dataset_factory):
    from model.training import data as D

    store = D.load_frames([tiny_dataset_factory("multi-goal", episodes=1, resolution=32)], load_depth=False,
                          load_seg=False)
    column = make_config("tiny", "geosem").gripper_column
    phase = grasp_phases(store.state[:, column], store.episode_start, store.episode_length)
    closed = store.actions[:, GRIPPER_DIM] >= 0.5
    releases = np.flatnonzero(closed[:-1] & ~closed[1:]) + 1  # the frames whose command opens the gripper
    assert len(releases) >= 2  # two goals at least, one release each
    assert phase[0] == 0 and np.all(np.diff(phase) >= 0) and phase.max() <= len(releases)
    for k, r in enumerate(releases):  # the count steps within the few frames the fingers take to open
        assert phase[r - 1] == k
        if r + 3 < len(phase):
            assert phase[r + 3] == k + 1


def test_an_instruction_parts_into_its_clauses_and_each_is_encoded_on_its_own():
    from model.network.text import TextEncoder, split_clauses

    text = "put the pink cube in the white bowl, the cyan cylinder in the black bowl and the red cube in the blue bowl"
    assert split_clauses(text) == ["put the pink cube in the white bowl", "the cyan cylinder in the black bowl",
                                   "the red cube in the blue bowl"]
    assert split_clauses("pick up the red cube") == ["pick up the red cube"]
    enc = TextEncoder()
    films = enc.clause_vectors([text, "pick up the red cube"], 4)
    assert films.shape == (2, 4, 384)
    for k, clause in enumerate(split_clauses(text)):
        assert torch.allclose(films[0, k], instruction_vector(*enc([clause]))[0], atol=1e-5)
    assert torch.equal(films[0, 3], films[0, 2]) and torch.equal(films[1, 0], films[1, 3])  # the last one repeats


def test_pixel_film_phases_needs_pixel_film():
    base = {"pixel_widths": (8, 8), "pixel_waypoints": 1.0}
    with pytest.raises(ValueError, match="needs pixel_film"):
        make_config("tiny", "geosem", **base, pixel_film_phases=2)
    assert make_config("tiny", "geosem", **base, pixel_film=True, pixel_film_phases=2).pixel_film_phases == 2


def test_a_run_with_phases_trains_on_them_and_its_policy_counts_them(tiny_dataset_factory, tmp_path, monkeypatch):
    from fakes import TINY_MODEL, TINY_TRAIN
    from model.network import wam as W
    from model.policy.policy import WAMPolicy
    from model.training import train as T
    from model.training.runconfig import add_layout, resolve_run_config

    path = tiny_dataset_factory("multi-goal", episodes=2, resolution=32)
    model = {**TINY_MODEL, "pixel_widths": [8, 8], "pixel_waypoints": 1.0, "pixel_detach": True,
             "pixel_waypoint_input": True, "pixel_film": True, "pixel_film_phases": 3}
    overrides = {**{f"model.{k}": v for k, v in model.items()},
                 **{f"train.{k}": v for k, v in {**TINY_TRAIN, "steps": 2, "ae_steps": 2}.items()}}
    cfg = add_layout(resolve_run_config([path], "geosem", "tiny", None, overrides))
    seen = []
    real = W.GeoSemWAM.forward

    def spy(self, batch):
        seen.append((batch["phase"].clone(), batch["film"].clone()))
        return real(self, batch)

    monkeypatch.setattr(W.GeoSemWAM, "forward", spy)
    T.run(tmp_path / "run", cfg, progress=False)
    monkeypatch.setattr(W.GeoSemWAM, "forward", real)
    assert seen and all(p.dtype == torch.long and f.shape == (len(p), 384) for p, f in seen)

    policy = WAMPolicy(tmp_path / "run", seed=0)
    h, w = policy.model_cfg.image_size
    obs = {f"{c}_rgb": np.zeros((h, w, 3), np.uint8) for c in policy.cameras}
    obs.update({k: np.zeros(n, np.float32) for k, n in policy.suite.state_dims},
               instruction="put the red cube in the blue bowl and the green cube in the white bowl")
    films = policy._text_encoder.clause_vectors([obs["instruction"]], 3)

    def vector_for(opening):
        return policy.encode_observation({**obs, "gripper_opening": np.array([opening], np.float32)})["context"]["instruction"]

    assert torch.equal(vector_for(0.08), films[:, 0])
    vector_for(0.04)
    assert torch.equal(vector_for(0.08), films[:, 1]) and not torch.equal(films[:, 1], films[:, 0])
    policy.reset(seed=0)
    assert torch.equal(vector_for(0.08), films[:, 0])
    chunk = policy.act({**obs, "gripper_opening": np.array([0.08], np.float32)})
    assert chunk.shape == (policy.chunk_size, 10) and np.isfinite(chunk).all()
