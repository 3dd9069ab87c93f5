"""Instruction-consistent recolouring: new colour pairings of the same demos, for grounding (ours).

    index = object_index(instances, object_table(attrs, where))   # (..., H, W) int8: the object per pixel
    recolor = Recolorer(store, share=0.5)                   # store.object_index, store.episode_objects
    pixels, text, mask = recolor(batch_pixels, starts, episodes, instructions, generator(seed, step))

Why. On multi-pick and multi-goal the waypoint head has to find the object (and the container)
that the instruction names by its colour, and from 200 demos it memorises the training layouts
instead (docs/history.md, "Multi-pick: finding the named object takes 1000 demos"): each layout
pairs one instruction with one image. A recoloured copy of a frame gives the same layout other
pairings. One permutation of the colour names is drawn per sample; every object in the frame
takes the permuted colour of its own, and every colour word of the instruction is permuted the
same way. Being a bijection, it keeps the scene's colours as distinct as they were, and the
instruction names the same physical objects, so the waypoints (where the named object is) do
not change. The head then has to read which colour the words say, in layouts it has seen with
other colours.

Pixels: an object pixel p of colour c goes to lum(p) / lum(rgb(c)) * rgb(c') (Rec. 601 luma),
which keeps the shading of the render and replaces the albedo. The object per pixel comes from
the recorded instance ids (MuJoCo body ids) and the episode's object table (data/demo_i attrs
"objects", written at collection), so this is a labelled arm, like the background copy: the
same for every variant. It feeds the second stream (`train.augment_stream`): the clean frame and
instruction keep their full weight for every loss; the recoloured copy, with its permuted
instruction, is what the pathway's waypoint loss reads beside it (augment.py).
"""

from __future__ import annotations

import json
import re

import numpy as np
import torch

_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def object_table(attrs, where: str) -> list[dict]:
    """An episode's recorded objects ({"kind", "color", "rgb", "body"} each, in layout order)."""
    if "objects" not in attrs:
        raise ValueError(f"{where} records no object table (attrs 'objects'); recolouring needs one: "
                         f"collect the dataset again with this version")
    return json.loads(str(attrs["objects"]))


def object_index(instances: np.ndarray, table: list[dict]) -> np.ndarray:
    """(..., H, W) recorded instance ids (body ids, -1 none) -> int8 the layout's object index, -1 none."""
    out = np.full(instances.shape, -1, np.int8)
    for i, o in enumerate(table):
        out[instances == o["body"]] = i
    return out


def permute_words(text: str, mapping: dict[str, str]) -> str:
    """Every whole word of `text` that is a key of `mapping` replaced by its value, at once."""
    if not mapping:
        return text
    pattern = re.compile(r"\b(" + "|".join(re.escape(k) for k in sorted(mapping, key=len, reverse=True)) + r")\b")
    return pattern.sub(lambda m: mapping[m.group(1)], text)


class Recolorer:
    """Draws and applies the recolouring of a batch's current frames (see the module's doc).

    store: a FrameStore with `object_index` (N, H, nW) int8 and `episode_objects` (E lists of the
    object tables); share: the share of each batch recoloured (the rest keep theirs)."""

    def __init__(self, store, share: float, encoder=None):
        if store.object_index is None or store.episode_objects is None:
            raise ValueError("recolouring needs the frames' object index: load_frames(load_instances=True)")
        self.store, self.share = store, float(share)
        palette: dict[str, tuple[float, ...]] = {}
        for table in store.episode_objects:
            for o in table:
                palette.setdefault(o["color"], tuple(o["rgb"]))
        self.names = sorted(palette)
        self.rgb = np.array([palette[n] for n in self.names], np.float32)  # (C, 3)
        self._encoder = encoder

    @property
    def encoder(self):
        if self._encoder is None:  # the run's frozen instruction encoder (cached per string)
            from model.network.text import TextEncoder

            self._encoder = TextEncoder()
        return self._encoder

    def draw(self, n: int, gen: torch.Generator) -> np.ndarray:
        """(n, C) permutations of the palette's colours, the identity for the samples not recoloured."""
        C = len(self.names)
        keys = torch.rand(n, C, generator=gen)
        chosen = torch.rand(n, generator=gen) < self.share
        perms = torch.argsort(keys, dim=1).numpy()
        perms[~chosen.numpy()] = np.arange(C)
        return perms

    def recolor_pixels(self, pixels: np.ndarray, frames: np.ndarray, episodes: np.ndarray,
                       perms: np.ndarray) -> np.ndarray:
        """(B, 3, H, nW) float pixels in [0, 1] of the global `frames` (B,), of `episodes` (B,) ->
        their copy with each object's albedo replaced by its permuted colour's; channels after the
        third (pixel_depth's) are kept."""
        out = pixels.copy()
        index = self.store.object_index[frames]  # (B, H, nW)
        for b in range(len(frames)):
            if np.array_equal(perms[b], np.arange(len(self.names))):
                continue
            for i, o in enumerate(self.store.episode_objects[episodes[b]]):
                mask = index[b] == i
                if not mask.any():
                    continue
                src = self.names.index(o["color"])
                dst = self.rgb[perms[b, src]]
                lum = np.tensordot(_LUMA, out[b][:3, mask], axes=1)  # (n,)
                gain = lum / max(float(_LUMA @ self.rgb[src]), 0.05)
                out[b][:3, mask] = np.clip(gain[None] * dst[:, None], 0.0, 1.0)
        return out

    def instructions(self, texts: list[str], perms: np.ndarray) -> list[str]:
        """Each instruction with its colour words permuted as its sample's colours are."""
        return [permute_words(t, {n: self.names[p[i]] for i, n in enumerate(self.names) if p[i] != i})
                for t, p in zip(texts, perms)]

    def __call__(self, pixels: np.ndarray, frames: np.ndarray, episodes: np.ndarray, texts: list[str],
                 gen: torch.Generator, phases: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """The recoloured pixels (B, 3, H, nW), the permuted instructions' token states (B, L, Dt)
        float32 and mask (B, L) bool, and given the samples' grasp phases (B,) (pixel_film_phases),
        each permuted instruction's clause vector for its phase (B, Dt) float32
        (TextEncoder.clause_vectors), else None."""
        perms = self.draw(len(frames), gen)
        new = self.instructions(texts, perms)
        states, mask = self.encoder(new)
        film = None
        if phases is not None:
            film = self.encoder.clause_vectors(new, int(phases.max()) + 1)[np.arange(len(new)), phases]
            film = film.float().cpu().numpy()
        return (self.recolor_pixels(pixels, frames, episodes, perms), states.float().cpu().numpy(),
                mask.bool().cpu().numpy(), film)
