"""Material families. Each takes (rng, res) and returns physical fields at res x res:

    albedo [3, res, res] sRGB in [0, 1], height [res, res] in tile units (the tile is 1 x 1),
    roughness [res, res] in [0, 1], specular [3, res, res] linear F0.

All structure comes from the periodic primitives in `noise.py` with integer cell counts, so every
family tiles by construction. Parameters and palettes are drawn from `rng` only (deterministic).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .noise import (
    F32,
    band_noise,
    blur,
    cell_layout,
    contour_distance,
    grid,
    hsv_to_rgb,
    jitter_color,
    smoothstep,
    spectral_noise,
    voronoi,
)

Fields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

DIELECTRIC = 0.04


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _pick(rng: np.random.Generator, options: list) -> object:
    return options[int(rng.integers(len(options)))]


def _dielectric(rng: np.random.Generator, res: int, lo: float = 0.03, hi: float = 0.06) -> np.ndarray:
    return np.full((3, res, res), _u(rng, lo, hi), F32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Lerp between colour fields/constants a, b [3, ...] with weight t [...]."""
    a = np.asarray(a, F32)
    b = np.asarray(b, F32)
    if a.ndim == 1:
        a = a[:, None, None]
    if b.ndim == 1:
        b = b[:, None, None]
    return (a * (1 - t) + b * t).astype(F32)


def _shade(col: np.ndarray, field: np.ndarray, amount: float) -> np.ndarray:
    """Multiply a colour [3] or [3,H,W] by (1 + amount * field), keeping it in [0, 1]."""
    col = np.asarray(col, F32)
    if col.ndim == 1:
        col = col[:, None, None]
    return np.clip(col * (1.0 + amount * field)[None], 0.0, 1.0).astype(F32)


def _cavity(height: np.ndarray, res: int, radius_px: float) -> np.ndarray:
    """Positive in crevices (below the local mean height), normalised to about [0, 1]."""
    c = blur(height, radius_px) - height
    s = np.percentile(np.abs(c), 99) + 1e-8
    return np.clip(c / s, 0.0, 1.0).astype(F32)


# ---------------------------------------------------------------------------------------------
# Masonry and tiling


BRICK_COLORS = [(0.55, 0.22, 0.15), (0.62, 0.32, 0.2), (0.48, 0.2, 0.16), (0.7, 0.5, 0.35),
                (0.42, 0.38, 0.36), (0.75, 0.68, 0.55), (0.35, 0.16, 0.12), (0.58, 0.42, 0.3)]
MORTAR_COLORS = [(0.72, 0.7, 0.66), (0.55, 0.53, 0.5), (0.8, 0.77, 0.7), (0.35, 0.34, 0.33),
                 (0.66, 0.6, 0.5)]


def bricks(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    nrows = int(rng.integers(5, 15))
    aspect = _u(rng, 1.8, 3.6)
    ncols = max(1, int(round(nrows / aspect)))
    bond = _u(rng, 0, 1)
    offsets = (np.arange(nrows) * 0.5 % 1.0) if bond < 0.7 else rng.random(nrows)
    offsets = (offsets + rng.normal(0, 0.04, nrows)).astype(F32)
    wu = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=8) * _u(rng, 0.0, 0.004)
    wv = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=8) * _u(rng, 0.0, 0.004)
    lay = cell_layout(u + wu, v + wv, nrows, ncols, offsets)
    mortar = _u(rng, 0.12, 0.3) / nrows * 0.5
    wear = spectral_noise(rng, res, beta=1.6, fmin=4)
    edge = lay["edge"] + wear * _u(rng, 0.001, 0.005)
    body = smoothstep(mortar, mortar + _u(rng, 0.002, 0.008), edge)
    n_cells = nrows * ncols
    cell_r = rng.random((n_cells, 4), dtype=F32)
    per = cell_r[lay["id"]]
    rough_surface = spectral_noise(rng, res, beta=_u(rng, 1.2, 2.0), fmin=6)
    depth = _u(rng, 0.006, 0.015)
    height = body * (depth + rough_surface * _u(rng, 0.0004, 0.0015) + (per[..., 0] - 0.5) * 0.002)
    height += (1 - body) * spectral_noise(rng, res, beta=1.0, fmin=8) * 0.0006

    base = np.asarray(_pick(rng, BRICK_COLORS), F32)
    spread = _u(rng, 0.04, 0.16)
    cols = np.clip(base[None, :] * (1 + (cell_r[:, 1:2] - 0.5) * 2 * spread)
                   + rng.normal(0, spread * 0.2, (n_cells, 3)).astype(F32), 0, 1)
    brick_col = cols[lay["id"]].transpose(2, 0, 1)
    mottle = spectral_noise(rng, res, beta=2.0, fmin=2)
    grit = spectral_noise(rng, res, beta=0.5, fmin=16)
    brick_col = _shade(brick_col, mottle * 0.12 + grit * 0.06 + (per[..., 2] - 0.5) * 0.2, 1.0)
    mortar_col = _shade(jitter_color(rng, _pick(rng, MORTAR_COLORS), 0.04), grit, 0.1)
    albedo = _mix(mortar_col, brick_col, body)
    dirt = smoothstep(0.5, 2.5, spectral_noise(rng, res, beta=2.5, fmin=1)) * _u(rng, 0, 0.5)
    albedo = _shade(albedo, -dirt, 0.6)
    rough = body * _u(rng, 0.65, 0.9) + (1 - body) * 0.95
    rough = np.clip(rough + grit * 0.04, 0, 1)
    return albedo, height, rough, _dielectric(rng, res)


TILE_COLORS_HSV = [(0.58, 0.7, 0.6), (0.0, 0.0, 0.92), (0.08, 0.5, 0.75), (0.35, 0.4, 0.55),
                   (0.0, 0.0, 0.15), (0.6, 0.3, 0.8), (0.95, 0.5, 0.7), (0.12, 0.25, 0.85),
                   (0.5, 0.5, 0.5), (0.05, 0.75, 0.55)]


