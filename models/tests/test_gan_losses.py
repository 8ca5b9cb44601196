"""The StyleGAN2 losses against their values worked out by hand on small inputs."""
from __future__ import annotations

import math

import pytest
import torch

from mattransfer.training.gan_losses import d_logistic_loss, d_r1_loss, g_nonsaturating_loss, g_path_regularize


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def test_d_logistic_loss():
    real, fake = torch.tensor([[0.0], [2.0]]), torch.tensor([[-1.0], [0.0]])
    want = (softplus(-0.0) + softplus(-2.0)) / 2 + (softplus(-1.0) + softplus(0.0)) / 2
    assert d_logistic_loss(real, fake).item() == pytest.approx(want, rel=1e-6)
    # A confident, correct D costs almost nothing; the same D with real and fake swapped a lot.
    assert d_logistic_loss(torch.tensor([20.0]), torch.tensor([-20.0])).item() < 1e-8
    assert d_logistic_loss(torch.tensor([-20.0]), torch.tensor([20.0])).item() == pytest.approx(40.0, rel=1e-6)


def test_g_nonsaturating_loss():
    fake = torch.tensor([[0.0], [1.0]])
    assert g_nonsaturating_loss(fake).item() == pytest.approx((math.log(2) + softplus(-1.0)) / 2, rel=1e-6)


def test_d_r1_loss():
    """D(x) = |x|^2 / 2 per sample: its gradient is x, so R1 is the batch mean of |x|^2, and the
    penalty's own gradient (the graph is kept) is 2 x / B."""
    x = torch.tensor([[[[1.0, 2.0]]], [[[3.0, 0.0]]]], requires_grad=True)  # [2, 1, 1, 2]
    pred = (x.pow(2).sum((1, 2, 3)) / 2)[:, None]
    r1 = d_r1_loss(pred, x)
    assert r1.item() == pytest.approx(((1 + 4) + (9 + 0)) / 2)
    (g,) = torch.autograd.grad(r1, x)
    assert torch.allclose(g, x.detach())


def test_g_path_regularize():
    """G(w) = 3 w + w^2 elementwise, a [B, n, d] code seen as a [B, 1, n, d] image: the Jacobian
    applied to the noise y is (3 + 2 w) y, so a sample's length is the square root of the mean over
    n of the sum over d of ((3 + 2 w) y)^2."""
    b, n, d = 3, 2, 4
    w = torch.randn(b, n, d, generator=torch.Generator().manual_seed(1), requires_grad=True)
    img = (3 * w + w * w).reshape(b, 1, n, d)
    torch.manual_seed(7)
    penalty, mean, lengths = g_path_regularize(img, w, torch.tensor(0.5), decay=0.1)
    torch.manual_seed(7)  # the same noise: unit expected norm over the image's n * d pixels
    y = (torch.randn(b, 1, n, d) / math.sqrt(n * d)).reshape(b, n, d).tolist()
    ws = w.tolist()
    want_lengths = [math.sqrt(sum(((3 + 2 * ws[i][j][k]) * y[i][j][k]) ** 2 for j in range(n) for k in range(d)) / n)
                    for i in range(b)]
    want_mean = 0.5 + 0.1 * (sum(want_lengths) / b - 0.5)
    want_penalty = sum((x - want_mean) ** 2 for x in want_lengths) / b
    assert lengths.tolist() == pytest.approx(want_lengths, rel=1e-5)
    assert mean.item() == pytest.approx(want_mean, rel=1e-5)
    assert penalty.item() == pytest.approx(want_penalty, rel=1e-5)
    assert not mean.requires_grad and penalty.requires_grad  # the running mean is a statistic, not a loss
