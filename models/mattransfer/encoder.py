"""Encoder of the reconstruction term: maps [B, 9, R, R] -> a code w in G's W space.

Why: an adversarial loss alone says only "more like the data" through D, and at the images a CPU
can afford D let grids of stripes pass for running bonds, weaves and veins. Decoding encoded data
(G.synthesize(E(x)) ~ x) asks G for the layout pixel by pixel.

The code is w, not z: through the mapping (z normalised to the sphere, 8 layers at 1/100 of the
learning rate) a fresh encoder of the 447k prior did not get below the mean image's L1 (0.17 after
120 steps), while straight into W it reached 0.10 in 40. E outputs standardised coordinates u and
w = mean_c + std_c * u with the per-family mean and spread of mapping(z, c) (`w_stats`); the
penalty on u^2 keeps the codes where sampling's w lie.

The body is the discriminator's (residual blocks, equalised learning rate) without the
minibatch-stddev channel: the code of one image must not depend on the others in its batch.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .discriminator import DiscriminatorConfig, EqualConv2d, EqualLinear, ResBlock
from .ops import wrapped_window


class Encoder(nn.Module):
    def __init__(self, cfg: DiscriminatorConfig, style_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.style_dim = style_dim
        log2 = int(math.log2(cfg.resolution))
        if 2 ** log2 != cfg.resolution or log2 < 3:
            raise ValueError(f"encoder resolution must be a power of two >= 8, got {cfg.resolution}")
        self.from_rgb = EqualConv2d(cfg.in_channels, cfg.channels(cfg.resolution), 1)
        blocks, in_ch = [], cfg.channels(cfg.resolution)
        for i in range(log2, 2, -1):
            out_ch = cfg.channels(2 ** (i - 1))
            blocks.append(ResBlock(in_ch, out_ch))
            in_ch = out_ch
        self.blocks = nn.Sequential(*blocks)
        self.final_conv = EqualConv2d(in_ch, in_ch, 3)
        self.final_linear = EqualLinear(in_ch * 16, in_ch * 2)
        self.out = EqualLinear(in_ch * 2, style_dim, activate=False)

    def forward(self, x: Tensor) -> Tensor:
        """Standardised W coordinates u [B, style_dim] (`decode_w` turns them into w)."""
        y = self.final_conv(self.blocks(self.from_rgb(x)))
        return self.out(self.final_linear(y.flatten(1))).float()


@torch.no_grad()
def w_stats(g, n_per_class: int = 64, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Mean and std [K, style_dim] of mapping(z, c) per class c (K = 1 for an unconditional G),
    from fixed z (a local generator: the training RNG is untouched)."""
    gen = torch.Generator().manual_seed(seed)
    k = max(1, g.cfg.n_classes)
    z = torch.randn(k * n_per_class, g.style_dim, generator=gen).to(g.input.input.device)
    c = torch.arange(k, device=z.device).repeat_interleave(n_per_class) if g.cfg.n_classes else None
    w = g.mapping(z, c).float().view(k, n_per_class, -1)
    return w.mean(1), w.std(1) + 1e-4


def decode_w(u: Tensor, c: Tensor | None, stats: tuple[Tensor, Tensor]) -> Tensor:
    mean, std = stats
    idx = c if c is not None else torch.zeros(u.shape[0], dtype=torch.long, device=u.device)
    return mean[idx] + std[idx] * u


def latent_penalty(u: Tensor) -> Tensor:
    """0.5 * mean u^2: the negative log density of u under N(0, I), per dimension."""
    return 0.5 * u.pow(2).mean()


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
    matches `pred` (maximal cross-correlation of the mean-free maps, by FFT). A tileable material is
    the same material at any offset and orientation: the reconstruction should not ask G to place
    its courses at the data's phase, which its fixed input grid makes hard (it would blur)."""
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