def tiles(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    kind = _u(rng, 0, 1)
    n = int(rng.integers(2, 11))
    glossy = _u(rng, 0.05, 0.35)
    if kind < 0.2:  # hexagonal / cellular tiles
        gy = 2 * int(rng.integers(2, 6))
        cells = voronoi(rng, res, gx=max(1, int(round(gy * 0.87))), gy=gy, jitter=0.0, row_offset=0.5,
                        reach=2)
        edge = (cells["f2"] - cells["f1"]) * 0.5
        ids = cells["id"]
        n_cells = cells["cell_rand"].shape[0]
        grout = _u(rng, 0.004, 0.012)
    else:
        ncols = n * int(rng.integers(1, 3)) if kind > 0.75 else n
        nrows = n
        offsets = np.zeros(nrows, F32) if kind < 0.85 else (np.arange(nrows) * 0.5 % 1.0).astype(F32)
        lay = cell_layout(u, v, nrows, ncols, offsets)
        edge, ids, n_cells = lay["edge"], lay["id"], nrows * ncols
        grout = _u(rng, 0.06, 0.18) / max(nrows, ncols) * 0.5
    bevel = _u(rng, 0.001, 0.006)
    body = smoothstep(grout, grout + bevel, edge)
    profile = np.sqrt(np.clip((edge - grout) / bevel, 0, 1)).astype(F32)
    wave = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=12)
    per = rng.random((n_cells, 4), dtype=F32)
    height = profile * _u(rng, 0.003, 0.008) + body * (wave * 0.0004 + (per[ids, 0] - 0.5) * 0.001)

    mode = _u(rng, 0, 1)
    hsv = np.asarray(_pick(rng, TILE_COLORS_HSV), F32) + rng.normal(0, 0.04, 3).astype(F32)
    if mode < 0.45:  # one colour with slight variation
        vals = np.clip(hsv[2] + (per[:, 1] - 0.5) * _u(rng, 0.02, 0.2), 0, 1)
        cols = hsv_to_rgb(np.full(n_cells, hsv[0]), np.full(n_cells, np.clip(hsv[1], 0, 1)), vals).T
    elif mode < 0.7:  # checker or two colours
        hsv2 = np.asarray(_pick(rng, TILE_COLORS_HSV), F32)
        pick = (per[:, 1] < _u(rng, 0.2, 0.6)).astype(F32)
        c1 = hsv_to_rgb(hsv[0], np.clip(hsv[1], 0, 1), np.clip(hsv[2], 0, 1))
        c2 = hsv_to_rgb(hsv2[0], hsv2[1], hsv2[2])
        cols = c1[None] * (1 - pick[:, None]) + c2[None] * pick[:, None]
    else:  # mosaic of a hue range
        h = hsv[0] + (per[:, 1] - 0.5) * _u(rng, 0.05, 0.3)
        s = np.clip(hsv[1] + (per[:, 2] - 0.5) * 0.4, 0, 1)
        val = np.clip(hsv[2] + (per[:, 3] - 0.5) * 0.5, 0.05, 1)
        cols = hsv_to_rgb(h, s, val).T
    tile_col = cols[ids].transpose(2, 0, 1).astype(F32)
    cloud = spectral_noise(rng, res, beta=2.5, fmin=2)
    tile_col = _shade(tile_col, cloud, _u(rng, 0.0, 0.12))
    grout_col = jitter_color(rng, _pick(rng, MORTAR_COLORS), 0.05)
    grit = spectral_noise(rng, res, beta=0.5, fmin=16)
    albedo = _mix(_shade(grout_col, grit, 0.15), tile_col, body)
    rough = body * np.clip(glossy + cloud * 0.03, 0.02, 1) + (1 - body) * _u(rng, 0.75, 0.95)
    return albedo, height, rough.astype(F32), _dielectric(rng, res, 0.035, 0.06)


# ---------------------------------------------------------------------------------------------
# Wood


WOOD_HSV = [(0.08, 0.55, 0.75), (0.07, 0.6, 0.45), (0.05, 0.55, 0.55), (0.09, 0.4, 0.85),
            (0.07, 0.15, 0.6), (0.06, 0.65, 0.32), (0.1, 0.5, 0.7)]


def wood(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    nrows = int(rng.integers(2, 9)) if _u(rng, 0, 1) < 0.85 else 1
    ncols = int(rng.integers(1, 4))
    lay = cell_layout(u, v, nrows, ncols, rng.random(nrows).astype(F32))
    per = rng.random((nrows * ncols, 4), dtype=F32)
    pid = lay["id"]
    # Grain: rings across the plank, distorted by low-frequency noise stretched along the plank.
    stretch = _u(rng, 6, 20)
    d1 = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=24, aniso=stretch, angle=0.0)
    d2 = spectral_noise(rng, res, beta=2.0, fmin=2, fmax=64, aniso=stretch * 2, angle=0.0)
    ring_freq = _u(rng, 3, 12) * nrows
    phase = (lay["fy"] / nrows + per[pid, 0]) * ring_freq + d1 * _u(rng, 0.4, 1.5) + d2 * 0.15
    ring = phase - np.floor(phase)
    late = smoothstep(_u(rng, 0.5, 0.75), 0.95, ring) * (1 - smoothstep(0.97, 1.0, ring))
    fibre = spectral_noise(rng, res, beta=0.8, fmin=8, aniso=_u(rng, 15, 40), angle=0.0)
    base = np.asarray(_pick(rng, WOOD_HSV), F32) + rng.normal(0, [0.01, 0.05, 0.06]).astype(F32)
    hue = base[0] + (per[pid, 1] - 0.5) * 0.02
    sat = np.clip(base[1] + (per[pid, 2] - 0.5) * 0.15, 0, 1)
    val = np.clip(base[2] * (1 + (per[pid, 3] - 0.5) * _u(rng, 0.1, 0.5)), 0, 1)
    contrast = _u(rng, 0.2, 0.5)
    val = val * (1 - contrast * late) * (1 + fibre * 0.05)
    albedo = hsv_to_rgb(hue, np.clip(sat * (1 + 0.3 * late), 0, 1), np.clip(val, 0, 1))

    gap = _u(rng, 0.001, 0.004)
    body = smoothstep(gap, gap + 0.0015, lay["edge"])
    height = body * (0.004 + late * _u(rng, 0.0, 0.0008) + fibre * 0.0002 + (per[pid, 0] - 0.5) * 0.001)
    albedo = _mix(albedo * 0.3, albedo, body)
    varnish = _u(rng, 0, 1) < 0.5
    r0 = _u(rng, 0.25, 0.45) if varnish else _u(rng, 0.55, 0.8)
    rough = np.clip(r0 + late * 0.08 + fibre * 0.03, 0, 1) * body + (1 - body) * 0.9
    return albedo, height, rough.astype(F32), _dielectric(rng, res, 0.035, 0.05)


