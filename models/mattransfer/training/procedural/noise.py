"""Periodic building blocks on the unit torus: spectral noise, wrapped cells, wrapped lookups.

Every function here returns fields that are periodic with period `res` pixels in both axes, so
anything composed from them (pointwise maps, warps by periodic offsets, sums) tiles seamlessly.
Arrays are float32, indexed [row, col]; `u` grows to the right, `v` grows downwards, both in [0, 1).
"""

from __future__ import annotations

import numpy as np

F32 = np.float32


def grid(res: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (u, v), each [res, res] in [0, 1)."""
    t = (np.arange(res, dtype=F32) + F32(0.5)) / F32(res)
    return np.broadcast_to(t[None, :], (res, res)), np.broadcast_to(t[:, None], (res, res))


def _radial_freq(res: int, aniso: float = 1.0, angle: float = 0.0) -> np.ndarray:
    """|k| on the rfft2 lattice (integer cycles per tile), optionally stretched along `angle`.

    aniso > 1 makes features long along the direction `angle` (radians, 0 = along u)."""
    ky = np.fft.fftfreq(res, d=1.0 / res).astype(F32)[:, None]
    kx = np.fft.rfftfreq(res, d=1.0 / res).astype(F32)[None, :]
    if aniso == 1.0:
        return np.sqrt(kx * kx + ky * ky)
    c, s = np.cos(angle), np.sin(angle)
    # ky axis points down in the image; the rotation only shapes the filter, periodicity is kept.
    along = kx * c + ky * s
    across = -kx * s + ky * c
    return np.sqrt((along * aniso) ** 2 + (across / np.sqrt(aniso)) ** 2)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (0.5 * (1.0 + np.tanh(0.5 * x))).astype(F32)


def spectral_noise(
    rng: np.random.Generator,
    res: int,
    beta: float = 2.0,
    fmin: float = 1.0,
    fmax: float | None = None,
    aniso: float = 1.0,
    angle: float = 0.0,
    n: int | None = None,
) -> np.ndarray:
    """Gaussian noise with power spectrum ~ |k|^-beta for fmin <= |k| <= fmax (cycles per tile).

    Periodic by construction (inverse FFT). Normalised to zero mean, unit std. With `n`, returns
    [n, res, res] independent fields."""
    shape = (res, res) if n is None else (n, res, res)
    white = rng.standard_normal(shape, dtype=F32)
    spec = np.fft.rfft2(white)
    k = _radial_freq(res, aniso, angle)
    fmax = res / 2.0 if fmax is None else fmax
    with np.errstate(divide="ignore"):
        amp = np.where(k > 0, np.maximum(k, 1e-6) ** (-beta / 2.0), 0.0).astype(F32)
    # Soft band edges avoid ringing.
    amp *= _sigmoid((k - fmin) * 2.0)
    amp *= _sigmoid(-(k - fmax) * (16.0 / max(fmax, 1.0)))
    out = np.fft.irfft2(spec * amp, s=(res, res)).astype(F32)
    axes = (-2, -1)
    out -= out.mean(axis=axes, keepdims=True)
    out /= out.std(axis=axes, keepdims=True) + F32(1e-8)
    return out


def band_noise(rng: np.random.Generator, res: int, f0: float, width: float = 0.5, n: int | None = None,
               aniso: float = 1.0, angle: float = 0.0) -> np.ndarray:
    """Noise concentrated around frequency f0 (cycles per tile), relative bandwidth `width`."""
    shape = (res, res) if n is None else (n, res, res)
    white = rng.standard_normal(shape, dtype=F32)
    k = _radial_freq(res, aniso, angle)
    amp = np.exp(-0.5 * ((k - f0) / (width * f0 + 1e-6)) ** 2).astype(F32)
    amp[0, 0] = 0.0
    out = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(res, res)).astype(F32)
    out -= out.mean(axis=(-2, -1), keepdims=True)
    out /= out.std(axis=(-2, -1), keepdims=True) + F32(1e-8)
    return out


def blur(x: np.ndarray, sigma_px: float) -> np.ndarray:
    """Circular Gaussian blur (FFT), sigma in pixels, over the last two axes."""
    if sigma_px <= 0:
        return x
    res_y, res_x = x.shape[-2:]
    ky = np.fft.fftfreq(res_y).astype(F32)[:, None]
    kx = np.fft.rfftfreq(res_x).astype(F32)[None, :]
    g = np.exp(-2.0 * (np.pi * sigma_px) ** 2 * (kx * kx + ky * ky)).astype(F32)
    return np.fft.irfft2(np.fft.rfft2(x) * g, s=(res_y, res_x)).astype(F32)


def sample_wrap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around. img [..., H, W]; x, y in pixel units (any real value)."""
    h, w = img.shape[-2:]
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(F32)
    fy = (y - y0).astype(F32)
    x0 = x0.astype(np.int64) % w
    y0 = y0.astype(np.int64) % h
    x1 = (x0 + 1) % w
    y1 = (y0 + 1) % h
    a = img[..., y0, x0]
    b = img[..., y0, x1]
    c = img[..., y1, x0]
    d = img[..., y1, x1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def warp(img: np.ndarray, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Sample img at (u + du, v + dv) (offsets in tile units, periodic fields keep tiling)."""
    h, w = img.shape[-2:]
    jj, ii = np.meshgrid(np.arange(w, dtype=F32), np.arange(h, dtype=F32))
    return sample_wrap(img, jj + du * w, ii + dv * h)


def voronoi(
    rng: np.random.Generator,
    res: int,
    gx: int,
    gy: int | None = None,
    jitter: float = 0.9,
    u: np.ndarray | None = None,
    v: np.ndarray | None = None,
    row_offset: float = 0.0,
    reach: int = 1,
) -> dict[str, np.ndarray]:
    """Wrapped Voronoi of one jittered point per cell of a gx x gy grid on the torus.

    Searches the (2*reach+1)^2 neighbouring cells of each pixel's cell. `u`, `v` may be warped
    coordinates (periodic offsets keep the result tileable). `row_offset` shifts odd rows by that
    fraction of a cell (0.5 gives a hexagonal arrangement; needs an even gy to wrap).
    Returns f1, f2 (distances in tile units, isotropic metric), id (cell index, int), and the
    per-cell random values `cell_rand` [gy*gx, 4] for colouring."""
    gy = gx if gy is None else gy
    if u is None or v is None:
        u, v = grid(res)
    cell_pts = rng.random((gy, gx, 2), dtype=F32)
    pts_x = (np.arange(gx, dtype=F32)[None, :] + 0.5 + jitter * (cell_pts[..., 0] - 0.5)) / gx
    pts_y = (np.arange(gy, dtype=F32)[:, None] + 0.5 + jitter * (cell_pts[..., 1] - 0.5)) / gy
    if row_offset:
        pts_x = pts_x + (np.arange(gy)[:, None] % 2) * (row_offset / gx)
    pts_x = pts_x % 1.0
    cu = np.floor(u * gx).astype(np.int64)
    cv = np.floor(v * gy).astype(np.int64)
    f1 = np.full(u.shape, 10.0, F32)
    f2 = np.full(u.shape, 10.0, F32)
    ids = np.zeros(u.shape, np.int64)
    for oy in range(-reach, reach + 1):
        for ox in range(-reach, reach + 1):
            ci = (cu + ox) % gx
            cj = (cv + oy) % gy
            px = pts_x[cj, ci]
            py = pts_y[cj, ci]
            dx = u - px
            dx -= np.round(dx)
            dy = v - py
            dy -= np.round(dy)
            d = np.sqrt(dx * dx + dy * dy)
            closer = d < f1
            f2 = np.where(closer, f1, np.minimum(f2, d))
            ids = np.where(closer, cj * gx + ci, ids)
            f1 = np.where(closer, d, f1)
    return {"f1": f1, "f2": f2, "id": ids, "cell_rand": rng.random((gy * gx, 4), dtype=F32)}


def cell_layout(
    u: np.ndarray,
    v: np.ndarray,
    nrows: int,
    ncols: int,
    row_offsets: np.ndarray,
) -> dict[str, np.ndarray]:
    """Rows of rectangular cells (bricks, tiles, planks) wrapping on the torus.

    Row r holds ncols cells shifted by row_offsets[r] (fraction of a cell). Returns the distance to
    the nearest cell edge in tile units (`edge`), the cell id, and local coordinates in [0, 1)."""
    pv = v * nrows
    row = np.floor(pv).astype(np.int64) % nrows
    fy = pv - np.floor(pv)
    pu = u * ncols - row_offsets[row]
    col = np.floor(pu).astype(np.int64) % ncols
    fx = pu - np.floor(pu)
    ex = np.minimum(fx, 1 - fx) / ncols
    ey = np.minimum(fy, 1 - fy) / nrows
    return {"edge": np.minimum(ex, ey).astype(F32), "id": row * ncols + col, "fx": fx.astype(F32),
            "fy": fy.astype(F32), "row": row, "col": col, "ex": ex.astype(F32), "ey": ey.astype(F32)}


def contour_distance(f: np.ndarray) -> np.ndarray:
    """Approximate distance (tile units) to the zero level set of a smooth periodic field f,
    |f| / |grad f| with circular central differences. Gives lines of a controllable width."""
    res = f.shape[-1]
    gx = (np.roll(f, -1, axis=-1) - np.roll(f, 1, axis=-1)) * (res / 2.0)
    gy = (np.roll(f, -1, axis=-2) - np.roll(f, 1, axis=-2)) * (res / 2.0)
    return (np.abs(f) / (np.sqrt(gx * gx + gy * gy) + 1e-6)).astype(F32)


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0 + 1e-12), 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).astype(F32)


def hsv_to_rgb(h: np.ndarray | float, s: np.ndarray | float, v: np.ndarray | float) -> np.ndarray:
    """HSV in [0, 1] to RGB, stacked on a new leading axis of length 3."""
    h, s, v = np.broadcast_arrays(np.asarray(h, F32) % 1.0, np.asarray(s, F32), np.asarray(v, F32))
    k = np.stack([(5.0 + h * 6.0) % 6.0, (3.0 + h * 6.0) % 6.0, (1.0 + h * 6.0) % 6.0])
    return (v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)).astype(F32)


def jitter_color(rng: np.random.Generator, rgb, amount: float = 0.05) -> np.ndarray:
    """A base colour with a small random offset, clipped to [0, 1]."""
    rgb = np.asarray(rgb, F32)
    return np.clip(rgb + rng.normal(0.0, amount, 3).astype(F32), 0.0, 1.0)
