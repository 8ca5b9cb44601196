"""Gradient graphs: the exportable backward (custom conv) against torch autograd with native
convolutions in float64, and finite differences of each loss along a random direction.

Tolerances: float64 throughout, so the custom backward must match native autograd to ~1e-9
relative (we allow 1e-7). The losses are piecewise smooth (ReLU, clamp, sort), and a central
difference whose step crosses a kink is wrong by O(1) on that kink: measured on the transfer loss,
eps=1e-4 gives 2e-2 relative error, 1e-5 gives 2e-3, 1e-6 gives 2e-7, 1e-7 gives 2e-9. So we use
eps=1e-8 (float64 round-off there is ~1e-7 relative; the sliced Cramér loss, whose merged sort
swaps more often, still had 1e-5 at eps=1e-7 and 1.5e-7 at 1e-8) and check to 1e-5 relative.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mattransfer.bundle import ops
from mattransfer.bundle.export import example_inputs

GRADIENT_GRAPHS = ["projection", "transfer_wasserstein_r1", "transfer_cramer_r4", "pixel_wasserstein_r4",
                   "pixel_cramer_r1", "refine_wasserstein_r1"]


def native_conv(x, w, b=None):
    y = F.conv2d(x, w)
    return y if b is None else y + b.view(1, -1, 1, 1)


def spec_and_inputs(builder, name):
    spec = next(s for s in builder.all_specs if s.name == name) if hasattr(builder, "all_specs") else None
    if spec is None:
        builder.all_specs = builder.all()
        spec = next(s for s in builder.all_specs if s.name == name)
    xs = [x.double() if x.is_floating_point() else x for x in example_inputs(spec, builder.G, {})]
    return spec, xs


def loss_terms(spec, xs):
    """Loss via the graph's own forward; returns the scalar `loss`."""
    nv = len(spec.variables)
    term_names = [t.name for t in spec.outputs[: len(spec.outputs) - nv]]
    out = spec.fn(*xs)
    return dict(zip(term_names + [f"grad_{v}" for v in spec.variables], out))


@pytest.mark.parametrize("name", GRADIENT_GRAPHS)
def test_exportable_backward_matches_native_autograd(tiny_builder64, monkeypatch, name):
    spec, xs = spec_and_inputs(tiny_builder64, name)
    nv = len(spec.variables)
    got = spec.fn(*xs)[-nv:]

    # Native ops with autograd's own backward kernels against the exportable ones.
    monkeypatch.setattr(ops, "conv2d", native_conv)
    monkeypatch.setattr(ops, "circular_pad", lambda x, p: F.pad(x, (p, p, p, p), mode="circular") if p else x)
    monkeypatch.setattr(ops, "maxpool2x2", lambda x: F.max_pool2d(x, 2))
    monkeypatch.setattr(ops, "roll1", lambda x, shift, dim: torch.roll(x, shift, dims=dim))
    leaves = [x.clone().requires_grad_(True) for x in xs[:nv]]
    loss = _scalar_loss(tiny_builder64, spec, leaves + xs[nv:])
    want = torch.autograd.grad(loss, leaves)
    for v, a, b in zip(spec.variables, got, want):
        err = (a - b).abs().max() / b.abs().max().clamp_min(1e-30)
        assert err < 1e-7, f"{name}: grad_{v} relative error {err:.2e}"


def _scalar_loss(builder, spec, xs):
    """The graph's total loss as a differentiable scalar (same terms the graph differentiates)."""
    # GraphSpec.fn = grad_and_value(loss_fn); its loss_fn is reachable through the closure cell.
    cells = {c.cell_contents for c in spec.fn.__closure__ if callable(c.cell_contents)}
    loss_fn = next(c for c in cells if c.__name__ == "loss_fn")
    return loss_fn(*xs)[0]


@pytest.mark.parametrize("name", GRADIENT_GRAPHS)
def test_directional_derivative_matches_finite_differences(tiny_builder64, name):
    spec, xs = spec_and_inputs(tiny_builder64, name)
    nv = len(spec.variables)
    grads = spec.fn(*xs)[-nv:]
    gen = torch.Generator().manual_seed(3)
    dirs = [torch.randn(x.shape, generator=gen, dtype=x.dtype) for x in xs[:nv]]
    analytic = sum((g * d).sum() for g, d in zip(grads, dirs))
    eps = 1e-8

    def at(t):
        return _scalar_loss(tiny_builder64, spec, [x + t * d for x, d in zip(xs[:nv], dirs)] + xs[nv:])

    with torch.no_grad():
        numeric = (at(eps) - at(-eps)) / (2 * eps)
    rel = (numeric - analytic).abs() / analytic.abs().clamp_min(1e-12)
    assert rel < 1e-5, f"{name}: finite difference {numeric:.8e} vs analytic {analytic:.8e} (rel {rel:.2e})"
