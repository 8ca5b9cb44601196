"""Redistributable quality cases made from the project's own example and procedural material.

    python -m mattransfer.quality_cases --out runs/cases [--example ../examples/material]

Writes case folders in the research layout (`python -m mattransfer.quality --cases ...`):
  * example_1024, example_2048: the example material upscaled (circular bicubic, so it still
    tiles) with a fine grain added above the 256 px working resolution's band: albedo speckle,
    small pits in the normal map and roughness variation, so a full-resolution result has input
    detail to keep that the optimisation at 256 px never sees. The photo stays the example's.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from .make_example import save_maps
from .procedural.maps import height_to_normal
from .procedural.noise import spectral_noise
from .quality import load_maps

MODELS = Path(__file__).resolve().parents[1]
WORKING = 256  # the default working resolution: the grain lives above its band


def upscale_wrapped(maps: np.ndarray, res: int) -> np.ndarray:
    """[C, r, r] -> [C, res, res] by cubic splines on the torus (the map still tiles)."""
    f = res / maps.shape[-1]
    return np.stack([ndimage.zoom(c, f, order=3, mode="grid-wrap", grid_mode=True) for c in maps]).astype(np.float32)


def fine_grain(rng: np.random.Generator, res: int) -> np.ndarray:
    """Periodic noise [res, res] of unit spread with every frequency above the working band."""
    return spectral_noise(rng, res, beta=1.0, fmin=WORKING / 2 + 8)


def with_grain(maps: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The maps with a grain in albedo (luminance, 6% of the value), normals (pits of a height
    field) and roughness."""
    res = maps.shape[-1]
    out = maps.copy()
    albedo = (out[0:3] + 1) / 2
    out[0:3] = np.clip(albedo * (1 + 0.06 * fine_grain(rng, res)), 0, 1) * 2 - 1
    height = fine_grain(rng, res) * (0.35 / res)  # a slope of about 0.35 at the pixel scale
    bump = height_to_normal(height)
    nx, ny = out[3] + bump[0], out[4] + bump[1]
    norm = np.maximum(1.0, np.sqrt(nx * nx + ny * ny) / 0.999)
    out[3], out[4] = nx / norm, ny / norm
    out[5] = np.clip(out[5] + 0.08 * fine_grain(rng, res), -1, 1)
    return out


def example_at(example: Path, res: int, out: Path, seed: int) -> Path:
    case = out / f"example_{res}"
    case.mkdir(parents=True, exist_ok=True)
    src = load_maps(example, Image.open(example / "albedo.png").size[0])
    save_maps(with_grain(upscale_wrapped(src, res), np.random.default_rng(seed)), case)
    shutil.copy(example / "target.png", case / "target.png")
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
