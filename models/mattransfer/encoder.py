"""Encoder of the reconstruction term: maps [B, 9, R, R] -> a Gaussian posterior over G's z.

Why: an adversarial loss alone says only "more like the data" through D, and at the images a CPU
can afford D let grids of stripes pass for running bonds, weaves and veins. Decoding encoded data
(G(mapping(E(x))) ~ x, a VAE-GAN) asks G for the layout pixel by pixel; the KL term keeps the
codes spread like z ~ N(0, I), so random samples come from the same region of G.

The body is the discriminator's (residual blocks, equalised learning rate) without the
minibatch-stddev channel: the code of one image must not depend on the others in its batch.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .discriminator import DiscriminatorConfig, EqualConv2d, EqualLinear, ResBlock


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
        self.out = EqualLinear(in_ch * 2, 2 * style_dim, activate=False)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(mu, logvar), each [B, style_dim]."""
        y = self.final_conv(self.blocks(self.from_rgb(x)))
        h = self.out(self.final_linear(y.flatten(1))).float()
        mu, logvar = h.chunk(2, dim=1)
        return mu, logvar.clamp(-12.0, 4.0)


def kl_normal(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), mean over the batch and the latent dimensions (nats)."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).mean()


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
    best = target.clone()
    h, w = target.shape[2:]
    for cand in d4_maps(target.float()):
        t = cand - cand.mean((2, 3), keepdim=True)
        # corr[s] = sum_x p[x] t[x - s]: the score of rolling t by s.
        corr = torch.fft.irfft2(fp * torch.conj(torch.fft.rfft2(t)), s=(h, w)).sum(1)  # [B, H, W]
        score, idx = corr.flatten(1).max(1)
        better = score > best_score
        if better.any():
            sy, sx = idx // w, idx % w
            for i in torch.nonzero(better).flatten().tolist():
                best[i] = torch.roll(cand[i], (int(sy[i]), int(sx[i])), dims=(1, 2)).to(best.dtype)
            best_score = torch.where(better, score, best_score)
    return best