# ---------------------------------------------------------------------------------------------
# Stone


STONE_HSV = [(0.08, 0.1, 0.55), (0.07, 0.25, 0.5), (0.6, 0.05, 0.45), (0.1, 0.3, 0.65),
             (0.05, 0.35, 0.4), (0.0, 0.0, 0.3), (0.12, 0.2, 0.75)]


def stone(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    g = int(rng.integers(3, 10))
    wu = spectral_noise(rng, res, beta=2.5, fmin=2, fmax=32) * (0.15 / g)
    wv = spectral_noise(rng, res, beta=2.5, fmin=2, fmax=32) * (0.15 / g)
    cells = voronoi(rng, res, gx=g, gy=g, jitter=_u(rng, 0.6, 1.0), u=(u + wu) % 1.0, v=(v + wv) % 1.0)
    cr = cells["cell_rand"]
    ids = cells["id"]
    edge = (cells["f2"] - cells["f1"]) * 0.5
    cell = 1.0 / g
    pebbles = _u(rng, 0, 1) < 0.4
    if pebbles:  # rounded stones separated by sand
        radius = cell * (0.35 + 0.2 * cr[ids, 0])
        dome = np.clip(1 - (cells["f1"] / radius) ** 2, 0, 1)
        shape = np.sqrt(dome).astype(F32)
        body = smoothstep(0.0, 0.15, dome)
    else:  # cobbles / flagstones with joints
        joint = _u(rng, 0.04, 0.12) * cell
        round_w = _u(rng, 0.1, 0.4) * cell
        shape = np.sqrt(np.clip((edge - joint) / round_w, 0, 1)).astype(F32)
        body = smoothstep(joint, joint + 0.002, edge)
    detail = spectral_noise(rng, res, beta=_u(rng, 1.5, 2.5), fmin=4)
    height = shape * cell * _u(rng, 0.08, 0.25) * (0.7 + 0.6 * cr[ids, 1]) + body * detail * 0.0008
    height += (1 - body) * spectral_noise(rng, res, beta=0.8, fmin=16) * 0.0004

    base = np.asarray(_pick(rng, STONE_HSV), F32)
    var = _u(rng, 0.05, 0.3)
    hue = base[0] + (cr[ids, 2] - 0.5) * var * 0.3
    sat = np.clip(base[1] + (cr[ids, 3] - 0.5) * var, 0, 1)
    val = np.clip(base[2] + (cr[ids, 1] - 0.5) * var * 1.5, 0.05, 1)
    stone_col = hsv_to_rgb(hue, sat, val)
    speck = spectral_noise(rng, res, beta=0.3, fmin=24)
    stone_col = _shade(stone_col, detail * 0.08 + speck * 0.08, 1.0)
    filler = hsv_to_rgb(*(np.asarray(_pick(rng, STONE_HSV), F32) * [1, 1, 0.8]))
    filler = _shade(filler, speck, 0.2)
    albedo = _mix(filler, stone_col, body)
    albedo = _shade(albedo, -_cavity(height, res, res / 64), 0.25)
    wet = _u(rng, 0, 1) < 0.2
    r_stone = _u(rng, 0.35, 0.6) if wet else _u(rng, 0.6, 0.9)
    rough = body * np.clip(r_stone + detail * 0.05, 0, 1) + (1 - body) * 0.95
    return albedo, height, rough.astype(F32), _dielectric(rng, res)


# ---------------------------------------------------------------------------------------------
# Plaster


PLASTER_HSV = [(0.1, 0.05, 0.92), (0.1, 0.15, 0.85), (0.08, 0.35, 0.7), (0.55, 0.1, 0.8),
               (0.04, 0.45, 0.65), (0.15, 0.25, 0.8), (0.0, 0.0, 0.75), (0.3, 0.12, 0.7)]


def plaster(rng: np.random.Generator, res: int) -> Fields:
    style = _u(rng, 0, 1)
    n1 = spectral_noise(rng, res, beta=_u(rng, 1.6, 2.6), fmin=2)
    n2 = spectral_noise(rng, res, beta=1.0, fmin=24)
    if style < 0.35:  # knock-down: flattened blobs
        t = _u(rng, -0.2, 0.6)
        h = np.clip(n1, t, t + _u(rng, 0.2, 0.8))
        height = (h - t) * 0.002 + n2 * 0.00015
    elif style < 0.65:  # trowel marks: anisotropic strokes in a few directions
        h = np.zeros((res, res), F32)
        for _ in range(int(rng.integers(2, 4))):
            h += spectral_noise(rng, res, beta=2.5, fmin=2, aniso=_u(rng, 1.5, 4), angle=_u(rng, 0, np.pi))
        height = h * 0.0006 + n2 * 0.0002
    else:  # fine stucco grain
        height = spectral_noise(rng, res, beta=_u(rng, 0.5, 1.2), fmin=8) * 0.0004 + n1 * 0.0006
    base = np.asarray(_pick(rng, PLASTER_HSV), F32) + rng.normal(0, [0.02, 0.04, 0.04]).astype(F32)
    col = hsv_to_rgb(base[0], np.clip(base[1], 0, 1), np.clip(base[2], 0, 1))
    stain = spectral_noise(rng, res, beta=3.0, fmin=1)
    albedo = _shade(col, stain * _u(rng, 0.0, 0.08) + n2 * 0.02, 1.0)
    albedo = _shade(albedo, -_cavity(height, res, res / 48), _u(rng, 0.05, 0.2))
    rough = np.clip(_u(rng, 0.7, 0.95) + n2 * 0.03, 0, 1)
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res)


# ---------------------------------------------------------------------------------------------
# Leather


LEATHER_HSV = [(0.06, 0.6, 0.35), (0.07, 0.5, 0.2), (0.0, 0.0, 0.08), (0.0, 0.65, 0.35),
               (0.08, 0.55, 0.6), (0.6, 0.3, 0.2), (0.1, 0.35, 0.75), (0.05, 0.7, 0.45)]


