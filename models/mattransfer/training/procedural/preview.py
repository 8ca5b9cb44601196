"""Pictures of maps: a small numpy GGX renderer (the formulas of REFERENCE.md) and sample sheets.

This renderer is only for looking at data and samples (sheets, reports); the differentiable
renderer of the bundle lives in `mattransfer/bundle/render.py`.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw


def render(maps: np.ndarray, light_pos=(0.0, 0.0, 25.0), camera_pos=(0.0, 0.0, 25.0),
           power: float = 3300.0, plane_size: float = 30.0, directional: bool = False) -> np.ndarray:
    """maps [9, H, W] in [-1, 1] -> image [3, H, W] in [0, 1] (sRGB), GGX / Cook-Torrance.

    Point light at light_pos (or, with directional, light from direction light_pos), camera at
    camera_pos; the plane spans plane_size, pixel (i, j) at ((j+.5)/W-.5, -((i+.5)/H-.5)) * size."""
    m = maps.astype(np.float64)
    _, h, w = m.shape
    albedo = ((m[0:3] + 1) / 2).clip(0, 1) ** 2.2
    nx, ny = m[3], m[4]
    nz = np.sqrt(np.clip(1 - nx * nx - ny * ny, 0, 1))
    n = np.stack([nx, ny, nz])
    n /= np.linalg.norm(n, axis=0, keepdims=True) + 1e-12
    rough = ((m[5] + 1) / 2).clip(0, 1)
    f0 = ((m[6:9] + 1) / 2).clip(0, 1)
    xs = ((np.arange(w) + 0.5) / w - 0.5) * plane_size
    ys = ((np.arange(h) + 0.5) / h - 0.5) * plane_size
    pos = np.stack([np.broadcast_to(xs[None, :], (h, w)), np.broadcast_to(-ys[:, None], (h, w)),
                    np.zeros((h, w))])
    lp = np.asarray(light_pos, np.float64)[:, None, None]
    cp = np.asarray(camera_pos, np.float64)[:, None, None]
    if directional:
        l = np.broadcast_to(lp / np.linalg.norm(lp), pos.shape)
        d2 = 1.0
    else:
        l = lp - pos
        d2 = (l * l).sum(0)
        l = l / np.sqrt(d2)
    v = cp - pos
    v = v / np.linalg.norm(v, axis=0, keepdims=True)
    hv = l + v
    hv /= np.linalg.norm(hv, axis=0, keepdims=True)
    ndl = np.clip((n * l).sum(0), 1e-6, 1)
    ndv = np.clip((n * v).sum(0), 1e-6, 1)
    ndh = np.clip((n * hv).sum(0), 0, 1)
    vdh = np.clip((v * hv).sum(0), 0, 1)
    alpha = np.maximum(rough * rough, 1e-3)
    a2 = alpha * alpha
    dd = a2 / (np.pi * (ndh * ndh * (a2 - 1) + 1) ** 2)
    k = alpha / 2
    g = (ndl / (ndl * (1 - k) + k)) * (ndv / (ndv * (1 - k) + k))
    fr = f0 + (1 - f0) * 2.0 ** ((-5.55473 * vdh - 6.98316) * vdh)
    spec = dd * fr * g / (4 * ndl * ndv)
    diff = albedo / np.pi * (1 - f0)
    rad = (diff + spec) * ndl / d2 * power
    return (np.clip(rad, 1e-6, 1) ** (1 / 2.2)).astype(np.float32)


def to_uint8(img: np.ndarray) -> np.ndarray:
    """[C, H, W] in [0, 1] (C = 1 or 3) -> [H, W, 3] uint8."""
    if img.shape[0] == 1:
        img = np.repeat(img, 3, 0)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).transpose(1, 2, 0)


def map_images(maps: np.ndarray) -> list[np.ndarray]:
    """The four map images (albedo, normal, roughness, specular), each [3, H, W] in [0, 1]."""
    nx, ny = maps[3], maps[4]
    nz = np.sqrt(np.clip(1 - nx * nx - ny * ny, 0, 1))
    normal = (np.stack([nx, ny, nz]) + 1) / 2
    return [(maps[0:3] + 1) / 2, normal, np.repeat((maps[5:6] + 1) / 2, 3, 0), (maps[6:9] + 1) / 2]


def material_row(maps: np.ndarray, tile_preview: bool = True) -> list[np.ndarray]:
    """Pictures for one material: 4 maps, head-on point light, grazing light, optionally the
    grazing render of a 2x2 tiling (shows seams)."""
    imgs = map_images(maps)
    imgs.append(render(maps))
    imgs.append(render(maps, light_pos=(-30.0, 30.0, 12.0), power=5000.0))
    if tile_preview:
        tiled = np.tile(maps, (1, 2, 2))
        r = render(tiled, light_pos=(-30.0, 30.0, 12.0), power=5000.0)
        h = maps.shape[1]
        imgs.append(np.asarray(Image.fromarray(to_uint8(r)).resize((h, h), Image.LANCZOS),
                               np.float32).transpose(2, 0, 1) / 255.0)
    return imgs


COLUMNS = ["albedo", "normal", "roughness", "specular", "render", "grazing", "2x2 tiled"]


def sheet(rows: list[tuple[str, list[np.ndarray]]], path: str, header: list[str] | None = None,
          label_width: int = 70) -> None:
    """Write a grid of pictures: each row (label, [C,H,W] images in [0,1])."""
    h = rows[0][1][0].shape[1]
    ncol = max(len(r[1]) for r in rows)
    top = 14 if header else 0
    pad = 2
    im = Image.new("RGB", (label_width + ncol * (h + pad), top + len(rows) * (h + pad)), (30, 30, 30))
    draw = ImageDraw.Draw(im)
    if header:
        for j, name in enumerate(header):
            draw.text((label_width + j * (h + pad) + 2, 1), name, fill=(230, 230, 230))
    for i, (label, imgs) in enumerate(rows):
        y = top + i * (h + pad)
        draw.text((3, y + h // 2 - 6), label, fill=(230, 230, 230))
        for j, img in enumerate(imgs):
            im.paste(Image.fromarray(to_uint8(img)), (label_width + j * (h + pad), y))
    im.save(path)
