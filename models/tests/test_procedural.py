"""Procedural SVBRDF data: tiling, value ranges, physical plausibility, determinism."""
from __future__ import annotations

import numpy as np
import pytest

from mattransfer.training.procedural import FAMILIES, ProceduralStream, sample, sample_batch
from mattransfer.training.procedural.maps import augment, height_to_normal
from mattransfer.training.procedural.noise import spectral_noise, voronoi

RES = 64
METALLIC = {"metal", "rust"}


def seam_zscore(maps: np.ndarray) -> float:
    """How unusual the wrap-around neighbour differences are among all neighbour differences.

    For each axis, the mean absolute difference between neighbouring columns (rows) is computed
    for every pair including the wrap-around pair (last, first); the result is the larger of the
    two z-scores of the wrap-around pair against the interior pairs."""
    worst = 0.0
    for axis in (1, 2):
        d = np.abs(np.roll(maps, -1, axis=axis) - maps)  # pair (i, i+1), last one wraps
        per = d.mean(axis=(0, 3 - axis))  # one value per neighbour pair
        interior, seam = per[:-1], per[-1]
        worst = max(worst, float((seam - interior.mean()) / (interior.std() + 1e-6)))
    return worst


@pytest.fixture(scope="module")
def samples() -> dict[str, list[np.ndarray]]:
    out = {}
    for i, fam in enumerate(FAMILIES):
        rng = np.random.default_rng(100 + i)
        out[fam] = [sample(fam, RES, rng) for _ in range(3)]
    return out


def test_at_least_twelve_families():
    assert len(FAMILIES) >= 12
    for want in ["bricks", "tiles", "wood", "stone", "plaster", "leather", "fabric", "metal", "rust",
                 "ground", "grass", "marble"]:
        assert want in FAMILIES


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_tiles(samples, family):
    for m in samples[family]:
        # The wrap-around neighbours (the centre lines of a 2x2 tiling) differ like interior
        # neighbours do. A structure edge (a brick joint) may fall on the seam, so the bound is a
        # z-score, not "smaller than every interior pair".
        assert seam_zscore(m) < 4.0, family


def test_seam_check_has_power():
    # A non-periodic ramp must fail the same check.
    ramp = np.broadcast_to(np.linspace(-1, 1, RES, dtype=np.float32), (9, RES, RES)).copy()
    assert seam_zscore(ramp) > 4.0


@pytest.mark.parametrize("family", list(FAMILIES))
def test_value_ranges(samples, family):
    for m in samples[family]:
        assert m.shape == (9, RES, RES) and m.dtype == np.float32
        assert np.isfinite(m).all()
        assert m.min() >= -1.0 and m.max() <= 1.0
        assert ((m[3] ** 2 + m[4] ** 2) <= 1.0 + 1e-5).all()  # z can be reconstructed
        albedo = (m[0:3] + 1) / 2
        spec = (m[6:9] + 1) / 2
        assert albedo.std() > 1e-3, "albedo has some structure"
        if family in METALLIC:
            continue
        # Dielectrics: grey specular near 0.04.
        assert 0.015 <= spec.mean() <= 0.09, (family, spec.mean())
        assert np.abs(spec[0] - spec[1]).max() < 1e-5


def test_metals_have_coloured_specular_and_dark_albedo():
    rng = np.random.default_rng(5)
    spec_means, albedo_means = [], []
    for _ in range(6):
        m = sample("metal", RES, rng)
        spec_means.append(((m[6:9] + 1) / 2).mean())
        albedo_means.append(((m[0:3] + 1) / 2).mean())
    assert min(spec_means) > 0.3
    assert max(albedo_means) < 0.2


def test_deterministic_for_a_seed():
    for fam in FAMILIES:
        a = sample(fam, 32, np.random.default_rng(7))
        b = sample(fam, 32, np.random.default_rng(7))
        c = sample(fam, 32, np.random.default_rng(8))
        assert np.array_equal(a, b), fam
        assert not np.array_equal(a, c), fam


def test_batch_and_stream_resume():
    maps, fams = sample_batch(np.random.default_rng(0), 5, 32)
    assert maps.shape == (5, 9, 32, 32) and len(fams) == 5
    s = ProceduralStream(3, 32)
    s.next(2)
    state = s.state()
    x = s.next(3)
    t = ProceduralStream(99, 32)
    t.load_state(state)
    assert np.array_equal(t.next(3), x)


def test_primitives_are_periodic():
    rng = np.random.default_rng(0)
    n = spectral_noise(rng, 64, beta=2.0, fmin=1)
    assert abs(n.mean()) < 1e-4 and abs(n.std() - 1) < 1e-3
    assert seam_zscore(np.stack([n] * 9)) < 4
    v = voronoi(rng, 64, 6)
    assert seam_zscore(np.stack([v["f1"] * 10] * 9)) < 4


@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("flip", [False, True])
def test_augment_transforms_normals_with_pixels(k, flip):
    rng = np.random.default_rng(k)
    h = spectral_noise(rng, 32, beta=3.0, fmin=1) * 0.01
    maps = np.zeros((9, 32, 32), np.float32)
    maps[3:5] = height_to_normal(h)
    moved = np.rot90(h, k=k)
    if flip:
        moved = moved[:, ::-1]
    expect = height_to_normal(np.ascontiguousarray(moved))
    got = augment(maps, k, flip)[3:5]
    np.testing.assert_allclose(got, expect, atol=1e-6)


def test_normal_convention_is_opengl():
    # Height increasing upwards in the picture (towards row 0) tilts normals to -y... i.e. a slope
    # rising towards +y (up) has a normal pointing down-slope: n_y < 0. Rising to the right: n_x < 0.
    res = 16
    rows = np.arange(res, dtype=np.float32)
    up = np.broadcast_to(-rows[:, None] * 0.01, (res, res)).copy()  # higher at the top
    n = height_to_normal(up)
    inner = n[:, 2:-2, 2:-2]
    assert (inner[1] < 0).all() and np.allclose(inner[0], 0)
