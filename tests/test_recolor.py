"""Instruction-consistent recolouring (model/training/recolor.py): the words and the pixels move together."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from model.training import data as D
from model.training.augment import AugmentSpec, generator
from model.training.recolor import Recolorer, permute_words

torch.set_num_threads(1)


class FakeEncoder:
    """The text encoder's interface, without the model: one token per word, its hash as the state."""

    def __call__(self, texts):
        L = max(len(t.split()) for t in texts)
        states, mask = torch.zeros(len(texts), L, 4), torch.zeros(len(texts), L, dtype=torch.bool)
        for i, t in enumerate(texts):
            for j, w in enumerate(t.split()):
                states[i, j, 0], mask[i, j] = float(sum(map(ord, w))), True
        return states, mask


@pytest.fixture(scope="module")
def store(tiny_dataset_factory):
    return D.load_frames([tiny_dataset_factory("multi-pick", episodes=2, resolution=32)], load_depth=False,
                         load_seg=False, load_instances=True)


def test_the_colour_words_are_permuted_at_once():
    text = "pick up the red cube and put it in the blue bowl"
    assert permute_words(text, {"red": "blue", "blue": "red"}) == "pick up the blue cube and put it in the red bowl"
    assert permute_words("the reddish cube", {"red": "green"}) == "the reddish cube"  # whole words only
    assert permute_words(text, {}) == text


def test_collected_episodes_record_their_objects_and_the_pixels_are_told_apart(store):
    assert store.object_index.shape == store.rgb.shape[:3] and store.object_index.dtype == np.int8
    for e, table in enumerate(store.episode_objects):
        assert {"kind", "color", "rgb", "body"} <= set(table[0])
        frames = store.frames_of([e])
        seen = set(np.unique(store.object_index[frames]).tolist()) - {-1}
        assert seen and seen <= set(range(len(table)))
        # the named object (the instruction says its colour) is seen in the first frame
        text = store.instructions[store.episode_instruction[e]]
        named = [i for i, o in enumerate(table) if o["kind"] != "bowl" and f"{o['color']} {o['kind']}" in text]
        assert len(named) == 1 and (store.object_index[frames[0]] == named[0]).any()


def test_the_named_object_takes_the_colour_the_new_words_say(store):
    rec = Recolorer(store, share=1.0, encoder=FakeEncoder())
    frames = np.array([store.episode_start[0], store.episode_start[1]])
    episodes = np.array([0, 1])
    pixels = store.rgb[frames].transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    texts = [store.instructions[i] for i in store.episode_instruction[episodes]]
    perms = rec.draw(2, generator(0, 1, tag=7))
    assert not (perms == np.arange(len(rec.names))).all(1).any()  # share 1: every sample recoloured
    out, new = rec.recolor_pixels(pixels, frames, episodes, perms), rec.instructions(texts, perms)
    index = store.object_index[frames]
    assert np.array_equal(out[np.broadcast_to(index[:, None] < 0, out.shape)],
                          pixels[np.broadcast_to(index[:, None] < 0, out.shape)])  # nothing else changes
    for b, e in enumerate(episodes):
        table = store.episode_objects[e]
        i = next(i for i, o in enumerate(table) if o["kind"] != "bowl" and f"{o['color']} {o['kind']}" in texts[b])
        colour = rec.names[perms[b, rec.names.index(table[i]["color"])]]
        assert f"{colour} {table[i]['kind']}" in new[b]
        mean = out[b][:, index[b] == i].mean(1)  # the object's pixels, their chromaticity the new colour's
        chroma = [np.asarray(c) / np.sum(c) for c in (mean, rec.rgb[rec.names.index(colour)])]
        assert np.abs(chroma[0] - chroma[1]).max() < 0.05


def test_the_draws_are_the_steps_and_a_share_keeps_the_rest(store):
    rec = Recolorer(store, share=0.5, encoder=FakeEncoder())
    a, b = rec.draw(64, generator(3, 9, tag=7)), rec.draw(64, generator(3, 9, tag=7))
    assert np.array_equal(a, b) and not np.array_equal(a, rec.draw(64, generator(3, 10, tag=7)))
    kept = (a == np.arange(len(rec.names))).all(1)
    assert 10 < kept.sum() < 54  # about half keep their colours
    frames = np.full(64, store.episode_start[0])
    pixels = np.repeat(store.rgb[frames[:1]].transpose(0, 3, 1, 2).astype(np.float32) / 255.0, 64, 0)
    out = rec.recolor_pixels(pixels, frames, np.zeros(64, np.int64), a)
    assert np.array_equal(out[kept], pixels[kept])


def test_a_dataset_without_object_tables_is_refused_in_one_sentence(tiny_dataset, tmp_path):
    old = tmp_path / "old.hdf5"
    shutil.copy(tiny_dataset, old)
    with h5py.File(old, "a") as f:
        for g in f["data"].values():
            del g.attrs["objects"]
    with pytest.raises(ValueError, match="collect the dataset again"):
        D.load_frames([old], load_depth=False, load_seg=False, load_instances=True)
    with pytest.raises(ValueError, match="augment_stream"):
        AugmentSpec(recolor=0.5)


def test_a_run_with_recolouring_trains_and_its_stream_reads_the_new_words(tiny_dataset_factory, tmp_path, monkeypatch):
    from fakes import TINY_MODEL, TINY_TRAIN
    from model.network import wam as W
    from model.training import train as T
    from model.training.runconfig import add_layout, resolve_run_config

    path = tiny_dataset_factory("multi-pick", episodes=2, resolution=32)
    model = {**TINY_MODEL, "pixel_widths": [8, 8], "pixel_waypoints": 1.0, "pixel_detach": True,
             "pixel_waypoint_input": True, "pixel_relative": True, "pixel_film": True}
    train = {**TINY_TRAIN, "steps": 2, "ae_steps": 2, "augment_recolor": 1.0, "augment_stream": True}
    overrides = {**{f"model.{k}": v for k, v in model.items()}, **{f"train.{k}": v for k, v in train.items()}}
    cfg = add_layout(resolve_run_config([path], "geosem", "tiny", None, overrides))
    seen = []
    real = W.GeoSemWAM._augmented_waypoint_loss

    def spy(self, batch, path_losses):
        seen.append((batch["text"].shape, batch["text_aug"].shape, not torch.equal(batch["pixels_aug"], batch["pixels"])))
        return real(self, batch, path_losses)

    monkeypatch.setattr(W.GeoSemWAM, "_augmented_waypoint_loss", spy)
    T.run(tmp_path / "run", cfg, progress=False)
    assert len(seen) == 2 and all(changed for _, _, changed in seen)
    assert all(a[0] == b[0] for a, b, _ in seen)  # one permuted instruction per sample
    recs = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in recs if r.get("stage") == "wam" and r.get("split") is None]
    assert losses and np.isfinite(losses).all()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["augment_recolor"] == 1.0