def leather(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    g = int(rng.integers(6, 16))
    wu = spectral_noise(rng, res, beta=2.5, fmin=2) * (0.3 / g)
    wv = spectral_noise(rng, res, beta=2.5, fmin=2) * (0.3 / g)
    cells = voronoi(rng, res, gx=g, gy=g, jitter=1.0, u=(u + wu) % 1.0, v=(v + wv) % 1.0)
    edge = (cells["f2"] - cells["f1"]) * 0.5 * g  # in cell units
    crease = 1 - smoothstep(0.0, _u(rng, 0.08, 0.2), edge)
    pebble = np.sqrt(np.clip(edge * 3, 0, 1)).astype(F32)
    fine = spectral_noise(rng, res, beta=1.0, fmin=16)
    height = pebble * (0.5 / g) * _u(rng, 0.15, 0.35) + fine * 0.00015
    tufted = _u(rng, 0, 1) < 0.3
    if tufted:  # upholstery: pillows between diagonal seams with buttons
        k = int(rng.integers(2, 6))
        a = (u + v) * k
        b = (u - v) * k
        fa = a - np.floor(a)
        fb = b - np.floor(b)
        da = np.minimum(fa, 1 - fa)
        db = np.minimum(fb, 1 - fb)
        pillow = np.sin(np.pi * np.clip(np.minimum(da, db) * 2, 0, 1)) ** 0.7
        button = np.exp(-((da ** 2 + db ** 2) / 0.002)).astype(F32)
        height = height + pillow * (0.5 / k) * 0.3 - button * 0.02
        crease = np.maximum(crease * 0.5, 1 - smoothstep(0.0, 0.03, np.minimum(da, db)))
    wrinkles = spectral_noise(rng, res, beta=2.0, fmin=3, aniso=_u(rng, 1, 4), angle=_u(rng, 0, np.pi))
    height = height + wrinkles * _u(rng, 0.0, 0.0006)
    base = np.asarray(_pick(rng, LEATHER_HSV), F32) + rng.normal(0, [0.01, 0.05, 0.04]).astype(F32)
    col = hsv_to_rgb(base[0], np.clip(base[1], 0, 1), np.clip(base[2], 0.02, 1))
    mottle = spectral_noise(rng, res, beta=2.0, fmin=2)
    albedo = _shade(col, mottle * _u(rng, 0.02, 0.08) - crease * _u(rng, 0.15, 0.45), 1.0)
    r0 = _u(rng, 0.3, 0.65)
    rough = np.clip(r0 + crease * 0.15 + fine * 0.03 + mottle * 0.04, 0, 1)
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res, 0.04, 0.07)


# ---------------------------------------------------------------------------------------------
# Fabric


FABRIC_HSV = [(0.6, 0.6, 0.45), (0.0, 0.7, 0.55), (0.1, 0.2, 0.85), (0.33, 0.4, 0.4),
              (0.0, 0.0, 0.2), (0.08, 0.5, 0.6), (0.75, 0.4, 0.4), (0.15, 0.6, 0.7), (0.0, 0.0, 0.9)]


