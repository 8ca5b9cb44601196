"""How the full-resolution step was chosen: candidate ways from a working-resolution result to the
input's size, scored on a job's working-resolution output. Not part of the product.

    python experiments/fullres_candidates.py CASE_DIR JOB_OUT_DIR [CANDIDATE ...]

JOB_OUT_DIR holds a job's png16 maps at the working resolution (256), e.g. from
`material-transfer run --material CASE_DIR --spec '{"seed": 1, "outputs": {"formats": ["png16"],
"resolution": 256}}' --out JOB_OUT_DIR`. Prints, per candidate, the texture distance at the output
size (against the photo resized to it) and at the working resolution, the detail kept (the band
above 256 px, `quality.detail`), structure and seam z.
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
from PIL import Image
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mattransfer.evaluation import quality as q  # noqa: E402

W = 256


def up(x: np.ndarray, n: int, order: int = 3) -> np.ndarray:
    f = n / x.shape[-1]
    return np.stack([ndimage.zoom(c, f, order=order, mode="grid-wrap", grid_mode=True) for c in x]).astype(np.float32)


def down(x: np.ndarray, n: int) -> np.ndarray:
    k = x.shape[-1] // n
    return x.reshape(x.shape[0], n, k, n, k).mean(axis=(2, 4))


def box(x: np.ndarray, r: int) -> np.ndarray:
    return ndimage.uniform_filter(x, size=(1, 2 * r + 1, 2 * r + 1), mode="wrap")


def slope(i: np.ndarray, o: np.ndarray, r: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Local linear fit o ~ a i + b in (2r+1)^2 windows around the torus."""
    mi, mo = box(i, r), box(o, r)
    a = (box(i * o, r) - mi * mo) / (box(i * i, r) - mi * mi + eps)
    return a, mo - a * mi


def finish(m: np.ndarray) -> np.ndarray:
    m = np.clip(m, -1, 1)
    s = np.maximum(1, np.sqrt(m[3] ** 2 + m[4] ** 2) / 0.999)
    m[3:5] /= s
    return m


def lum(m: np.ndarray) -> np.ndarray:
    return np.tensordot([0.2126, 0.7152, 0.0722], m[0:3], axes=1)


def candidates(case: Path, F: np.ndarray, Iw: np.ndarray, Ow: np.ndarray) -> dict[str, Callable[[], np.ndarray]]:
    n = F.shape[-1]
    H = F - up(down(F, W), n)
    U = up(Ow, n)

    def luma_add(s: float = 1.0) -> np.ndarray:
        R = U + s * H
        R[0:3] = U[0:3] + s * lum(H)[None]
        return R

    def luma_ratio() -> np.ndarray:
        ratio = np.clip((lum((F + 1) / 2) + 0.02) / (lum((F - H + 1) / 2) + 0.02), 0.25, 4.0)
        R = U + H
        R[0:3] = ((U[0:3] + 1) / 2 * ratio) * 2 - 1
        return R

    def gain(r: int, eps: float) -> np.ndarray:
        return U + up(np.clip(slope(Iw, Ow, r, eps)[0], 0, 2), n, order=1) * H

    def guided(r: int, eps: float) -> np.ndarray:
        a, b = slope(Iw, Ow, r, eps)
        return up(box(a, r), n, order=1) * F + up(box(b, r), n, order=1)

    def chosen() -> np.ndarray:
        """luma_add with the photo's strength (the product's method)."""
        path = q.targets_of(case)[0]
        side = min(min(Image.open(path).size), n)
        s = 1.0
        if side > W:
            band = lambda a: a - up(down(a, W), side)  # noqa: E731
            photo, rendering = q.load_photo(path, side), q.render_maps(q.load_maps(case, side))
            s = min(1.0, float(band(photo).std() / band(rendering).std()))
        print(f"{case.name}: detail strength {s:.2f}")
        return luma_add(s)

    return {"bicubic": lambda: U, "detail": lambda: U + H, "detail_luma_ratio": luma_ratio, "detail_luma": luma_add,
            "gain_r4": lambda: gain(4, 1e-3), "gain_r2": lambda: gain(2, 1e-2), "guided_r4": lambda: guided(4, 1e-3),
            "chosen": chosen}


def working_output(out: Path) -> np.ndarray:
    """The job's png16 maps, named as the research layout names them."""
    tmp = Path(tempfile.mkdtemp())
    for m in q.MAPS:
        shutil.copy(out / f"{m}_16.png", tmp / f"{m}.png")
    return q.load_maps(tmp, W)


def main(case: Path, out: Path, only: list[str]) -> dict[str, dict[str, float]]:
    n = Image.open(q.find(case, "albedo")).size[0]
    F, Iw, Ow = q.load_maps(case, n), q.load_maps(case, W), working_output(out)
    photos = [q.load_photo(p, n) for p in q.targets_of(case)]
    photos_w = [q.load_photo(p, W) for p in q.targets_of(case)]
    regions, regions_w = q.regions_of(case, n), q.regions_of(case, W)
    rows = {}
    for name, make in candidates(case, F, Iw, Ow).items():
        if only and name not in only:
            continue
        R = finish(make())
        img = q.render_maps(R)
        img_w = down(img, W)
        tex = [q.texture_distance(img, photos[r.target], r.material, r.photo, seed=i) for i, r in enumerate(regions)]
        tex_w = [q.texture_distance(img_w, photos_w[r.target], r.material, r.photo, seed=i)
                 for i, r in enumerate(regions_w)]
        rows[name] = {"texture": float(np.mean(tex)), "texture_working": float(np.mean(tex_w)),
                      "detail": q.detail(F, R, W), "structure": q.structure(F, R)["mean"],
                      "seam_z": q.maps_seam_z(R), "seam_excess": q.maps_seam_excess(R)}
        print(case.name, name, {k: round(v, 3) for k, v in rows[name].items()}, flush=True)
    return rows


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]), indent=1))
