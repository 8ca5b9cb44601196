"""Redistributable quality cases made from the project's own example and procedural material.

    python -m mattransfer.evaluation.quality_cases --out runs/cases [--example ../examples/material]

Writes case folders in the research layout (`python -m mattransfer.evaluation.quality --cases ...`):
  * example_1024, example_2048: the example material upscaled (circular bicubic, so it still
    tiles) with a fine grain added above the 256 px working resolution's band: albedo speckle,
    small pits in the normal map and roughness variation, so a full-resolution result has input
    detail to keep that the optimisation at 256 px never sees. The photo stays the example's.
  * tread_plate: a procedural diamond tread plate given as normal and roughness maps only (no
    albedo, no specular), with a flash photo of dark worn metal made with the project's renderer
    (a bright highlight in the middle, scratches, sensor noise, JPEG).
  * flat_tiles: square tiles of flat colours with grout lines, and a flash photo of speckled
    terrazzo (chips of many sizes and colours in a light binder).
All made here from seeds, free to redistribute; the last two at 512 px.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from scipy import ndimage

from ..bundle.render import Light, render
from ..training.procedural.maps import height_to_normal
from ..training.procedural.noise import blur, grid, spectral_noise
from .make_example import save_maps
from .quality import load_maps

MODELS = Path(__file__).resolve().parents[2]
WORKING = 256  # the default working resolution: the grain lives above its band


def upscale_wrapped(maps: np.ndarray, res: int) -> np.ndarray:
    """[C, r, r] -> [C, res, res] by cubic splines on the torus (the map still tiles)."""
    f = res / maps.shape[-1]
    return np.stack([ndimage.zoom(c, f, order=3, mode="grid-wrap", grid_mode=True) for c in maps]).astype(np.float32)


def fine_grain(rng: np.random.Generator, res: int, working: int = WORKING) -> np.ndarray:
    """Periodic noise [res, res] of unit spread with every frequency above the working band."""
    return spectral_noise(rng, res, beta=1.0, fmin=working / 2 + 8)


def with_grain(maps: np.ndarray, rng: np.random.Generator, working: int = WORKING) -> np.ndarray:
    """The maps with a grain above `working`'s band in albedo (6% of the value), normals (pits of
    a height field) and roughness."""
    res = maps.shape[-1]
    out = maps.copy()
    grain = lambda: fine_grain(rng, res, working)  # noqa: E731
    albedo = (out[0:3] + 1) / 2
    out[0:3] = np.clip(albedo * (1 + 0.06 * grain()), 0, 1) * 2 - 1
    height = grain() * (0.35 / res)  # a slope of about 0.35 at the pixel scale
    bump = height_to_normal(height)
    nx, ny = out[3] + bump[0], out[4] + bump[1]
    norm = np.maximum(1.0, np.sqrt(nx * nx + ny * ny) / 0.999)
    out[3], out[4] = nx / norm, ny / norm
    out[5] = np.clip(out[5] + 0.08 * grain(), -1, 1)
    return out


def example_at(example: Path, res: int, out: Path, seed: int) -> Path:
    case = out / f"example_{res}"
    case.mkdir(parents=True, exist_ok=True)
    src = load_maps(example, Image.open(example / "albedo.png").size[0])
    save_maps(with_grain(upscale_wrapped(src, res), np.random.default_rng(seed)), case)
    shutil.copy(example / "target.png", case / "target.png")
    return case


def save_photo(rgb: np.ndarray, path: Path, rng: np.random.Generator, noise: float = 0.01) -> None:
    """[3, H, W] in [0, 1] with a little sensor noise, as a JPEG of quality 92."""
    rgb = np.clip(rgb + noise * rng.standard_normal(rgb.shape), 0, 1)
    Image.fromarray((np.moveaxis(rgb, 0, -1) * 255).round().astype(np.uint8)).save(path, quality=92)


def flash_photo(maps: np.ndarray) -> np.ndarray:
    """The maps rendered under the point light (a flash next to the camera), [3, H, W]."""
    with torch.no_grad():
        return render(torch.from_numpy(maps[None].astype(np.float32)), Light.preset("point"))[0].numpy()


def tread_plate(out: Path, rng: np.random.Generator, res: int = 512) -> Path:
    """Raised lozenges in a herringbone grid (8 x 8 cells, alternating +-45 degrees) on a flat
    plate, as normal and roughness maps; the photo: dark worn steel under a flash."""
    case = out / "tread_plate"
    case.mkdir(parents=True, exist_ok=True)
    u, v = grid(res)
    cells = 8
    cu, cv = (u * cells) % 1.0 - 0.5, (v * cells) % 1.0 - 0.5
    parity = ((np.floor(u * cells) + np.floor(v * cells)) % 2) * 2 - 1  # +1 / -1 per cell
    a, b = (cu + parity * cv) / np.sqrt(2), (cu - parity * cv) / np.sqrt(2)
    lozenge = np.clip(1 - (np.abs(a) / 0.38) ** 2 - (np.abs(b) / 0.09) ** 2, 0, 1)
    height = (np.sqrt(lozenge) * 0.004).astype(np.float32)
    height += blur(spectral_noise(rng, res, beta=2.0, fmin=4), 1.0) * 0.00015
    maps = np.zeros((9, res, res), np.float32)
    maps[3:5] = height_to_normal(height)
    rough = 0.42 + 0.05 * spectral_noise(rng, res, beta=1.5, fmin=2) - 0.12 * (lozenge > 0)
    maps[5] = np.clip(rough, 0, 1) * 2 - 1
    maps[0:3], maps[6:9] = 0.0, 0.04 * 2 - 1
    save_maps(maps, case)
    for unused in ("albedo.png", "specular.png"):
        (case / unused).unlink()
    # The photo: dark steel with brighter worn streaks and scratches, a metal's F0, a flash.
    photo = np.zeros((9, res, res), np.float32)
    wear = np.clip(spectral_noise(rng, res, beta=2.5, fmin=2) * 0.5 + 0.3, 0, 1)
    scratch = np.clip(spectral_noise(rng, res, beta=0.5, fmin=40, aniso=12.0, angle=0.4) - 1.6, 0, 1)
    base = 0.09 + 0.08 * wear + 0.25 * scratch
    photo[0:3] = np.clip(base * np.array([1.0, 0.98, 0.95])[:, None, None], 0, 1) * 2 - 1
    photo[3:5] = height_to_normal(blur(spectral_noise(rng, res, beta=2.0, fmin=8), 0.7) * 0.0006)
    photo[5] = np.clip(0.38 + 0.15 * wear - 0.2 * scratch, 0.05, 1) * 2 - 1
    photo[6:9] = np.clip(0.35 + 0.25 * scratch, 0, 1) * 2 - 1
    save_photo(flash_photo(photo), case / "target.jpg", rng)
    return case


TERRAZZO_PALETTE = np.array([[0.95, 0.94, 0.92], [0.35, 0.34, 0.33], [0.12, 0.12, 0.13], [0.62, 0.38, 0.28],
                             [0.55, 0.56, 0.52], [0.78, 0.66, 0.52]])


def fine_terrazzo(rng: np.random.Generator, res: int) -> np.ndarray:
    """[3, res, res] albedo of a fine terrazzo: 1-3 px chips of the palette's colours over about
    40% of a light binder (thresholded, slightly blurred white noise), tileable."""
    binder = np.array([0.82, 0.80, 0.76])[:, None, None] * (1 + 0.03 * spectral_noise(rng, res, beta=2.0))
    albedo = np.broadcast_to(binder, (3, res, res)).copy()
    chips = ndimage.gaussian_filter(rng.standard_normal((res, res)), 0.8, mode="wrap")
    kind = ndimage.gaussian_filter(rng.standard_normal((res, res)), 1.2, mode="wrap")
    mask = chips > np.quantile(chips, 0.6)
    index = np.clip(((kind - kind.min()) / np.ptp(kind) * len(TERRAZZO_PALETTE)).astype(int), 0,
                    len(TERRAZZO_PALETTE) - 1)
    albedo[:, mask] = TERRAZZO_PALETTE[index[mask]].T
    return albedo


def flat_tiles(out: Path, rng: np.random.Generator, res: int = 512, n: int = 4, name: str = "flat_tiles",
               fine: bool = False) -> Path:
    """n x n square tiles, each one flat colour (beige to grey), in grout lines; the photo:
    speckled terrazzo under a flash (with `fine`, of 1-3 px chips: finer than the 64 px stage
    can show)."""
    case = out / name
    case.mkdir(parents=True, exist_ok=True)
    u, v = grid(res)
    fu, fv = (u * n) % 1.0, (v * n) % 1.0
    edge = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv))  # distance to the grout, cells
    body = np.clip((edge - 0.1 / n) / (0.04 / n), 0, 1)
    ids = (np.floor(v * n) * n + np.floor(u * n)).astype(int)
    colours = np.array([0.74, 0.70, 0.62]) * (0.85 + 0.25 * rng.random((n * n, 1)))
    tile = np.moveaxis(colours[ids], -1, 0)
    grout = np.array([0.45, 0.44, 0.42])[:, None, None]
    maps = np.zeros((9, res, res), np.float32)
    maps[0:3] = (tile * body + grout * (1 - body)) * 2 - 1
    maps[3:5] = height_to_normal((np.sqrt(body) * 0.002).astype(np.float32))
    maps[5] = (0.35 * body + 0.85 * (1 - body)) * 2 - 1
    maps[6:9] = 0.04 * 2 - 1
    save_maps(maps, case)
    photo = np.zeros((9, res, res), np.float32)
    if fine:
        photo[0:3] = np.clip(fine_terrazzo(rng, res), 0, 1) * 2 - 1
        photo[5] = 0.3 * 2 - 1
        photo[6:9] = 0.04 * 2 - 1
        save_photo(flash_photo(photo), case / "target.jpg", rng)
        return case
    # Terrazzo: chips of marble-like colours and sizes (2 to 14 px) in a light binder.
    binder = np.array([0.82, 0.80, 0.76])[:, None, None] * (1 + 0.03 * spectral_noise(rng, res, beta=2.0))
    albedo = np.broadcast_to(binder, (3, res, res)).copy()
    palette = TERRAZZO_PALETTE
    yy, xx = np.mgrid[0:res, 0:res]
    for _ in range(2600):
        r = rng.uniform(1.0, 7.0) ** 1.0
        cx, cy = rng.uniform(0, res, 2)
        dx = (xx - cx + res / 2) % res - res / 2
        dy = (yy - cy + res / 2) % res - res / 2
        angle, squash = rng.uniform(0, np.pi), rng.uniform(0.5, 1.0)
        ex = dx * np.cos(angle) + dy * np.sin(angle)
        ey = (-dx * np.sin(angle) + dy * np.cos(angle)) / squash
        chip = ex * ex + ey * ey < r * r
        albedo[:, chip] = (palette[rng.integers(len(palette))] * rng.uniform(0.9, 1.1))[:, None]
    photo[0:3] = np.clip(albedo, 0, 1) * 2 - 1
    photo[5] = 0.3 * 2 - 1
    photo[6:9] = 0.04 * 2 - 1
    save_photo(flash_photo(photo), case / "target.jpg", rng)
    return case


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--example", default=str(MODELS.parent / "examples" / "material"))
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args(argv)
    out = Path(args.out)
    for res in (1024, 2048):
        print(example_at(Path(args.example), res, out, args.seed + res))
    print(tread_plate(out, np.random.default_rng(args.seed + 1)))
    print(flat_tiles(out, np.random.default_rng(args.seed + 2)))
    print(flat_tiles(out, np.random.default_rng(args.seed + 3), n=2, name="fine_terrazzo_tiles", fine=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
