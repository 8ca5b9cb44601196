"""Alignment of tileable maps: the 8 quarter turns and mirrors, and the circular shift at which
one set of maps best matches another.

A tileable material is the same material at any offset and orientation, so the GLO fit and the
report's layout measures compare maps after `align_to` instead of pixel by pixel.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..bundle.ops import wrapped_window


def d4_maps(x: Tensor) -> list[Tensor]:
    """The 8 quarter-turn / mirror images of maps [B, 9, H, W] (square), the normals (channels 3, 4)
    turned with the pixels, as `procedural.maps.augment` does: the data's exact symmetries."""
    out = []
    for flip in (False, True):
        for k in range(4):
            y = torch.rot90(x, k, dims=(2, 3))
            nx, ny = y[:, 3], y[:, 4]
            for _ in range(k):  # a counter-clockwise quarter turn maps (x, y) to (-y, x)
                nx, ny = -ny, nx
            if flip:
                y, nx, ny = torch.flip(y, (3,)), -torch.flip(nx, (2,)), torch.flip(ny, (2,))
            out.append(torch.cat([y[:, :3], nx[:, None], ny[:, None], y[:, 5:]], dim=1))
    return out


@torch.no_grad()
def align_to(target: Tensor, pred: Tensor) -> Tensor:
    """`target` moved (by one of the 8 symmetries and a circular shift, per sample) to where it best
    matches `pred` (maximal cross-correlation of the mean-free maps, by FFT). Comparing after this
    does not ask a generator to place its courses at the data's phase, which its fixed input grid
    makes hard."""
    p = pred.float() - pred.float().mean((2, 3), keepdim=True)
    fp = torch.fft.rfft2(p)
    best_score = torch.full((target.shape[0],), -math.inf, device=target.device)
    best = target
    h, w = target.shape[2:]
    for cand in d4_maps(target.float()):
        t = cand - cand.mean((2, 3), keepdim=True)
        # corr[s] = sum_x p[x] t[x - s]: the score of rolling t by s.
        corr = torch.fft.irfft2(fp * torch.conj(torch.fft.rfft2(t)), s=(h, w)).sum(1)  # [B, H, W]
        score, idx = corr.flatten(1).max(1)
        better = score > best_score
        # Rolling by (sy, sx) is the wrapped window that starts at (-sy, -sx).
        rolled = wrapped_window(cand, (-(idx // w)) % h, (-(idx % w)) % w, h)
        best = torch.where(better[:, None, None, None], rolled.to(best.dtype), best)
        best_score = torch.where(better, score, best_score)
    return best
