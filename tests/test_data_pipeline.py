"""The training data pipeline on small synthetic, schema-valid datasets built here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geosem_common import schema
from model.training import data as D


def write_synthetic(path, episodes=4, length=12, res=32, depth=True, seg=True, seed=0, cameras=schema.CAMERAS,
                    instructions=("put the red cube in the bowl", "put the blue ball in the bowl"), hz=10.0):
    """A schema-valid dataset whose images, state and actions move together (so it is learnable)."""
    import h5py

    rng = np.random.default_rng(seed)
    total = 0
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for e in range(episodes):
            g = data.create_group(f"demo_{e}")
            T = length + (e % 3)
            phase = np.linspace(0, 1, T, dtype=np.float32) + rng.uniform(0, 0.2)
            ee = np.stack([0.4 + 0.2 * phase, 0.1 * np.sin(3 * phase), 0.3 - 0.2 * phase], 1).astype(np.float32)
            rot = np.tile(np.array([1, 0, 0, 0, -1, 0], np.float32), (T, 1))
            grip = (phase > 0.6).astype(np.float32)[:, None]
            actions = np.concatenate([np.roll(ee, -1, 0), rot, grip], 1).astype(np.float32)
            g.create_dataset("actions", data=actions)
            g.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.uint8))
            obs = g.create_group("obs")
            for c in cameras:
                img = np.zeros((T, res, res, 3), np.uint8)
                dep = np.full((T, res, res), 1.5, np.float32)
                sg = np.ones((T, res, res), np.uint8)  # table everywhere
                for t in range(T):
                    x = int(phase[t] * (res - 8)) % (res - 8)
                    img[t, 8:16, x : x + 8] = (200, 40, 40)
                    dep[t, 8:16, x : x + 8] = 0.8
                    sg[t, 8:16, x : x + 8] = schema.CLASS_IDS["cube"]
                img += rng.integers(0, 20, img.shape, dtype=np.uint8)
                obs.create_dataset(f"{c}_rgb", data=img)
                if depth:
                    obs.create_dataset(f"{c}_depth", data=dep)
                if seg:
                    obs.create_dataset(f"{c}_seg", data=sg)
                obs.create_dataset(f"{c}_instance", data=np.full((T, res, res), -1, np.int16))
                obs.create_dataset(f"{c}_extrinsics", data=np.tile(np.eye(4, dtype=np.float32), (T, 1, 1)))
            joints = np.tile(np.linspace(-1, 1, 7, dtype=np.float32), (T, 1)) + phase[:, None]
            obs.create_dataset("joint_pos", data=joints.astype(np.float32))
            obs.create_dataset("gripper_opening", data=(0.08 * (1 - grip)).astype(np.float32))
            obs.create_dataset("ee_pos", data=ee)
            obs.create_dataset("ee_rot6d", data=rot)
            g.attrs.update(instruction=instructions[e % len(instructions)], seed=e, task="easy-pick",
                           variant="base", num_samples=T, success=True)
            total += T
        data.attrs.update(
            schema_version=schema.SCHEMA_VERSION, cameras=json.dumps(list(cameras)),
            intrinsics=json.dumps({c: [[res, 0, res / 2], [0, res, res / 2], [0, 0, 1]] for c in cameras}),
            resolution=json.dumps([res, res]), class_names=json.dumps(list(schema.CLASS_NAMES)),
            control_hz=hz, action_convention=schema.ACTION_CONVENTION, action_dim=schema.ACTION_DIM,
            state_keys=json.dumps(list(schema.STATE_KEYS)), total_steps=total,
        )
    return path


@pytest.fixture
def synth(tmp_path):
    return write_synthetic(tmp_path / "synth.hdf5")


def test_load_frames_concatenates_episodes_and_mosaics(synth):
    store = D.load_frames([synth], aux_size=(16, 32))
    info = schema.validate(synth)
    assert store.num_episodes == len(info.episodes)
    assert store.num_frames == sum(info.lengths)
    assert store.rgb.shape == (store.num_frames, 32, 64, 3) and store.rgb.dtype == np.uint8
    assert store.depth.shape == (store.num_frames, 16, 32)
    assert store.seg.shape == (store.num_frames, 16, 32) and store.seg.max() == schema.CLASS_IDS["cube"]
    assert store.state.shape == (store.num_frames, schema.STATE_DIM)
    assert len(store.instructions) == 2 and set(store.episode_instruction) == {0, 1}
    # the mosaic keeps the dataset pixels exactly when no resize is needed (third | wrist)
    import h5py

    with h5py.File(synth) as f:
        third = f["data/demo_1/obs/third_rgb"][()]
        wrist = f["data/demo_1/obs/wrist_rgb"][()]
    s = store.episode_start[1]
    np.testing.assert_array_equal(store.rgb[s : s + len(third), :, :32], third)
    np.testing.assert_array_equal(store.rgb[s : s + len(third), :, 32:], wrist)


def test_dataset_without_depth_is_refused_when_required(tmp_path):
    path = write_synthetic(tmp_path / "nodepth.hdf5", depth=False)
    with pytest.raises(schema.SchemaError, match="no depth"):
        D.load_frames([path], require=D.required_modalities(True, False))
    # the rgb variant trains on it
    assert D.load_frames([path], require=D.required_modalities(False, False), load_depth=False).depth is None


def test_mismatched_datasets_are_refused(tmp_path):
    a = write_synthetic(tmp_path / "a.hdf5")
    b = write_synthetic(tmp_path / "b.hdf5", hz=20.0)
    with pytest.raises(schema.SchemaError, match="control_hz"):
        D.load_frames([a, b])


def test_split_is_deterministic_disjoint_and_seed_dependent():
    tr, va = D.split_episodes(50, 0.1, seed=3)
    tr2, va2 = D.split_episodes(50, 0.1, seed=3)
    np.testing.assert_array_equal(tr, tr2)
    np.testing.assert_array_equal(va, va2)
    assert len(va) == 5 and len(tr) == 45 and not set(tr) & set(va)
    assert sorted(set(tr) | set(va)) == list(range(50))
    assert not np.array_equal(D.split_episodes(50, 0.1, seed=4)[1], va)
    assert len(D.split_episodes(3, 0.1, 0)[1]) == 1  # never an empty validation set when asked
    assert len(D.split_episodes(1, 0.5, 0)[0]) == 1  # never an empty training set


def test_normalization_maps_to_unit_range_and_inverts_with_constant_dims(synth):
    store = D.load_frames([synth], load_depth=False, load_seg=False)
    stats = D.compute_stats(store, np.arange(store.num_episodes))
    a = stats.normalize_actions(store.actions)
    assert a.min() >= -1 - 1e-6 and a.max() <= 1 + 1e-6
    assert np.isclose(a[:, 0].min(), -1, atol=1e-5) and np.isclose(a[:, 0].max(), 1, atol=1e-5)
    # the rotation is constant in this data: it maps to 0 and back to its value exactly
    np.testing.assert_allclose(a[:, 3:9], 0.0)
    np.testing.assert_allclose(stats.unnormalize_actions(a), store.actions, atol=1e-6)
    back = D.NormStats.from_dict(json.loads(json.dumps(stats.to_dict())))
    np.testing.assert_allclose(back.normalize_state(store.state), stats.normalize_state(store.state), atol=1e-6)


def test_windows_subsample_future_frames_and_pad_at_episode_end(synth):
    store = D.load_frames([synth], load_depth=False, load_seg=False)
    spec = D.WindowSpec(chunk=8, n_future=2, stride=4)
    e = 2
    s, T = int(store.episode_start[e]), int(store.episode_length[e])
    w = D.window_index(store, np.array([s, s + T - 6, s + T - 1]), spec)
    np.testing.assert_array_equal(w["frames"][0], [s + 4, s + 8])
    assert w["frame_mask"][0].all() and w["action_mask"][0].all()
    # 6 steps before the end: frame t+4 real, t+8 padded (repeats the last frame)
    np.testing.assert_array_equal(w["frames"][1], [s + T - 2, s + T - 1])
    np.testing.assert_array_equal(w["frame_mask"][1], [True, False])
    np.testing.assert_array_equal(w["action_mask"][1], [True] * 6 + [False] * 2)
    assert (w["act"][1][6:] == s + T - 1).all()
    # the last step: only its own action is real, and nothing leaks into the next episode
    assert w["action_mask"][2].sum() == 1 and (w["act"][2] == s + T - 1).all()
    assert (w["episode"] == e).all()


def test_assemble_batch_shapes_and_text_lookup(synth):
    store = D.load_frames([synth], aux_size=(16, 32))
    spec = D.WindowSpec(8, 2, 4)
    stats = D.compute_stats(store, np.arange(store.num_episodes))
    lat = D.LatentCache(np.random.default_rng(0).normal(size=(store.num_frames, 4, 4, 8)).astype(np.float32))
    text = D.TextTable(np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5), np.ones((2, 3), bool))
    starts = np.array([0, 2, int(store.episode_start[1]) + 2])
    b = D.assemble_batch(store, starts, spec, stats, lat, text, True, True)
    assert b["latents"].shape == (3, 3, 4, 4, 8)
    np.testing.assert_array_equal(b["latents"][1, 0], lat.latents[2])
    np.testing.assert_array_equal(b["latents"][1, 2], lat.latents[10])
    assert b["actions"].shape == (3, 8, schema.ACTION_DIM) and b["action_mask"].dtype == bool
    assert b["state"].shape == (3, schema.STATE_DIM)
    assert b["depth"].shape == (3, 2, 16, 32) and b["seg"].dtype == np.int64
    np.testing.assert_array_equal(b["text"][2], text.tokens[store.episode_instruction[1]])


def test_sampler_is_seeded_covers_epochs_and_resumes_exactly():
    starts = np.arange(100, 137)
    a = D.EpochSampler(starts, batch_size=8, seed=1)
    seq = [a.next_global() for _ in range(10)]  # crosses two epoch boundaries
    first_epoch = np.concatenate(seq)[:37]
    assert sorted(first_epoch) == list(starts)
    b = D.EpochSampler(starts, batch_size=8, seed=1)
    for _ in range(3):
        b.next_global()
    c = D.EpochSampler(starts, batch_size=8, seed=1)
    c.load_state_dict(b.state_dict())
    for i in range(3, 10):
        np.testing.assert_array_equal(c.next_global(), seq[i])
    # two ranks split each global batch without overlap
    r0 = D.EpochSampler(starts, 8, 1, rank=0, world=2).next()
    r1 = D.EpochSampler(starts, 8, 1, rank=1, world=2).next()
    assert sorted(np.concatenate([r0, r1])) == sorted(seq[0])
    assert not np.array_equal(D.EpochSampler(starts, 8, 2).next_global(), seq[0])
    with pytest.raises(ValueError, match="divisible"):
        D.EpochSampler(starts, 7, 1, world=2)
