"""Residual StyleGAN2 discriminator (rosinality's layout) in plain PyTorch ops.

fromRGB 1x1 -> residual blocks halving the resolution down to 4x4 -> minibatch stddev ->
3x3 conv -> two linear layers -> one logit. Equalised learning rate everywhere. The blur +
strided conv of the original is replaced by 2x2 average pooling + conv (no custom kernels).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class DiscriminatorConfig:
    resolution: int = 64  # input crop size
    in_channels: int = 9
    channel_base: int = 4096
    channel_max: int = 128
    mbstd_group: int = 4
    n_classes: int = 0  # > 0: projection discriminator (Miyato & Koyama 2018) on the family
    # Per-resolution widths over the base/max rule, e.g. {"16": 256, "8": 256}: capacity where a
    # layout (courses, bonds, weaves) is judged, at a fraction of the cost of widening every block.
    channels_at: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.channels_at = {str(k): int(v) for k, v in self.channels_at.items()}  # JSON keys are strings

    def channels(self, res: int) -> int:
        return int(self.channels_at.get(str(res), min(self.channel_max, self.channel_base // res)))

    def widths(self) -> list[int]:
        """Channels at 4, 8, ... px up to the input resolution."""
        return [self.channels(2 ** i) for i in range(2, int(math.log2(self.resolution)) + 1)]

    def to_dict(self) -> dict:
        return asdict(self)


def _lrelu(x: Tensor, bias: Tensor) -> Tensor:
    return F.leaky_relu(x + bias.view(1, -1, 1, 1), 0.2) * math.sqrt(2.0)


class EqualConv2d(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, kernel: int, bias: bool = True, activate: bool = True,
                 downsample: bool = False) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_ch, in_ch, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(out_ch)) if bias else None
        self.scale = 1.0 / math.sqrt(in_ch * kernel * kernel)
        self.pad = kernel // 2
        self.activate = activate
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        if self.downsample:
            x = F.avg_pool2d(x, 2)
        y = F.conv2d(x, self.weight * self.scale, padding=self.pad)
        if self.activate:
            return _lrelu(y, self.bias if self.bias is not None else torch.zeros(y.shape[1], device=y.device))
        return y if self.bias is None else y + self.bias.view(1, -1, 1, 1)


class EqualLinear(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, activate: bool = True) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_dim, in_dim))
        self.bias = nn.Parameter(torch.zeros(out_dim))
        self.scale = 1.0 / math.sqrt(in_dim)
        self.activate = activate

    def forward(self, x: Tensor) -> Tensor:
        y = x @ (self.weight * self.scale).t()
        if self.activate:
            return F.leaky_relu(y + self.bias, 0.2) * math.sqrt(2.0)
        return y + self.bias


class ResBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv1 = EqualConv2d(in_ch, in_ch, 3)
        self.conv2 = EqualConv2d(in_ch, out_ch, 3, downsample=True)
        self.skip = EqualConv2d(in_ch, out_ch, 1, bias=False, activate=False, downsample=True)

    def forward(self, x: Tensor) -> Tensor:
        return (self.conv2(self.conv1(x)) + self.skip(x)) / math.sqrt(2.0)


def minibatch_stddev(x: Tensor, group: int) -> Tensor:
    """Append the mean (over features) stddev across groups of samples as one extra channel."""
    b, c, h, w = x.shape
    g = min(group, b)
    while b % g:
        g -= 1
    y = x.view(g, -1, 1, c, h, w)
    y = torch.sqrt(y.var(dim=0, unbiased=False) + 1e-8)
    y = y.mean(dim=(2, 3, 4), keepdim=True).squeeze(2)  # [b/g, 1, 1, 1]
    y = y.repeat(g, 1, h, w)
    return torch.cat([x, y], dim=1)


class Discriminator(nn.Module):
    def __init__(self, cfg: DiscriminatorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        log2 = int(math.log2(cfg.resolution))
        if 2 ** log2 != cfg.resolution or log2 < 3:
            raise ValueError(f"discriminator resolution must be a power of two >= 8, got {cfg.resolution}")
        self.from_rgb = EqualConv2d(cfg.in_channels, cfg.channels(cfg.resolution), 1)
        blocks = []
        in_ch = cfg.channels(cfg.resolution)
        for i in range(log2, 2, -1):
            out_ch = cfg.channels(2 ** (i - 1))
            blocks.append(ResBlock(in_ch, out_ch))
            in_ch = out_ch
        self.blocks = nn.Sequential(*blocks)
        self.final_conv = EqualConv2d(in_ch + 1, in_ch, 3)
        self.final_linear = EqualLinear(in_ch * 16, in_ch)
        self.out = EqualLinear(in_ch, 1, activate=False)
        if cfg.n_classes:
            # Zero at the start: a trained unconditional D continues as it was, and learns per class.
            self.class_embed = nn.Parameter(torch.zeros(cfg.n_classes, in_ch))

    def forward(self, x: Tensor, c: Tensor | None = None) -> Tensor:
        """Logits [B, 1]; c [B] (class indices) is required by a conditional D."""
        y = self.blocks(self.from_rgb(x))
        y = self.final_conv(minibatch_stddev(y, self.cfg.mbstd_group))
        h = self.final_linear(y.flatten(1))
        out = self.out(h)
        if self.cfg.n_classes:
            if c is None:
                raise ValueError("a class-conditional discriminator needs the class of every sample")
            out = out + (h * self.class_embed[c].to(h.dtype)).sum(1, keepdim=True) / math.sqrt(h.shape[1])
        return out


def widen_state(state: dict[str, Tensor], old: DiscriminatorConfig, new: DiscriminatorConfig,
                seed: int = 0) -> dict[str, Tensor]:
    """A trained D's state for a wider D that computes the same function (Net2Net-style).

    Every layer keeps its trained weights in its leading block. New input columns are zero, so
    new channels do not reach the old outputs; new output rows are drawn as a fresh layer's, so
    the new channels carry features whose outgoing (zero) weights get gradients at once. With the
    equalised learning rate a layer's runtime scale is 1/sqrt(fan_in): the kept weights are
    multiplied by sqrt(new fan_in / old fan_in) so that weight * scale is unchanged. The 4x4
    width must stay: the minibatch-stddev channel averages over it."""
    for f in ("resolution", "in_channels", "n_classes", "mbstd_group"):
        if getattr(old, f) != getattr(new, f):
            raise ValueError(f"widen_state changes widths only; {f} differs ({getattr(old, f)} vs {getattr(new, f)})")
    if any(n < o for n, o in zip(new.widths(), old.widths())):
        raise ValueError(f"widen_state cannot narrow: widths {old.widths()} -> {new.widths()} (4 px up)")
    if new.channels(4) != old.channels(4):
        raise ValueError("widen_state keeps the 4x4 width (the minibatch-stddev channel averages over it)")
    target = Discriminator(new).state_dict()
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, Tensor] = {}
    for key, ref in target.items():
        t = state[key]
        if t.shape == ref.shape:
            out[key] = t.clone()
            continue
        if key.endswith(".bias"):
            w = torch.zeros(ref.shape, dtype=t.dtype)
            w[: t.shape[0]] = t
        elif key.endswith(".weight"):
            o, i = t.shape[:2]
            w = torch.randn(ref.shape, generator=gen, dtype=t.dtype)  # new rows: a fresh layer's init
            w[:o] = 0.0  # old rows: zero on the new input columns
            w[:o, :i] = t * math.sqrt(ref.shape[1] / i)
        else:
            raise ValueError(f"widen_state does not know how to widen {key} {tuple(t.shape)} -> {tuple(ref.shape)}")
        out[key] = w.to(t.device)
    return out
