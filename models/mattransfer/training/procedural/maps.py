"""From physical fields (albedo, height, roughness, specular) to the 9-channel map tensor.

Layout (ARCHITECTURE.md): albedo 0:3 (sRGB-encoded), normal x, y 3:5 (OpenGL, +Y up),
roughness 5, specular 6:9, every channel mapped from [0, 1] (normals from [-1, 1]) to [-1, 1].
"""

from __future__ import annotations

import numpy as np

F32 = np.float32


def height_to_normal(height: np.ndarray) -> np.ndarray:
    """Normals (x, y) [2, H, W] of a height field in tile units, by circular central differences.

    x grows to the right, y grows upwards (OpenGL): the row above is +y."""
    res_y, res_x = height.shape
    dhdx = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) * F32(res_x / 2.0)
    dhdy = (np.roll(height, 1, axis=0) - np.roll(height, -1, axis=0)) * F32(res_y / 2.0)
    inv = 1.0 / np.sqrt(dhdx * dhdx + dhdy * dhdy + 1.0)
    return np.stack([-dhdx * inv, -dhdy * inv]).astype(F32)


def downsample(x: np.ndarray, factor: int) -> np.ndarray:
    """Box filter over the last two axes (keeps periodicity: blocks never straddle the seam)."""
    if factor == 1:
        return x
    *lead, h, w = x.shape
    return x.reshape(*lead, h // factor, factor, w // factor, factor).mean(axis=(-3, -1))


def pack(albedo: np.ndarray, height: np.ndarray, roughness: np.ndarray, specular: np.ndarray,
         factor: int = 1) -> np.ndarray:
    """Physical fields at factor*res -> maps [9, res, res] in [-1, 1].

    albedo [3,H,W] sRGB in [0,1]; height [H,W] tile units; roughness [H,W]; specular [3,H,W] or
    [H,W] (linear F0)."""
    if specular.ndim == 2:
        specular = np.broadcast_to(specular, (3,) + specular.shape)
    normal = height_to_normal(height.astype(F32))
    out = np.concatenate([
        np.clip(albedo, 0.0, 1.0) * 2.0 - 1.0,
        normal,
        np.clip(roughness, 0.0, 1.0)[None] * 2.0 - 1.0,
        np.clip(specular, 0.0, 1.0) * 2.0 - 1.0,
    ]).astype(F32)
    return np.clip(downsample(out, factor), -1.0, 1.0).astype(F32)


def augment(maps: np.ndarray, k: int, flip: bool) -> np.ndarray:
    """Rotate by k * 90 degrees counter-clockwise, then optionally mirror left-right, keeping the
    normal vectors consistent with the moved pixels. maps [..., 9, H, W]."""
    out = np.rot90(maps, k=k % 4, axes=(-2, -1))
    nx = out[..., 3, :, :].copy()
    ny = out[..., 4, :, :].copy()
    out = out.copy()
    # A counter-clockwise quarter turn of the picture maps a vector (x, y) to (-y, x).
    for _ in range(k % 4):
        nx, ny = -ny, nx
    out[..., 3, :, :] = nx
    out[..., 4, :, :] = ny
    if flip:
        out = out[..., ::-1].copy()
        out[..., 3, :, :] *= -1.0
    return np.ascontiguousarray(out)
