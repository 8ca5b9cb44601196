"""Exportable building blocks: convolution with an ONNX-friendly backward, circular padding,
circular 2x upsampling and 2x2 max pooling.

`torch.onnx` has no lowering for `aten.convolution_backward` nor for circular `F.pad`, so the
gradient graphs are built from these: the conv's backward is written with forward convolutions
only, and circular padding is a concatenation of slices.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


class _Conv2d(torch.autograd.Function):
    """conv2d (stride 1, no padding, no groups) whose backward uses only forward convs."""

    @staticmethod
    def forward(x: Tensor, w: Tensor) -> Tensor:
        return F.conv2d(x, w)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, w = inputs
        ctx.save_for_backward(x, w)

    @staticmethod
    def backward(ctx, g: Tensor):
        x, w = ctx.saved_tensors
        kh, kw = w.shape[-2:]
        gx = gw = None
        if ctx.needs_input_grad[0]:
            # Full correlation of the output gradient with the flipped, transposed kernel.
            wt = w.flip(-1, -2).transpose(0, 1)
            gx = _Conv2d.apply(zero_pad(g, kh - 1, kw - 1), wt)
        if ctx.needs_input_grad[1]:
            gw = weight_grad(x, g, kh, kw)
        return gx, gw


def weight_grad(x: Tensor, g: Tensor, kh: int, kw: int) -> Tensor:
    """gw[o, i, dy, dx] = sum_{b,h,w} g[b, o, h, w] * x[b, i, h+dy, w+dx], as one matrix product
    of the output gradient with the kh*kw shifted views of the input (im2col).

    The same sum written as a convolution whose kernel is the output gradient (a kernel the size
    of the image, 3x3 outputs) ran at a fraction of the GEMM rate in ONNX Runtime and needed three
    transposes; this is one large, well-shaped GEMM."""
    b, cin = x.shape[:2]
    cout, h, w = g.shape[1:]
    cols = torch.stack([x[:, :, dy:dy + h, dx:dx + w] for dy in range(kh) for dx in range(kw)], dim=2)
    cols = cols.reshape(b, cin * kh * kw, h * w)
    gw = torch.matmul(g.reshape(b, cout, h * w), cols.transpose(1, 2))  # [b, cout, cin*kh*kw]
    return gw.sum(dim=0).reshape(cout, cin, kh, kw)


def conv2d(x: Tensor, w: Tensor, b: Tensor | None = None) -> Tensor:
    """Valid 3x3 (or any kxk) convolution; the caller pads."""
    y = _Conv2d.apply(x, w)
    if b is not None:
        y = y + b.view(1, -1, 1, 1)
    return y


def zero_pad(x: Tensor, ph: int, pw: int) -> Tensor:
    if ph == 0 and pw == 0:
        return x
    return F.pad(x, (pw, pw, ph, ph))


def _circular_pad(x: Tensor, p: int) -> Tensor:
    x = torch.cat([x[..., -p:, :], x, x[..., :p, :]], dim=-2)
    return torch.cat([x[..., :, -p:], x, x[..., :, :p]], dim=-1)


def _circular_fold(g: Tensor, p: int) -> Tensor:
    """Adjoint of `_circular_pad`: each pad strip's gradient goes back to the pixels it copied."""
    for dim in (-2, -1):
        n = g.shape[dim] - 2 * p
        lead, core, trail = g.narrow(dim, 0, p), g.narrow(dim, p, n), g.narrow(dim, n + p, p)
        if n >= 2 * p:
            g = torch.cat([core.narrow(dim, 0, p) + trail, core.narrow(dim, p, n - 2 * p),
                           core.narrow(dim, n - p, p) + lead], dim=dim)
        else:  # tiny maps: the strips overlap
            g = core + torch.cat([trail, torch.zeros_like(core.narrow(dim, 0, n - p))], dim=dim) + \
                torch.cat([torch.zeros_like(core.narrow(dim, 0, n - p)), lead], dim=dim)
    return g


class _CircularPad(torch.autograd.Function):
    """Wrap-around padding whose backward folds the strips back with slices and adds (autograd's
    own backward of the slices is a scatter into zeros per slice, several full-size tensors)."""

    @staticmethod
    def forward(x: Tensor, p: int) -> Tensor:
        return _circular_pad(x, p)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.p = inputs[1]

    @staticmethod
    def backward(ctx, g: Tensor):
        return _circular_fold(g, ctx.p), None


def circular_pad(x: Tensor, p: int) -> Tensor:
    """Wrap-around padding of the last two dims, as a cat of slices (exportable)."""
    if p == 0:
        return x
    return _CircularPad.apply(x, p)


def pad(x: Tensor, p: int, mode: str) -> Tensor:
    if mode == "circular":
        return circular_pad(x, p)
    if mode == "zeros":
        return zero_pad(x, p, p)
    raise ValueError(f"unknown padding mode {mode!r}")


