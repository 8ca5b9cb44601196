"""Alignment of tileable maps and the report's layout measures built on it: the symmetries it
forgives are the data's, the alignment finds them, and a material is at distance 0 from its own
moved copies."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mattransfer.evaluation.report import SPECTRUM_EPS, log_spectra, pair_distance
from mattransfer.training.align import align_to, d4_maps
from mattransfer.training.procedural import sample
from mattransfer.training.procedural.maps import augment


def test_d4_maps_are_the_data_augmentations():
    m = sample("bricks", 16, np.random.default_rng(0), supersample=1)
    ours = [t[0].numpy() for t in d4_maps(torch.from_numpy(m)[None])]
    theirs = [augment(m, k, flip) for flip in (False, True) for k in range(4)]
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a, b)


def test_align_to_undoes_a_symmetry_and_a_shift():
    rng = np.random.default_rng(1)
    x = torch.from_numpy(np.stack([sample(f, 32, rng, supersample=1) for f in ("bricks", "tiles", "wood")]))
    moved = []
    for i, (k, flip, sy, sx) in enumerate([(1, False, 5, 9), (2, True, 0, 17), (0, True, 30, 1)]):
        m = torch.from_numpy(augment(x[i].numpy(), k, flip))
        moved.append(torch.roll(m, (sy, sx), dims=(1, 2)))
    pred = torch.stack(moved)
    aligned = align_to(x, pred)
    torch.testing.assert_close(aligned, pred)
    # The distance it leaves is the floor of every candidate's.
    noisy = pred + 0.3 * torch.randn_like(pred)
    assert (align_to(x, noisy) - noisy).abs().mean() < (x - noisy).abs().mean()


def test_pair_distance_forgives_symmetries_and_shifts_only():
    rng = np.random.default_rng(3)
    a = torch.from_numpy(np.stack([sample(f, 32, rng, supersample=1) for f in ("bricks", "tiles")]))
    moved = torch.stack([torch.roll(torch.from_numpy(augment(a[0].numpy(), 3, True)), (7, 20), (1, 2)),
                         torch.roll(torch.from_numpy(augment(a[1].numpy(), 1, False)), (0, 11), (1, 2))])
    d_same = pair_distance(a, moved)
    assert d_same.shape == (2, 3)
    assert d_same.max().item() < 1e-6
    other = torch.from_numpy(np.stack([sample(f, 32, rng, supersample=1) for f in ("bricks", "tiles")]))
    d = pair_distance(a, other)
    assert (d > 0.01).all()
    torch.testing.assert_close(d, pair_distance(other, a))  # symmetric


def test_log_spectra_separate_stripes_from_products_and_respect_the_augmentations():
    """A grid of stripes (a sum of an x- and a y-pattern) has power on the axes only; a running
    bond or a checker (products) off them. The spectra do not change under the data's quarter
    turns and mirrors."""
    n = 32
    y, x = torch.meshgrid(torch.arange(n) / n, torch.arange(n) / n, indexing="ij")
    grid = torch.cos(2 * torch.pi * 4 * x) + torch.cos(2 * torch.pi * 6 * y)
    bond = torch.cos(2 * torch.pi * 4 * x) * torch.cos(2 * torch.pi * 3 * y)

    def off_axis_share(pattern: Tensor) -> float:
        maps = torch.zeros(1, 9, n, n)
        maps[0, 0:3] = 0.3 * pattern
        p = log_spectra(maps)[0, 0].exp() - SPECTRUM_EPS
        axis = torch.zeros(n, n, dtype=torch.bool)
        axis[0, :] = axis[:, 0] = True
        axis = axis | axis.roll(1, 0) | axis.roll(-1, 0) | axis.roll(1, 1) | axis.roll(-1, 1)  # the 3x3 smoothing
        return float(p[~axis].sum() / p.sum())

    assert off_axis_share(grid) < 1e-6 and off_axis_share(bond) > 0.9
    maps = torch.from_numpy(np.random.default_rng(0).standard_normal((1, 9, n, n)).astype(np.float32) * 0.2)
    ref = log_spectra(maps)
    for k in range(4):
        for flip in (False, True):
            moved = torch.from_numpy(augment(maps.numpy(), k, flip))
            torch.testing.assert_close(log_spectra(moved), ref, rtol=1e-4, atol=1e-4)