def fabric(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    nx = int(rng.integers(8, 33))
    ny = nx if _u(rng, 0, 1) < 0.6 else int(rng.integers(8, 33))
    weave = _pick(rng, [(1, 1), (2, 1), (3, 1), (2, 2)])  # plain, twill 2/1, twill 3/1, basket
    wu = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=12) * (0.15 / nx)
    wv = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=12) * (0.15 / ny)
    px = (u + wu) * nx
    py = (v + wv) * ny
    ix = np.floor(px).astype(np.int64) % nx
    iy = np.floor(py).astype(np.int64) % ny
    fx = px - np.floor(px)
    fy = py - np.floor(py)
    over, under = weave
    period = over + under
    if weave == (2, 2):  # basket: pairs of threads
        warp_up = ((ix // 2 + iy // 2) % 2) == 0
    else:
        warp_up = ((ix + iy) % period) < over
    thick = _u(rng, 0.6, 0.95)
    # Thread cross-section profiles (0 outside the thread).
    prof_x = np.sqrt(np.clip(1 - ((fx - 0.5) / (thick / 2)) ** 2, 0, 1))  # vertical warp thread
    prof_y = np.sqrt(np.clip(1 - ((fy - 0.5) / (thick / 2)) ** 2, 0, 1))  # horizontal weft thread
    # Undulation: a thread rises where it lies on top.
    h_warp = prof_x * (0.6 + 0.4 * warp_up)
    h_weft = prof_y * (0.6 + 0.4 * (~warp_up))
    on_warp = h_warp >= h_weft
    thread_h = np.maximum(h_warp, h_weft)
    fibres_v = spectral_noise(rng, res, beta=0.8, fmin=16, aniso=20, angle=np.pi / 2)
    fibres_h = spectral_noise(rng, res, beta=0.8, fmin=16, aniso=20, angle=0.0)
    fib = np.where(on_warp, fibres_v, fibres_h)
    scale = 0.5 / max(nx, ny)
    height = (thread_h + fib * 0.05) * scale * _u(rng, 0.2, 0.5)
    base = np.asarray(_pick(rng, FABRIC_HSV), F32) + rng.normal(0, [0.02, 0.05, 0.05]).astype(F32)
    c1 = hsv_to_rgb(base[0], np.clip(base[1], 0, 1), np.clip(base[2], 0.03, 1))
    if _u(rng, 0, 1) < 0.4:  # differently coloured weft (denim, chambray, tweed)
        c2 = hsv_to_rgb(base[0] + _u(rng, -0.1, 0.1), np.clip(base[1] * _u(rng, 0, 0.7), 0, 1),
                        np.clip(base[2] * _u(rng, 0.8, 2.0), 0, 1))
    else:
        c2 = c1 * _u(rng, 0.85, 1.1)
    col = _mix(c2, c1, on_warp.astype(F32))
    per_thread = rng.random(max(nx, ny), dtype=F32)
    tv = np.where(on_warp, per_thread[ix % len(per_thread)], per_thread[iy % len(per_thread)])
    mottle = spectral_noise(rng, res, beta=2.0, fmin=2)
    albedo = _shade(col, (tv - 0.5) * 0.15 + fib * 0.06 + mottle * 0.05 - (1 - thread_h) * 0.5, 1.0)
    rough = np.clip(_u(rng, 0.75, 0.98) + fib * 0.02, 0, 1)
    spec = _dielectric(rng, res, 0.025, 0.045)
    return albedo, height.astype(F32), rough.astype(F32), spec


# ---------------------------------------------------------------------------------------------
# Metals


METALS = {  # linear F0 (specular map values)
    "steel": (0.56, 0.57, 0.58), "aluminium": (0.91, 0.92, 0.92), "iron": (0.53, 0.51, 0.49),
    "copper": (0.95, 0.64, 0.54), "brass": (0.91, 0.78, 0.42), "gold": (1.0, 0.78, 0.34),
    "titanium": (0.54, 0.5, 0.45), "chrome": (0.55, 0.56, 0.55), "zinc": (0.66, 0.68, 0.71),
}


def _metal_f0(rng: np.random.Generator) -> np.ndarray:
    f0 = np.asarray(METALS[_pick(rng, list(METALS))], F32)
    return np.clip(f0 * _u(rng, 0.85, 1.05) + rng.normal(0, 0.015, 3).astype(F32), 0, 1)


def _scratches(rng: np.random.Generator, res: int, count: int) -> np.ndarray:
    """Thin straight-ish scratch lines in a few directions, in [0, 1]."""
    s = np.zeros((res, res), F32)
    for _ in range(count):
        n = band_noise(rng, res, f0=_u(rng, res / 6, res / 3), width=0.4, aniso=_u(rng, 30, 80),
                       angle=_u(rng, 0, np.pi))
        s = np.maximum(s, smoothstep(2.2, 3.5, n))
    return s


def metal(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    f0 = _metal_f0(rng)
    kind = _u(rng, 0, 1)
    brushed_angle = _pick(rng, [0.0, np.pi / 2])
    brush = spectral_noise(rng, res, beta=0.6, fmin=8, aniso=_u(rng, 20, 60), angle=brushed_angle)
    brush_amt = _u(rng, 0.0, 0.12)
    height = brush * brush_amt * 0.00012
    body = np.ones((res, res), F32)
    if kind < 0.5:  # panels with seams and rivets
        nrows = int(rng.integers(1, 5))
        ncols = int(rng.integers(1, 5))
        offs = np.zeros(nrows, F32) if _u(rng, 0, 1) < 0.7 else (np.arange(nrows) * 0.5 % 1).astype(F32)
        lay = cell_layout(u, v, nrows, ncols, offs)
        seam = _u(rng, 0.002, 0.005)
        body = smoothstep(seam, seam + 0.002, lay["edge"])
        height = height + body * 0.004
        if _u(rng, 0, 1) < 0.7:
            inset = _u(rng, 0.015, 0.04)
            pitch = int(rng.integers(3, 9))
            # rivet rows parallel to each cell edge, at distance `inset`
            rx = np.abs(lay["ex"] - inset)
            ry = np.abs(lay["ey"] - inset)
            ty = (lay["fy"] * pitch) % 1.0 - 0.5
            tx = (lay["fx"] * pitch) % 1.0 - 0.5
            r2a = rx ** 2 + (ty / (pitch * nrows)) ** 2
            r2b = ry ** 2 + (tx / (pitch * ncols)) ** 2
            rad = _u(rng, 0.004, 0.008)
            rivet = np.maximum(np.clip(1 - r2a / rad ** 2, 0, 1), np.clip(1 - r2b / rad ** 2, 0, 1))
            height = height + np.sqrt(rivet) * rad * 0.6
    elif kind < 0.75:  # tread plate: raised lozenges in alternating orientation
        n = int(rng.integers(4, 12))
        lay = cell_layout(u, v, n, n, np.zeros(n, F32))
        alt = ((lay["row"] + lay["col"]) % 2).astype(bool)
        cx = lay["fx"] - 0.5
        cy = lay["fy"] - 0.5
        a = np.where(alt, (cx + cy), (cx - cy)) / np.sqrt(2)
        b = np.where(alt, (cx - cy), (cx + cy)) / np.sqrt(2)
        loz = np.clip(1 - (a / 0.38) ** 2 - (b / 0.09) ** 2, 0, 1)
        height = height + np.sqrt(loz) * (0.5 / n) * 0.25
    else:  # hammered / dented sheet
        cells = voronoi(rng, res, gx=int(rng.integers(6, 16)), jitter=1.0)
        height = height - (cells["f1"] ** 2) * _u(rng, 1.0, 3.0)
    scratches = _scratches(rng, res, int(rng.integers(0, 5)))
    height = height - scratches * 0.00015
    smudge = spectral_noise(rng, res, beta=2.5, fmin=1)
    r0 = _u(rng, 0.15, 0.5)
    rough = np.clip(r0 + brush * brush_amt + smudge * 0.05 + scratches * 0.15, 0.03, 1)
    rough = rough * body + (1 - body) * 0.8
    spec = np.broadcast_to(f0[:, None, None], (3, res, res)) * (0.9 + 0.1 * body)[None]
    spec = _mix(np.full(3, 0.04, F32), spec, body)
    dark = _u(rng, 0.0, 0.06)
    albedo = np.full((3, res, res), dark, F32) * (1 + 0.3 * smudge)[None]
    albedo = _mix(np.full(3, 0.05, F32), np.clip(albedo, 0, 1), body)
    return albedo, height.astype(F32), rough.astype(F32), spec.astype(F32)


PAINT_HSV = [(0.0, 0.75, 0.6), (0.58, 0.6, 0.5), (0.33, 0.5, 0.4), (0.13, 0.8, 0.85),
             (0.0, 0.0, 0.9), (0.55, 0.35, 0.65), (0.08, 0.7, 0.7), (0.0, 0.0, 0.2)]
RUST_HSV = (0.05, 0.75, 0.45)


def rust(rng: np.random.Generator, res: int) -> Fields:
    f0 = _metal_f0(rng)
    coverage = _u(rng, -1.0, 1.2)  # threshold on the paint-loss noise
    loss = spectral_noise(rng, res, beta=_u(rng, 2.0, 3.0), fmin=1)
    loss = loss + spectral_noise(rng, res, beta=1.0, fmin=12) * 0.25
    streak = spectral_noise(rng, res, beta=2.0, fmin=2, aniso=_u(rng, 4, 12), angle=np.pi / 2)
    loss = loss + streak * _u(rng, 0, 0.4)
    painted = _u(rng, 0, 1) < 0.8
    chip = smoothstep(coverage, coverage + 0.08, loss) if painted else np.ones((res, res), F32)
    rust_amount = smoothstep(coverage - 0.2, coverage + 0.8, loss) if painted else smoothstep(
        -1.0, 1.0, loss + _u(rng, -0.5, 1.0))
    rust_n = spectral_noise(rng, res, beta=1.5, fmin=4)
    corrosion = np.clip(rust_amount * (0.6 + 0.4 * smoothstep(-1, 1, rust_n)), 0, 1)
    paint_hsv = np.asarray(_pick(rng, PAINT_HSV), F32) + rng.normal(0, [0.02, 0.05, 0.05]).astype(F32)
    paint = hsv_to_rgb(paint_hsv[0], np.clip(paint_hsv[1], 0, 1), np.clip(paint_hsv[2], 0.05, 1))
    fade = spectral_noise(rng, res, beta=2.5, fmin=1)
    paint = _shade(paint, fade * 0.1, 1.0)
    rust_hsv = np.asarray(RUST_HSV, F32) + rng.normal(0, [0.015, 0.08, 0.08]).astype(F32)
    rust_col = hsv_to_rgb(rust_hsv[0] + rust_n * 0.015, np.clip(rust_hsv[1], 0, 1),
                          np.clip(rust_hsv[2] * (1 + rust_n * 0.3), 0.05, 1))
    metal_alb = np.full((3, res, res), 0.03, F32)
    exposed = _mix(metal_alb, rust_col, corrosion)
    albedo = _mix(paint, exposed, chip)
    spec_metal = np.broadcast_to(f0[:, None, None], (3, res, res))
    spec_exposed = _mix(spec_metal, np.full(3, 0.04, F32), corrosion)
    spec = _mix(np.full(3, 0.045, F32), spec_exposed, chip)
    paint_r = _u(rng, 0.25, 0.6)
    rough = chip * (corrosion * (0.85 + rust_n * 0.05) + (1 - corrosion) * _u(rng, 0.3, 0.5)) + \
        (1 - chip) * np.clip(paint_r + fade * 0.04, 0, 1)
    height = (1 - chip) * 0.0006 + corrosion * chip * (rust_n * 0.0003 + 0.0002)
    return albedo, height.astype(F32), np.clip(rough, 0, 1).astype(F32), spec.astype(F32)


# ---------------------------------------------------------------------------------------------
# Ground, grass, marble, concrete


SOIL_HSV = [(0.08, 0.45, 0.35), (0.07, 0.35, 0.5), (0.09, 0.3, 0.6), (0.05, 0.5, 0.3),
            (0.1, 0.25, 0.45), (0.06, 0.55, 0.55)]


def ground(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    base_n = spectral_noise(rng, res, beta=_u(rng, 1.8, 2.6), fmin=2)
    grain = spectral_noise(rng, res, beta=0.5, fmin=24)
    height = base_n * 0.002 + grain * 0.0003
    base = np.asarray(_pick(rng, SOIL_HSV), F32) + rng.normal(0, [0.01, 0.05, 0.05]).astype(F32)
    soil = hsv_to_rgb(base[0], np.clip(base[1], 0, 1), np.clip(base[2], 0.05, 1))
    mottle = spectral_noise(rng, res, beta=2.0, fmin=2)
    albedo = _shade(soil, mottle * 0.12 + grain * 0.1, 1.0)
    rough = np.clip(_u(rng, 0.85, 1.0) + grain * 0.03, 0, 1)
    mode = _u(rng, 0, 1)
    if mode < 0.35:  # cracked dry mud
        g = int(rng.integers(4, 12))
        wu = spectral_noise(rng, res, beta=2.5, fmin=2) * (0.2 / g)
        wv = spectral_noise(rng, res, beta=2.5, fmin=2) * (0.2 / g)
        cells = voronoi(rng, res, gx=g, jitter=1.0, u=(u + wu) % 1.0, v=(v + wv) % 1.0)
        edge = (cells["f2"] - cells["f1"]) * 0.5
        w = _u(rng, 0.002, 0.006)
        crack = 1 - smoothstep(w * 0.5, w, edge)
        curl = np.sqrt(np.clip(edge * g * 2, 0, 1))
        height = height * 0.5 + (1 - crack) * 0.004 * (0.5 + 0.5 * curl) - crack * 0.002
        albedo = _shade(albedo, -crack, 0.6)
    if mode > 0.25:  # scattered pebbles
        g = int(rng.integers(8, 24))
        cells = voronoi(rng, res, gx=g, jitter=1.0)
        cr = cells["cell_rand"][cells["id"]]
        present = cr[..., 0] < _u(rng, 0.2, 0.7)
        radius = (0.15 + 0.3 * cr[..., 1]) / g
        dome = np.clip(1 - (cells["f1"] / radius) ** 2, 0, 1) * present
        height = height + np.sqrt(dome) * radius * 0.5
        peb = hsv_to_rgb(0.08 + (cr[..., 2] - 0.5) * 0.05, 0.1 + 0.2 * cr[..., 3], 0.3 + 0.4 * cr[..., 1])
        m = smoothstep(0.0, 0.2, dome)
        albedo = _mix(albedo, peb, m)
        rough = rough * (1 - m) + m * 0.7
    if _u(rng, 0, 1) < 0.2:  # wet patches
        wet = smoothstep(0.5, 1.2, spectral_noise(rng, res, beta=3.0, fmin=1))
        albedo = _shade(albedo, -wet, 0.4)
        rough = rough * (1 - wet) + wet * 0.3
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res, 0.03, 0.045)


def _strands(rng: np.random.Generator, res: int, g: int, per_cell: int, length: float, width: float,
             angle: float, spread: float, u: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
    """Wrapped thin tapered strands (grass blades, fibres), per_cell strands rooted in each cell of a
    g x g grid, each shorter than a cell. Returns coverage, strand parameter t along the strand
    (0 at the root), the strand's random values, and its depth order."""
    n = g * g * per_cell
    cell = np.repeat(np.arange(g * g), per_cell)
    root_x = ((cell % g) + rng.random(n, dtype=F32)) / g
    root_y = ((cell // g) + rng.random(n, dtype=F32)) / g
    ang = angle + rng.normal(0, spread, n).astype(F32)
    ln = length * (0.6 + 0.4 * rng.random(n, dtype=F32))
    dir_x = np.cos(ang) * ln
    dir_y = -np.sin(ang) * ln  # v grows downwards
    curve = rng.normal(0, 0.15, n).astype(F32) * ln
    depth = rng.random(n, dtype=F32)
    rand = rng.random((n, 3), dtype=F32)
    cu = np.floor(u * g).astype(np.int64)
    cv = np.floor(v * g).astype(np.int64)
    best = np.full(u.shape, -1.0, F32)
    best_t = np.zeros(u.shape, F32)
    best_id = np.zeros(u.shape, np.int64)
    cover = np.zeros(u.shape, F32)
    reach = int(np.ceil(length * g))
    bend_k = curve / np.sqrt(dir_x * dir_x + dir_y * dir_y)
    inv_l2 = 1.0 / (dir_x * dir_x + dir_y * dir_y)
    for oy in range(-reach, reach + 1):
        for ox in range(-reach, reach + 1):
            cidx = ((cv + oy) % g) * g + ((cu + ox) % g)
            for k in range(per_cell):
                sid = cidx * per_cell + k
                dx = u - root_x[sid]
                dx -= np.round(dx)
                dy = v - root_y[sid]
                dy -= np.round(dy)
                ddx, ddy = dir_x[sid], dir_y[sid]
                t = np.clip((dx * ddx + dy * ddy) * inv_l2[sid], 0.0, 1.0)
                bend = bend_k[sid] * t * t  # offset perpendicular, growing with t^2
                px = dx - t * ddx + ddy * bend
                py = dy - t * ddy - ddx * bend
                c = np.clip(1.0 - np.sqrt(px * px + py * py) / (width * (1.0 - 0.85 * t)), 0.0, 1.0)
                take = (c > 0) & (depth[sid] > best)
                best = np.where(take, depth[sid], best)
                best_t = np.where(take, t, best_t)
                best_id = np.where(take, sid, best_id)
                cover = np.where(take, c, cover)
    return {"cover": cover, "t": best_t, "id": best_id, "rand": rand, "depth": best, "hit": best >= 0}


GRASS_HSV = [(0.25, 0.7, 0.55), (0.22, 0.6, 0.5), (0.3, 0.65, 0.35), (0.15, 0.5, 0.65),
             (0.12, 0.45, 0.7), (0.28, 0.5, 0.45)]


def grass(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    fibres = _u(rng, 0, 1) < 0.3
    g = int(rng.integers(6, 11))
    if fibres:  # straw / hair / fur: long thin strands, mostly aligned
        s = _strands(rng, res, g, per_cell=int(rng.integers(10, 18)), length=0.95 / g,
                     width=_u(rng, 0.003, 0.006), angle=_u(rng, 0, np.pi), spread=_u(rng, 0.05, 0.3),
                     u=u, v=v)
        hsv_opts = [(0.1, 0.4, 0.8), (0.08, 0.6, 0.4), (0.0, 0.0, 0.15), (0.1, 0.2, 0.9), (0.07, 0.5, 0.6)]
    else:
        s = _strands(rng, res, g, per_cell=int(rng.integers(8, 16)), length=0.95 / g,
                     width=_u(rng, 0.005, 0.01), angle=_u(rng, 0, 2 * np.pi), spread=_u(rng, 0.6, 2.0),
                     u=u, v=v)
        hsv_opts = GRASS_HSV
    base = np.asarray(_pick(rng, hsv_opts), F32) + rng.normal(0, [0.02, 0.05, 0.05]).astype(F32)
    r = s["rand"][s["id"]]
    hue = base[0] + (r[..., 0] - 0.5) * 0.08
    sat = np.clip(base[1] + (r[..., 1] - 0.5) * 0.3, 0, 1)
    val = np.clip(base[2] * (0.6 + 0.4 * s["t"] + (r[..., 2] - 0.5) * 0.4), 0.02, 1)
    blade = hsv_to_rgb(hue, sat, val)
    under = hsv_to_rgb(*(np.asarray(_pick(rng, SOIL_HSV), F32) * [1, 1, 0.5]))
    hit = s["hit"].astype(F32) * smoothstep(0.0, 0.3, s["cover"])
    depth = np.where(s["hit"], s["depth"], 0.0)
    albedo = _mix(under, blade * (0.55 + 0.45 * depth)[None], hit)
    height = hit * (depth * 0.004 + np.sqrt(s["cover"]) * 0.002 + s["t"] * 0.002)
    rough = np.clip(hit * _u(rng, 0.4, 0.7) + (1 - hit) * 0.95 + (r[..., 1] - 0.5) * 0.1 * hit, 0, 1)
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res, 0.03, 0.05)


MARBLE = [((0.1, 0.03, 0.92), (0.6, 0.05, 0.45)), ((0.1, 0.12, 0.88), (0.08, 0.4, 0.55)),
          ((0.0, 0.0, 0.08), (0.12, 0.2, 0.85)), ((0.4, 0.4, 0.3), (0.4, 0.1, 0.85)),
          ((0.02, 0.3, 0.75), (0.02, 0.5, 0.45)), ((0.6, 0.05, 0.6), (0.0, 0.0, 0.95)),
          ((0.1, 0.25, 0.7), (0.07, 0.5, 0.35))]


def marble(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    turb = spectral_noise(rng, res, beta=_u(rng, 2.6, 3.4), fmin=1, fmax=24)
    turb2 = spectral_noise(rng, res, beta=2.0, fmin=4, fmax=48)
    kx, ky = int(rng.integers(1, 3)), int(rng.integers(-2, 3))
    phase = (kx * u + ky * v) + turb * _u(rng, 0.08, 0.25) + turb2 * _u(rng, 0.005, 0.02)
    dist = contour_distance(np.sin(np.pi * phase * int(rng.integers(1, 3))))
    presence = smoothstep(-1.0, 0.5, spectral_noise(rng, res, beta=2.5, fmin=1))
    soft = np.exp(-((dist / _u(rng, 0.01, 0.05)) ** 2)) * presence  # broad cloudy bands
    crisp = smoothstep(_u(rng, 0.003, 0.009), 0.0, dist) * presence  # sharp veins
    web_f = spectral_noise(rng, res, beta=3.5, fmin=1, fmax=8, aniso=_u(rng, 4, 10),
                           angle=float(np.arctan2(-ky, kx)) + np.pi / 2) + 0.1 * turb2
    web = smoothstep(_u(rng, 0.001, 0.003), 0.0, contour_distance(web_f))  # secondary cracks
    web = web * smoothstep(0.0, 1.5, spectral_noise(rng, res, beta=2.5, fmin=1))
    vein = np.clip(soft * _u(rng, 0.2, 0.6) + crisp * _u(rng, 0.7, 1.0) + web * _u(rng, 0.1, 0.5), 0, 1)
    base_hsv, vein_hsv = _pick(rng, MARBLE)
    b = hsv_to_rgb(*(np.asarray(base_hsv, F32) + rng.normal(0, [0.01, 0.03, 0.03]).astype(F32)).clip(0, 1))
    vc = hsv_to_rgb(*(np.asarray(vein_hsv, F32) + rng.normal(0, [0.01, 0.03, 0.03]).astype(F32)).clip(0, 1))
    cloud = spectral_noise(rng, res, beta=2.5, fmin=1)
    albedo = _mix(_shade(b, cloud, _u(rng, 0.02, 0.1)), vc, vein)
    height = spectral_noise(rng, res, beta=3, fmin=1) * 0.00005 - crisp * 0.00004
    rough = np.clip(_u(rng, 0.04, 0.25) + vein * 0.06 + cloud * 0.01, 0.02, 1)
    if _u(rng, 0, 1) < 0.35:  # slabs with thin joints
        n = int(rng.integers(1, 4))
        lay = cell_layout(u, v, n, n, np.zeros(n, F32))
        body = smoothstep(0.001, 0.0025, lay["edge"])
        height = height + body * 0.002
        albedo = _mix(albedo * 0.5, albedo, body)
        rough = rough * body + (1 - body) * 0.8
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res, 0.04, 0.06)


def concrete(rng: np.random.Generator, res: int) -> Fields:
    asphalt = _u(rng, 0, 1) < 0.4
    base_n = spectral_noise(rng, res, beta=2.2, fmin=1)
    fine = spectral_noise(rng, res, beta=0.4, fmin=24)
    g = int(rng.integers(20, 40))
    cells = voronoi(rng, res, gx=g, jitter=1.0)
    cr = cells["cell_rand"][cells["id"]]
    agg = np.clip(1 - cells["f1"] * g * _u(rng, 1.8, 3.0), 0, 1) * (cr[..., 0] < _u(rng, 0.2, 0.6))
    pores = smoothstep(2.2, 3.0, -spectral_noise(rng, res, beta=0.2, fmin=32))
    height = base_n * 0.0008 + fine * 0.0002 + np.sqrt(agg) * 0.0015 - pores * 0.0008
    if asphalt:
        base = np.asarray([0.0, 0.0, _u(rng, 0.12, 0.25)], F32)
        agg_col = hsv_to_rgb(0.08, 0.05 + 0.1 * cr[..., 1], 0.3 + 0.4 * cr[..., 2])
    else:
        base = np.asarray([_u(rng, 0.05, 0.12), _u(rng, 0.0, 0.12), _u(rng, 0.45, 0.75)], F32)
        agg_col = hsv_to_rgb(0.08, 0.1 * cr[..., 1], base[2] * (0.7 + 0.5 * cr[..., 2]))
    col = hsv_to_rgb(*base)
    albedo = _shade(col, base_n * 0.08 + fine * 0.08, 1.0)
    albedo = _mix(albedo, agg_col, smoothstep(0.0, 0.3, agg) * (0.4 if not asphalt else 0.6))
    albedo = _shade(albedo, -pores, 0.5)
    if _u(rng, 0, 1) < 0.3:  # stains
        st = smoothstep(0.8, 1.8, spectral_noise(rng, res, beta=2.8, fmin=1))
        albedo = _shade(albedo, -st, 0.3)
    rough = np.clip(_u(rng, 0.75, 0.95) + fine * 0.03 - agg * 0.1, 0, 1)
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res)


SAND_HSV = [(0.11, 0.35, 0.8), (0.09, 0.45, 0.7), (0.1, 0.2, 0.85), (0.07, 0.5, 0.55), (0.0, 0.0, 0.35)]


def sand(rng: np.random.Generator, res: int) -> Fields:
    u, v = grid(res)
    kx, ky = int(rng.integers(2, 8)), int(rng.integers(-2, 3))
    warp_n = spectral_noise(rng, res, beta=3.0, fmin=1, fmax=16)
    phase = kx * u + ky * v + warp_n * _u(rng, 0.1, 0.4)
    frac = phase - np.floor(phase)
    asym = _u(rng, 0.6, 0.85)  # ripples: gentle stoss side, steep lee side
    ripple = np.where(frac < asym, frac / asym, (1 - frac) / (1 - asym))
    grain = spectral_noise(rng, res, beta=0.2, fmin=32)
    amp = _u(rng, 0.3, 1.0)
    height = ripple * (1.0 / max(kx, 1)) * 0.06 * amp + grain * 0.0001 + warp_n * 0.0005
    base = np.asarray(_pick(rng, SAND_HSV), F32) + rng.normal(0, [0.01, 0.05, 0.05]).astype(F32)
    col = hsv_to_rgb(base[0], np.clip(base[1], 0, 1), np.clip(base[2], 0.1, 1))
    albedo = _shade(col, grain * 0.12 + (ripple - 0.5) * 0.1 * amp, 1.0)
    rough = np.clip(_u(rng, 0.8, 1.0) + grain * 0.02, 0, 1)
    return albedo, height.astype(F32), rough.astype(F32), _dielectric(rng, res, 0.03, 0.05)


FAMILIES: dict[str, Callable[[np.random.Generator, int], Fields]] = {
    "bricks": bricks,
    "tiles": tiles,
    "wood": wood,
    "stone": stone,
    "plaster": plaster,
    "leather": leather,
    "fabric": fabric,
    "metal": metal,
    "rust": rust,
    "ground": ground,
    "grass": grass,
    "marble": marble,
    "concrete": concrete,
    "sand": sand,
}

# Families whose structure is a regular layout with an integer count per tile (courses, grids,
# planks, weaves, tufting, panels). Only these have a use for a generator's periodic coordinate
# features; on the others (cells, veins, noise) periodic features show as plaid.
LAYOUT_FAMILIES: tuple[str, ...] = ("bricks", "tiles", "wood", "leather", "fabric", "metal")