def _roll1(x: Tensor, shift: int, dim: int) -> Tensor:
    n = x.shape[dim]
    if shift == 1:
        return torch.cat([x.narrow(dim, n - 1, 1), x.narrow(dim, 0, n - 1)], dim=dim)
    if shift == -1:
        return torch.cat([x.narrow(dim, 1, n - 1), x.narrow(dim, 0, 1)], dim=dim)
    raise ValueError("roll1 takes shift +-1")


class _Roll1(torch.autograd.Function):
    """A roll's backward is the opposite roll (not a scatter per slice)."""

    @staticmethod
    def forward(x: Tensor, shift: int, dim: int) -> Tensor:
        return _roll1(x, shift, dim)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.shift, ctx.dim = inputs[1], inputs[2]

    @staticmethod
    def backward(ctx, g: Tensor):
        return _roll1(g, -ctx.shift, ctx.dim), None, None


def roll1(x: Tensor, shift: int, dim: int) -> Tensor:
    """torch.roll by +-1 as a cat of slices (exportable, differentiable)."""
    return _Roll1.apply(x, shift, dim)


def upsample2x_circular(x: Tensor) -> Tensor:
    """Bilinear 2x upsampling (align_corners=False) with wrap-around neighbours.

    Equal to wrapping one row and column, resizing bilinearly and cropping, but written as a
    fixed stencil so it exports to plain ops and tiles exactly.
    """
    for dim in (-2, -1):
        prev, nxt = roll1(x, 1, dim), roll1(x, -1, dim)
        even = 0.25 * prev + 0.75 * x
        odd = 0.75 * x + 0.25 * nxt
        x = _interleave(even, odd, dim)
    return x


def _interleave(a: Tensor, b: Tensor, dim: int) -> Tensor:
    dim = dim % a.dim()
    stacked = torch.stack([a, b], dim=dim + 1)
    shape = list(a.shape)
    shape[dim] *= 2
    return stacked.reshape(shape)


class _MaxPool2x2(torch.autograd.Function):
    """2x2 max pooling as reshape + amax; the backward routes the gradient to the maxima with one
    comparison and a product. (amax's own backward also counts ties and divides by the count.
    A tie inside a window is an all-zero ReLU window, whose gradient the ReLU below discards
    either way.)"""

    @staticmethod
    def forward(x: Tensor) -> Tensor:
        n, c, h, w = x.shape
        return x.reshape(n, c, h // 2, 2, w // 2, 2).amax(dim=(3, 5))

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[0], output)

    @staticmethod
    def backward(ctx, g: Tensor):
        x, y = ctx.saved_tensors
        n, c, h, w = x.shape
        x6 = x.reshape(n, c, h // 2, 2, w // 2, 2)
        y6 = y.reshape(n, c, h // 2, 1, w // 2, 1)
        g6 = g.reshape(n, c, h // 2, 1, w // 2, 1)
        # A mask product: ORT's broadcasting Where ran 3x slower than Equal + Cast + Mul here.
        return ((x6 == y6).to(g.dtype) * g6).reshape(n, c, h, w)


def maxpool2x2(x: Tensor) -> Tensor:
    """2x2 max pooling (exportable forward and backward)."""
    return _MaxPool2x2.apply(x)


def avgpool2x2(x: Tensor) -> Tensor:
    n, c, h, w = x.shape
    return x.reshape(n, c, h // 2, 2, w // 2, 2).mean(dim=(3, 5))


def wrapped_window(x: Tensor, oy: Tensor, ox: Tensor, size: int) -> Tensor:
    """Per-sample window [B, C, size, size] of the wrapped (tiled) image x [B, C, H, W], starting
    at rows oy [B] and columns ox [B]; size = H is a per-sample circular shift. Differentiable."""
    b, _, h, w = x.shape
    ar = torch.arange(size, device=x.device)
    iy = (oy[:, None] + ar[None]) % h
    ix = (ox[:, None] + ar[None]) % w
    bi = torch.arange(b, device=x.device)[:, None, None]
    return x.permute(0, 2, 3, 1)[bi, iy[:, :, None], ix[:, None, :]].permute(0, 3, 1, 2)


def _wrap_rows(n: int, offset: Tensor) -> Tensor:
    return torch.remainder(torch.arange(n, dtype=torch.int64) + offset, n)


class _WrapShift(torch.autograd.Function):
    """out[..., y, x] = x[..., (y + dy) mod H, (x + dx) mod W] for a shift given as a tensor.

    A permutation, so the backward is the inverse permutation: a gather, never a scatter."""

    @staticmethod
    def forward(x: Tensor, shift: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        x = torch.index_select(x, -2, _wrap_rows(h, shift[0]))
        return torch.index_select(x, -1, _wrap_rows(w, shift[1]))

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[1])

    @staticmethod
    def backward(ctx, g: Tensor):
        (shift,) = ctx.saved_tensors
        return _WrapShift.apply(g, -shift), None


def wrap_shift(x: Tensor, shift: Tensor) -> Tensor:
    """View of a tileable image from another origin: int64 shift [2] = (rows, columns)."""
    return _WrapShift.apply(x, shift)
