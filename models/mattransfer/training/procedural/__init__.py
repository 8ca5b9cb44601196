"""Tileable procedural SVBRDF materials, the training data of the material prior.

    sample(family, res, rng) -> np.ndarray [9, res, res] float32 in [-1, 1]
    sample_batch(rng, n, res) -> np.ndarray [n, 9, res, res]
    ProceduralStream(seed, res, ...)   an endless, resumable batch source for training

Map layout: albedo 0:3 (sRGB), normal x, y 3:5 (OpenGL, +Y up), roughness 5, specular 6:9.
`DATASET_VERSION` names the generator revision; bump it whenever a family's output changes.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .families import FAMILIES, LAYOUT_FAMILIES
from .maps import augment, pack

DATASET_VERSION = "procedural-v1"

__all__ = ["DATASET_VERSION", "FAMILIES", "LAYOUT_FAMILIES", "ProceduralStream", "sample", "sample_batch"]


def sample(family: str, res: int, rng: np.random.Generator, supersample: int = 2) -> np.ndarray:
    """One material of `family` at res x res: maps [9, res, res] float32 in [-1, 1].

    The fields are built at supersample * res and box-filtered down (anti-aliasing; the box
    filter keeps the tiling)."""
    if family not in FAMILIES:
        raise KeyError(f"unknown family {family!r}; known: {sorted(FAMILIES)}")
    work = res * supersample
    albedo, height, rough, spec = FAMILIES[family](rng, work)
    return pack(albedo, height, rough, spec, factor=supersample)


def sample_batch(
    rng: np.random.Generator,
    n: int,
    res: int,
    families: Sequence[str] | None = None,
    supersample: int = 2,
    augment_maps: bool = True,
    probs: Sequence[float] | None = None,
) -> tuple[np.ndarray, list[str]]:
    """n materials with families drawn uniformly (or with `probs`) from `families` (all by default), randomly
    rotated by multiples of 90 degrees, mirrored and circularly shifted (exact symmetries of a
    tileable material; the normals are transformed with the pixels). Returns (maps, family names)."""
    names = list(families) if families else list(FAMILIES)
    out = np.empty((n, 9, res, res), np.float32)
    picked = []
    for i in range(n):
        # The uniform draw stays `integers`, so unweighted streams (and their resumes) are unchanged.
        fam = names[int(rng.integers(len(names)) if probs is None else rng.choice(len(names), p=probs))]
        m = sample(fam, res, rng, supersample)
        if augment_maps:
            m = augment(m, int(rng.integers(4)), bool(rng.integers(2)))
            m = np.roll(m, (int(rng.integers(res)), int(rng.integers(res))), axis=(1, 2))
        out[i] = m
        picked.append(fam)
    return out, picked


class ProceduralStream:
    """Endless batches of procedural materials from one seeded generator; `state()` and
    `load_state()` make a restarted training run draw exactly the same batches."""

    def __init__(self, seed: int, res: int, families: Sequence[str] | None = None, supersample: int = 2,
                 probs: Sequence[float] | None = None):
        self.res = res
        self.families = list(families) if families else list(FAMILIES)
        self.supersample = supersample
        self.probs = probs
        self.rng = np.random.default_rng(seed)

    def next(self, n: int) -> np.ndarray:
        return self.next_labeled(n)[0]

    def next_labeled(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(maps [n, 9, res, res], family indices [n] into `self.families`); draws the same as `next`."""
        maps, names = sample_batch(self.rng, n, self.res, self.families, self.supersample, probs=self.probs)
        return maps, np.array([self.families.index(f) for f in names], np.int64)

    def state(self) -> dict[str, Any]:
        return {"bit_generator": self.rng.bit_generator.state, "version": DATASET_VERSION}

    def load_state(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["bit_generator"]
