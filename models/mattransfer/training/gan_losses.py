"""The StyleGAN2 losses, as rosinality's stylegan2-pytorch names them: the logistic loss of D, the
R1 penalty on reals, the non-saturating loss of G and the path-length regulariser of G.

Each takes the predictions or images of one step and returns a scalar (the path-length one also its
running mean and the lengths); the weights, the lazy intervals and the backward are the trainer's.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def d_logistic_loss(real_pred: Tensor, fake_pred: Tensor) -> Tensor:
    """D's logistic loss: softplus(-D(real)) + softplus(D(fake)), each averaged over the batch."""
    return F.softplus(fake_pred).mean() + F.softplus(-real_pred).mean()


def d_r1_loss(real_pred: Tensor, real_img: Tensor) -> Tensor:
    """R1 (Mescheder et al. 2018): the squared norm of dD(real)/d(real) per sample, averaged;
    `real_img` must require grad and `real_pred` be computed from it. The graph is kept, so the
    penalty can be differentiated for D's update."""
    (grad,) = torch.autograd.grad(real_pred.sum(), real_img, create_graph=True)
    return grad.float().pow(2).reshape(grad.shape[0], -1).sum(1).mean()


def g_nonsaturating_loss(fake_pred: Tensor) -> Tensor:
    """G's non-saturating loss: softplus(-D(fake)), averaged over the batch."""
    return F.softplus(-fake_pred).mean()


def g_path_regularize(fake_img: Tensor, latents: Tensor, mean_path_length: Tensor, decay: float = 0.01
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Path-length regularisation (Karras et al. 2020): the Jacobian of G at `latents` [B, n, d]
    applied to image noise of unit expected norm (drawn from torch's global RNG), its length per
    sample against an exponential running mean. Returns the penalty (with its graph), the updated
    mean (detached) and the lengths."""
    noise = torch.randn_like(fake_img) / math.sqrt(fake_img.shape[2] * fake_img.shape[3])
    (grad,) = torch.autograd.grad((fake_img * noise).sum(), latents, create_graph=True)
    lengths = torch.sqrt(grad.float().pow(2).sum(2).mean(1))
    mean = mean_path_length + decay * (lengths.mean() - mean_path_length)
    penalty = (lengths - mean).pow(2).mean()
    return penalty, mean.detach(), lengths
