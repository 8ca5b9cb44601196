"""Power spectra of material maps: a layout statistic that needs no pretrained network.

A grid of stripes (a sum of an x- and a y-pattern) has its power on the frequency axes only; a
running bond, a weave, veins (products, diagonals) off them. Training matches each family's mean
log spectrum (`spectrum_distance`, `TrainConfig.spectrum_weight`); the report measures it.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .procedural import ProceduralStream, sample_batch

SPECTRUM_EPS = 1e-5  # power floor of the log spectra (maps in [-1, 1], orthonormal FFT)


def log_spectra(maps: Tensor) -> Tensor:
    """Log power spectra [B, 4, H, W] of maps [B, 9, H, W]: albedo luminance, the normal (the
    powers of x and y summed, so that a quarter turn, which swaps them, keeps it), roughness and
    specular luminance; means removed. Symmetrised over the quarter turns and mirrors (the data's
    augmentations) and smoothed over 3x3 bins, which cuts the variance of one sample's spectrum.
    The maps tile, so the FFT needs no window."""
    x = maps.float()
    x = x - x.mean((2, 3), keepdim=True)
    power = torch.fft.fft2(x, norm="ortho").abs().pow(2)
    p = torch.stack([power[:, 0:3].mean(1), power[:, 3:5].sum(1), power[:, 5], power[:, 6:9].mean(1)], 1)
    mirrored = torch.roll(torch.flip(p, (3,)), 1, 3)  # k_x -> -k_x on the FFT grid
    p = (p + p.transpose(2, 3) + mirrored + mirrored.transpose(2, 3)) / 4
    p = F.avg_pool2d(F.pad(p, (1, 1, 1, 1), mode="circular"), 3, stride=1)
    return torch.log(p + SPECTRUM_EPS)


def family_spectra(stream: ProceduralStream, per_family: int) -> Tensor:
    """The data's mean log spectrum of each of the stream's families [families, 4, H, W]."""
    out = []
    for fam in stream.families:
        maps, _ = sample_batch(stream.rng, per_family, stream.res, [fam], stream.supersample)
        out.append(log_spectra(torch.from_numpy(maps)).mean(0))
    return torch.stack(out)


def spectrum_distance(fake: Tensor, classes: Tensor, table: Tensor) -> Tensor:
    """Mean over the batch's families (weighted by their counts) of the L1 distance between the
    fakes' mean log spectrum and the family's data mean: compares means, so it does not pull each
    sample to the average layout."""
    spec = log_spectra(fake)
    total = spec.new_zeros(())
    for k in classes.unique():
        sel = classes == k
        total = total + sel.float().mean() * (spec[sel].mean(0) - table[k]).abs().mean()
    return total
