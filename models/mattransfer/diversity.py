"""Layout diversity: how different two materials of one family are, once offset and orientation
are taken out.

Why: at 473k images the prior's bricks, tiles and metal plates were about half as diverse as the
data by this measure (0.53, 0.62, 0.46), and their mean layout (truncation psi = 0) was the same
plaid as most samples: the styles changed colours over one fixed layout, and the rare w that
drew a running bond did not get drawn. D did not say so (it scores one sample at a time, and
minibatch stddev sees a group of 4 from all families). This measures the collapse and, as a
training term (`TrainConfig.diversity_weight`), asks each family's pairs to be as far apart as the
data's: a hinge at the data's mean distance, so it cannot ask for more than the data has.

A pair's distance is the mean L1 between a and b moved to where it best matches a (`align_to`:
the 8 quarter turns and mirrors and every circular shift), after 2x2 average pooling (layouts,
not grain), per map group: albedo, normal, roughness + specular. Two samples of a family share
their noise maps in the term, so the noise cannot supply the distance.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .encoder import align_to
from .procedural import ProceduralStream, sample_batch

GROUPS = ((0, 3), (3, 5), (5, 9))  # albedo, normal, roughness + specular
GROUP_NAMES = ("albedo", "normal", "rough_spec")


def pair_distance(a: Tensor, b: Tensor, pool: int = 2) -> Tensor:
    """[P, 3]: per pair and map group, the L1 between a and b aligned to it, pooled by `pool`.
    Symmetric: the mean of a against aligned b and b against aligned a, so gradients reach both
    (the alignment is a choice, made without gradients)."""
    a, b = a.float(), b.float()
    ab = (a - align_to(b.detach(), a.detach())).abs()
    ba = (b - align_to(a.detach(), b.detach())).abs()
    d = 0.5 * (F.avg_pool2d(ab, pool) + F.avg_pool2d(ba, pool)) if pool > 1 else 0.5 * (ab + ba)
    return torch.stack([d[:, lo:hi].mean((1, 2, 3)) for lo, hi in GROUPS], 1)


def family_diversity(stream: ProceduralStream, pairs: int, pool: int = 2) -> Tensor:
    """The data's mean pair distance per family and map group [families, 3], from 2 * `pairs`
    augmented maps of each family drawn from `stream` (its own: training batches are untouched)."""
    out = []
    for fam in stream.families:
        maps, _ = sample_batch(stream.rng, 2 * pairs, stream.res, [fam], stream.supersample)
        x = torch.from_numpy(maps)
        out.append(pair_distance(x[0::2], x[1::2], pool).mean(0))
    return torch.stack(out)


def diversity_shortfall(dist: Tensor, classes: Tensor, table: Tensor) -> Tensor:
    """Mean over pairs and groups of relu(1 - d / d_data): 0 once every pair is as far apart as
    the data's mean pair of its family. dist [P, 3], classes [P], table [families, 3]."""
    target = table[classes]
    return F.relu(1.0 - dist / target).mean()
