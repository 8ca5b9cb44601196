"""Losses of the method: sliced Wasserstein and sliced Cramér on VGG features with transfer
rules, content, projection and style terms.

Random directions and resampling indices are inputs, drawn by the caller from the job seed, so
every function here is deterministic.
"""
from __future__ import annotations

import torch
from torch import Tensor


def gather_rules(feat: Tensor, idx: Tensor) -> Tensor:
    """feat [1, C, h, w], idx int64 [R, n] into the flattened h*w positions -> [R, C, n].

    torch.gather, not index_select: its backward exports as ScatterElements(add), while
    index_select's exports as ScatterND(add), which onnxruntime's CPU kernel runs in parallel
    without guarding duplicate indices (onnxruntime#18048, #23396). Resampled regions repeat
    positions, so that gradient lost updates at random on 2+ threads."""
    c = feat.shape[1]
    flat = feat.reshape(c, -1)
    r, n = idx.shape
    g = torch.gather(flat, 1, idx.reshape(1, -1).expand(c, -1))  # [C, R*n]
    return g.reshape(c, r, n).permute(1, 0, 2)


def project(samples: Tensor, dirs: Tensor) -> Tensor:
    """samples [R, C, n], dirs [C, D] (unit columns) -> projections [R, D, n]."""
    return torch.matmul(dirs.t().unsqueeze(0), samples)


def rule_mean(per_rule: Tensor, weights: Tensor) -> Tensor:
    """Weighted mean over rules; zero when no rule is active at this layer."""
    return (per_rule * weights).sum() / torch.clamp(weights.sum(), min=1e-8)


def sliced_wasserstein(feat: Tensor, idx: Tensor, tgt_sorted: Tensor, dirs: Tensor,
                       weights: Tensor) -> Tensor:
    """Resampled sliced Wasserstein: L1 between sorted projections (research variant)."""
    proj = project(gather_rules(feat, idx), dirs)
    srt = torch.sort(proj, dim=-1).values
    per_rule = (srt - tgt_sorted).abs().mean(dim=(1, 2))
    return rule_mean(per_rule, weights)


def sliced_cramer(feat: Tensor, idx: Tensor, tgt_proj: Tensor, dirs: Tensor, weights: Tensor,
                  p: float = 2.0) -> Tensor:
    """Sliced Cramér distance: (integral |F_mat - F_tgt|^p dx)^(1/p) over the merged sorted
    support of each projection, averaged over directions. p=2 is the Cramér distance."""
    proj = project(gather_rules(feat, idx), dirs)
    n = proj.shape[-1]
    merged = torch.cat([proj, tgt_proj], dim=-1)
    values, order = torch.sort(merged, dim=-1)
    from_mat = (order < n).to(values.dtype)
    cdf_mat = torch.cumsum(from_mat, dim=-1) / n
    cdf_tgt = torch.cumsum(1 - from_mat, dim=-1) / tgt_proj.shape[-1]
    gaps = values[..., 1:] - values[..., :-1]
    integral = ((cdf_mat - cdf_tgt)[..., :-1].abs().pow(p) * gaps).sum(dim=-1)
    per_rule = (integral + 1e-12).pow(1.0 / p).mean(dim=1)
    return rule_mean(per_rule, weights)


def l1(a: Tensor, b: Tensor) -> Tensor:
    return (a - b).abs().mean()


def map_l1(maps: Tensor, ref: Tensor, map_weights: Tensor) -> Tensor:
    """Per-map L1 with weights [albedo, normal, roughness, specular]."""
    terms = torch.stack([
        l1(maps[:, 0:3], ref[:, 0:3]),
        l1(maps[:, 3:5], ref[:, 3:5]),
        l1(maps[:, 5:6], ref[:, 5:6]),
        l1(maps[:, 6:9], ref[:, 6:9]),
    ])
    return (terms * map_weights).sum()


def normal_smoothness(maps: Tensor) -> Tensor:
    """Total variation of the normals' x, y with wrap-around differences (keeps tiling)."""
    n = maps[:, 3:5]
    dx = n - torch.cat([n[..., :, 1:], n[..., :, :1]], dim=-1)
    dy = n - torch.cat([n[..., 1:, :], n[..., :1, :]], dim=-2)
    return dx.abs().mean() + dy.abs().mean()
