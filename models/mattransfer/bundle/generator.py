"""Tileable StyleGAN2 generator (rosinality key layout, MaterialGAN-tileable topology).

The research topology: a 4x4 constant, then one block per doubling of resolution, each with an
upsampling styled conv, a styled conv and a to-RGB skip; no 4x4 conv. At 512 px that is 14 convs,
7 skips, 15 W+ rows and 14 noise maps (two per resolution 8..512). Circular padding before every
3x3 conv and circular bilinear upsampling (no blur) make the output tile exactly.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import ops


@dataclass
class GeneratorConfig:
    resolution: int = 512
    style_dim: int = 512
    n_mlp: int = 8
    channel_base: int = 32768
    channel_max: int = 512
    out_channels: int = 9
    lr_mlp: float = 0.01
    # Family names of a class-conditional prior (empty: unconditional). The class only enters the
    # mapping network, so the synthesis network, its W+ and the exported graphs are the same.
    classes: list[str] = field(default_factory=list)
    # Periodic coordinate features: sin and cos of 2*pi*k*x/res and 2*pi*k*y/res, k = 1..K (capped
    # below the grid's Nyquist), enter the second conv of every block up to `fourier_max_res`.
    # Integer frequencies keep the output tileable, and a style can pick a frequency and phase by
    # modulating them: regular layouts (rows of bricks, tile grids, weaves) that a conv stack from a
    # 4x4 constant has to build from scratch. 0 (the research topology) adds nothing.
    fourier_freqs: int = 0
    fourier_max_res: int = 32
    # Amplitude of the features. Their weights start at zero and Adam moves them by ~lr per step
    # whatever the amplitude, so a small gain makes them grow slowly: at gain 1 G spread plaid
    # stripes over every family within 2k steps, faster than D learned to reject them.
    fourier_gain: float = 1.0
    # Diagonal periodic features: sin and cos of 2*pi*(kx*x + ky*y)/res and 2*pi*(kx*x - ky*y)/res
    # for kx, ky = 1..D (capped below Nyquist), appended to the axis features in the blocks up to
    # `fourier_diag_max_res`. Products of an x- and a y-period are sums of these: a running bond
    # (every other row shifted by half a brick) is cos(ncols*x) times a square wave of period two
    # rows, a plain weave a checker. The convs could build products only through their
    # nonlinearities, and 400k images did not teach them to. Blocks at 16 px carry frequencies up
    # to 7 per tile, which the upsampling convs pass on at a small fraction of the cost at 32 px.
    fourier_diag: int = 0
    fourier_diag_max_res: int = 16
    # Sampling from a codebook of w (a GLO fit's per-tile codes, `glo.py`) instead of the mapping
    # MLP: `codebook` codes are stored with their classes, and a sample is a code of its class moved
    # a fraction t ~ U(0, codebook_mix) of the way to another code of the class. An MLP fitted to the
    # codes' distribution left its samples between the codes, where the synthesis renders blends
    # (models/TRAINING.md); along a segment between two codes of a family it renders one layout.
    # 0: the mapping MLP. Only sampling changes: the synthesis, W+ and the graphs are the same.
    codebook: int = 0
    codebook_mix: float = 0.5

    def channels(self, res: int) -> int:
        return min(self.channel_max, self.channel_base // res)

    @property
    def n_blocks(self) -> int:
        n = int(math.log2(self.resolution)) - 2
        if 2 ** (n + 2) != self.resolution or n < 1:
            raise ValueError(f"resolution must be a power of two >= 8, got {self.resolution}")
        return n

    @property
    def n_latent(self) -> int:
        return 2 * self.n_blocks + 1

    def noise_shapes(self) -> list[tuple[int, int, int, int]]:
        return [(1, 1, 8 * 2 ** (i // 2), 8 * 2 ** (i // 2)) for i in range(2 * self.n_blocks)]

    def fourier_channels(self, res: int) -> int:
        """Periodic-feature input channels of the second conv at `res`: axis, then diagonal."""
        return 4 * self.axis_freqs(res) + 4 * self.diag_freqs(res) ** 2

    def axis_freqs(self, res: int) -> int:
        """Axis frequencies at `res`: up to K, below the block's Nyquist, 0 above fourier_max_res."""
        return min(self.fourier_freqs, res // 2 - 1) if res <= self.fourier_max_res else 0

    def diag_freqs(self, res: int) -> int:
        """Diagonal frequencies per axis at `res` (their channels grow with its square)."""
        return min(self.fourier_diag, res // 2 - 1) if res <= self.fourier_diag_max_res else 0

    def to_dict(self) -> dict:
        d = asdict(self)
        # Options left at their defaults are left out: manifests and checkpoints of generators
        # without them stay the same dicts as before the options existed.
        if not self.classes:
            del d["classes"]
        if not self.fourier_freqs:
            del d["fourier_freqs"], d["fourier_max_res"], d["fourier_gain"]
        if not self.fourier_diag:
            del d["fourier_diag"], d["fourier_diag_max_res"]
        if not self.codebook:
            del d["codebook"], d["codebook_mix"]
        return d

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    def untrained(self) -> "GeneratorConfig":
        """The config of a fresh generator of this architecture: a codebook holds trained codes,
        so a random init samples with the mapping MLP."""
        return replace(self, codebook=0)


class PixelNorm(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return x * torch.rsqrt(x.pow(2).mean(dim=1, keepdim=True) + 1e-8)


def fused_lrelu(x: Tensor, bias: Tensor) -> Tensor:
    shape = (1, -1) + (1,) * (x.dim() - 2)
    return F.leaky_relu(x + bias.view(shape), 0.2) * math.sqrt(2.0)


class EqualLinear(nn.Module):
    """Linear layer with equalised learning rate (weights scaled at run time)."""

    def __init__(self, in_dim: int, out_dim: int, bias_init: float = 0.0, lr_mul: float = 1.0,
                 activation: bool = False) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_dim, in_dim) / lr_mul)
        self.bias = nn.Parameter(torch.full((out_dim,), float(bias_init)))
        self.scale = lr_mul / math.sqrt(in_dim)
        self.lr_mul = lr_mul
        self.activation = activation

    def forward(self, x: Tensor) -> Tensor:
        y = x @ (self.weight * self.scale).t()
        if self.activation:
            return fused_lrelu(y, self.bias * self.lr_mul)
        return y + self.bias * self.lr_mul


class Blur(nn.Module):
    """Holds rosinality's blur kernel buffer so checkpoints load by key; the tileable
    generator skips the blur (circular bilinear upsampling instead)."""

    def __init__(self) -> None:
        super().__init__()
        k = torch.tensor([1.0, 3.0, 3.0, 1.0])
        k = k[None, :] * k[:, None]
        self.register_buffer("kernel", k / k.sum() * 4)


class ModulatedConv2d(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, kernel: int, style_dim: int,
                 demodulate: bool = True, upsample: bool = False) -> None:
        super().__init__()
        self.kernel = kernel
        self.upsample = upsample
        self.demodulate = demodulate
        self.scale = 1.0 / math.sqrt(in_ch * kernel * kernel)
        self.weight = nn.Parameter(torch.randn(1, out_ch, in_ch, kernel, kernel))
        self.modulation = EqualLinear(style_dim, in_ch, bias_init=1.0)
        if upsample:
            self.blur = Blur()

    def forward(self, x: Tensor, style: Tensor) -> Tensor:
        b, c, h, w = x.shape
        if b > 1:
            return self._forward_batched(x, style)
        # Batch 1 (the optimisation path, exported): modulate and demodulate the weight, then the
        # exportable conv.
        s = self.modulation(style).view(b, 1, c, 1, 1)
        weight = self.scale * self.weight * s
        if self.demodulate:
            weight = weight * torch.rsqrt(weight.pow(2).sum(dim=(2, 3, 4), keepdim=True) + 1e-8)
        if self.upsample:
            x = ops.upsample2x_circular(x)
        x = ops.circular_pad(x, self.kernel // 2)
        return ops.conv2d(x, weight[0])

    def _forward_batched(self, x: Tensor, style: Tensor) -> Tensor:
        """Training batches: scale the input channels by the style, one shared-weight conv, scale
        the output channels by the demodulation coefficients. The same function as the batch-1
        path (the scalings commute with padding, upsampling and the conv), and 20% faster per
        training step on CPU than a grouped conv with per-sample weights."""
        b, c = x.shape[:2]
        s = self.modulation(style)
        weight = self.scale * self.weight[0]
        x = x * s.view(b, c, 1, 1)
        if self.upsample:
            x = ops.upsample2x_circular(x)
        p = self.kernel // 2
        y = F.conv2d(F.pad(x, [p] * 4, mode="circular") if p else x, weight)
        if self.demodulate:
            d = torch.rsqrt((weight[None] * s[:, None, :, None, None]).pow(2).sum(dim=(2, 3, 4)) + 1e-8)
            y = y * d.view(b, -1, 1, 1)
        return y


class NoiseInjection(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor, noise: Tensor) -> Tensor:
        return x + self.weight * noise


class FusedLeakyReLU(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: Tensor) -> Tensor:
        return fused_lrelu(x, self.bias)


class StyledConv(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, style_dim: int, upsample: bool = False) -> None:
        super().__init__()
        self.conv = ModulatedConv2d(in_ch, out_ch, 3, style_dim, upsample=upsample)
        self.noise = NoiseInjection()
        self.activate = FusedLeakyReLU(out_ch)

    def forward(self, x: Tensor, style: Tensor, noise: Tensor) -> Tensor:
        return self.activate(self.noise(self.conv(x, style), noise))


class Upsample(nn.Module):
    """Key-compatible holder of rosinality's skip upsampling kernel; upsampling is circular bilinear."""

    def __init__(self) -> None:
        super().__init__()
        k = torch.tensor([1.0, 3.0, 3.0, 1.0])
        k = k[None, :] * k[:, None]
        self.register_buffer("kernel", k / k.sum() * 4)

    def forward(self, x: Tensor) -> Tensor:
        return ops.upsample2x_circular(x)


class ToRGB(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, style_dim: int) -> None:
        super().__init__()
        self.upsample = Upsample()  # every rosinality to_rgbs entry has one; the first skip is None
        self.conv = ModulatedConv2d(in_ch, out_ch, 1, style_dim, demodulate=False)
        self.bias = nn.Parameter(torch.zeros(1, out_ch, 1, 1))

    def forward(self, x: Tensor, style: Tensor, skip: Tensor | None) -> Tensor:
        y = self.conv(x, style) + self.bias
        if skip is not None:
            y = y + self.upsample(skip)
        return y


def fourier_features(res: int, n_freq: int, n_diag: int = 0) -> Tensor:
    """[1, 4 * n_freq + 4 * n_diag^2, res, res]: sin, cos of 2*pi*k*x/res, then of y, for
    k = 1..n_freq; then sin, cos of 2*pi*(kx*x + ky*y)/res, then of (kx*x - ky*y), for
    kx, ky = 1..n_diag (kx-major). Integer frequencies: periodic over the tile, so anything
    computed from them tiles."""
    t = torch.arange(res, dtype=torch.float64) / res
    k = torch.arange(1, n_freq + 1, dtype=torch.float64)
    ph = 2 * math.pi * k[:, None] * t[None]  # [K, res]
    fx = torch.cat([ph.sin(), ph.cos()])[:, None, :].expand(-1, res, -1)
    fy = torch.cat([ph.sin(), ph.cos()])[:, :, None].expand(-1, -1, res)
    parts = [fx, fy]
    if n_diag:
        kd = torch.arange(1, n_diag + 1, dtype=torch.float64)
        px = (2 * math.pi * kd[:, None] * t[None])[:, None, None, :]  # [kx, 1, 1, x]
        py = (2 * math.pi * kd[:, None] * t[None])[None, :, :, None]  # [1, ky, y, 1]
        for ph2 in (px + py, px - py):  # [kx, ky, y, x]
            ph2 = ph2.reshape(n_diag * n_diag, res, res)
            parts += [ph2.sin(), ph2.cos()]
    return torch.cat(parts).float()[None].contiguous()


class ConstantInput(nn.Module):
    def __init__(self, channels: int, size: int = 4) -> None:
        super().__init__()
        self.input = nn.Parameter(torch.randn(1, channels, size, size))

    def forward(self, batch: int) -> Tensor:
        return self.input.repeat(batch, 1, 1, 1)


class Generator(nn.Module):
    def __init__(self, cfg: GeneratorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.style_dim = cfg.style_dim
        self.n_latent = cfg.n_latent
        self.noise_shapes = cfg.noise_shapes()
        layers: list[nn.Module] = [PixelNorm()]
        in_dim = cfg.style_dim
        if cfg.n_classes:
            # StyleGAN2-ADA's conditioning: a class embedding, normalised like z, concatenated to it.
            self.embed = EqualLinear(cfg.n_classes, cfg.style_dim)
            # Plus a per-class offset of w at the full learning rate: the mapping learns at 1/100 of
            # it, too slowly for a trained prior that is made conditional to separate its families.
            self.class_offset = nn.Parameter(torch.zeros(cfg.n_classes, cfg.style_dim))
            in_dim = 2 * cfg.style_dim
        for i in range(cfg.n_mlp):
            layers.append(EqualLinear(in_dim if i == 0 else cfg.style_dim, cfg.style_dim, lr_mul=cfg.lr_mlp,
                                      activation=True))
        self.style = nn.Sequential(*layers)
        self.input = ConstantInput(cfg.channels(4))
        self.convs = nn.ModuleList()
        self.to_rgbs = nn.ModuleList()
        self.noises = nn.Module()
        in_ch = cfg.channels(4)
        for j in range(cfg.n_blocks):
            res = 8 * 2 ** j
            out_ch = cfg.channels(res)
            self.convs.append(StyledConv(in_ch, out_ch, cfg.style_dim, upsample=True))
            n_four = cfg.fourier_channels(res)
            self.convs.append(StyledConv(out_ch + n_four, out_ch, cfg.style_dim))
            if n_four:  # not persistent: fixed by the config, so checkpoints hold only weights
                feats = fourier_features(res, cfg.axis_freqs(res), cfg.diag_freqs(res))
                self.register_buffer(f"fourier_{res}", cfg.fourier_gain * feats, persistent=False)
            self.to_rgbs.append(ToRGB(out_ch, cfg.out_channels, cfg.style_dim))
            in_ch = out_ch
        for i, shape in enumerate(self.noise_shapes):
            self.noises.register_buffer(f"noise_{i}", torch.randn(*shape))
        if cfg.codebook:
            self.register_buffer("codebook_w", torch.zeros(cfg.codebook, cfg.style_dim))
            self.register_buffer("codebook_class", torch.zeros(cfg.codebook, dtype=torch.long))

    def mapping(self, z: Tensor, c: Tensor | None = None) -> Tensor:
        """z [B, style_dim] -> w. A conditional prior takes class indices c [B]; without them the
        classes cycle through the batch (0, 1, ..., n-1, 0, ...), so means and sample sheets cover
        every family equally."""
        n = self.cfg.n_classes
        if c is None and n:
            c = torch.arange(z.shape[0], device=z.device) % n
        if self.cfg.codebook:
            return self.codebook_sample(z, c)
        if not n:
            return self.style(z)
        y = self.embed(F.one_hot(c, n).to(z.dtype))
        w = self.style[1:](torch.cat([self.style[0](z), self.style[0](y)], dim=1))
        return w + self.class_offset[c].to(w.dtype)

    def codebook_sample(self, z: Tensor, c: Tensor | None) -> Tensor:
        """w from the codebook: z's first three coordinates, through the normal CDF, pick a code
        of class c, a second one, and t in [0, codebook_mix); w = lerp(first, second, t). So z
        fixes the sample, and z ~ N(0, I) draws the codes of a class uniformly."""
        u = (0.5 * (1 + torch.erf(z[:, :3].float() / math.sqrt(2.0)))).clamp(0.0, 1.0 - 1e-6)
        c = c if c is not None else torch.zeros(z.shape[0], dtype=torch.long, device=z.device)
        w = z.new_empty(z.shape[0], self.style_dim)
        for k in c.unique().tolist():
            rows = (c == k).nonzero().squeeze(1)
            members = (self.codebook_class == k).nonzero().squeeze(1)
            if not len(members):
                raise ValueError(f"the codebook holds no code of class {k}")
            first = members[(u[rows, 0] * len(members)).long()]
            second = members[(u[rows, 1] * len(members)).long()]
            t = self.cfg.codebook_mix * u[rows, 2:3]
            w[rows] = torch.lerp(self.codebook_w[first], self.codebook_w[second], t).to(w.dtype)
        return w

    @torch.no_grad()
    def mean_latent(self, n: int = 5000, seed: int = 0) -> Tensor:
        g = torch.Generator().manual_seed(seed)
        z = torch.randn(n, self.style_dim, generator=g).to(self.input.input.dtype)
        return self.mapping(z).mean(dim=0, keepdim=True)

    def synthesize(self, w_plus: Tensor, noises: list[Tensor] | None = None) -> Tensor:
        b = w_plus.shape[0]
        if noises is None:
            noises = [torch.randn(b, *s[1:], device=w_plus.device) for s in self.noise_shapes]
        x = self.input(b)
        skip: Tensor | None = None
        for j in range(self.cfg.n_blocks):
            x = self.convs[2 * j](x, w_plus[:, 2 * j], noises[2 * j])
            four = getattr(self, f"fourier_{x.shape[-1]}", None)
            if four is not None:
                x = torch.cat([x, four.to(x.dtype).expand(b, -1, -1, -1)], dim=1)
            x = self.convs[2 * j + 1](x, w_plus[:, 2 * j + 1], noises[2 * j + 1])
            skip = self.to_rgbs[j](x, w_plus[:, 2 * j + 2], skip)
        assert skip is not None
        return torch.tanh(skip)

    def feature_styles(self, w_plus: Tensor, through_w_only: bool = False) -> Tensor:
        """[B, F]: the modulation scales of the periodic-feature input channels of every conv that
        takes them, from the W+ rows that style those convs. A style with these at zero ignores the
        features (demodulation normalises over the other channels). `through_w_only`: gradients
        reach w but not the modulation weights, which every class shares."""
        parts = []
        for j in range(self.cfg.n_blocks):
            n_four = self.cfg.fourier_channels(8 * 2 ** j)
            if n_four:
                mod = self.convs[2 * j + 1].conv.modulation
                weight, bias = mod.weight[-n_four:] * mod.scale, mod.bias[-n_four:] * mod.lr_mul
                if through_w_only:
                    weight, bias = weight.detach(), bias.detach()
                parts.append(F.linear(w_plus[:, 2 * j + 1], weight, bias))
        if not parts:
            raise ValueError("this generator has no periodic features")
        return torch.cat(parts, dim=1)

    def forward(self, z: Tensor, noises: list[Tensor] | None = None) -> Tensor:
        w = self.mapping(z)
        return self.synthesize(w.unsqueeze(1).repeat(1, self.n_latent, 1), noises)


def conditional_state(state: dict[str, Tensor], cfg: GeneratorConfig, seed: int = 0,
                      embed_gain: float = 0.3) -> dict[str, Tensor]:
    """An unconditional generator's state made conditional on `cfg.classes`, for continuing a trained
    run with classes. The first mapping layer grows from style_dim to 2 * style_dim inputs: the
    z columns are scaled by sqrt(2) (the equalised-lr scale 1/sqrt(in_dim) shrinks by that), the
    class columns start small (`embed_gain` of a fresh layer's), so the start is the trained
    generator with a mild per-class shift. Same seed -> same new weights (use it for G and G_ema)."""
    gen = torch.Generator().manual_seed(seed)
    out = dict(state)
    old = state["style.1.weight"]
    if old.shape[1] != cfg.style_dim:
        raise ValueError(f"style.1.weight has {old.shape[1]} inputs, expected the unconditional {cfg.style_dim}")
    new_cols = embed_gain * torch.randn(old.shape[0], cfg.style_dim, generator=gen) / cfg.lr_mlp
    out["style.1.weight"] = torch.cat([old * math.sqrt(2.0), new_cols.to(old.dtype)], dim=1)
    out["embed.weight"] = torch.randn(cfg.style_dim, cfg.n_classes, generator=gen).to(old.dtype)
    out["embed.bias"] = torch.zeros(cfg.style_dim, dtype=old.dtype)
    out["class_offset"] = torch.zeros(cfg.n_classes, cfg.style_dim, dtype=old.dtype)
    return out


def fourier_state(state: dict[str, Tensor], cfg: GeneratorConfig, seed: int = 1) -> dict[str, Tensor]:
    """A generator's state made one with more periodic features (`cfg.fourier_freqs` on a state
    without any, or `cfg.fourier_diag` on one with axis features only). New feature channels come
    after the existing ones, as in `fourier_features`. The convs that take them get zero weights for
    the new input channels, so the start is the same function (demodulation ignores zero columns),
    and fresh modulation rows (bias 1) so each style can scale them once the weights grow."""
    gen = torch.Generator().manual_seed(seed)
    out = dict(state)
    grown = False
    for j in range(cfg.n_blocks):
        res = 8 * 2 ** j
        n_four = cfg.fourier_channels(res)
        key = f"convs.{2 * j + 1}.conv"
        w, mw, mb = state[f"{key}.weight"], state[f"{key}.modulation.weight"], state[f"{key}.modulation.bias"]
        n_new = cfg.channels(res) + n_four - w.shape[2]
        if n_new < 0:
            raise ValueError(f"{key}.weight has {w.shape[2]} inputs, more than the config's "
                             f"{cfg.channels(res) + n_four}")
        if not n_new:
            continue
        grown = True
        out[f"{key}.weight"] = torch.cat([w, w.new_zeros(w.shape[0], w.shape[1], n_new, *w.shape[3:])], dim=2)
        out[f"{key}.modulation.weight"] = torch.cat(
            [mw, torch.randn(n_new, mw.shape[1], generator=gen).to(mw.dtype)])
        out[f"{key}.modulation.bias"] = torch.cat([mb, mb.new_ones(n_new)])
    if not grown:
        raise ValueError("the state already takes every periodic feature of the config")
    return out


def with_class_offset(state: dict[str, Tensor], cfg: GeneratorConfig) -> dict[str, Tensor]:
    """A conditional state from before `class_offset` existed (zero offset: the same function)."""
    if not cfg.n_classes or "class_offset" in state:
        return state
    return {**state, "class_offset": torch.zeros(cfg.n_classes, cfg.style_dim, dtype=state["style.1.weight"].dtype)}


def load_rosinality(g: Generator, path: str) -> dict:
    """Load a rosinality-format checkpoint (`g_ema`) by key; fails on any key mismatch."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    state = ckpt["g_ema"] if isinstance(ckpt, dict) and "g_ema" in ckpt else ckpt
    missing, unexpected = g.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise KeyError(f"checkpoint {path} does not match the generator: missing {missing[:8]}, "
                       f"unexpected {unexpected[:8]}")
    return ckpt if isinstance(ckpt, dict) else {}
