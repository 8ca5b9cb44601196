"""How good the service's results are, judged without the VGG that the method optimises.

    python -m mattransfer.evaluation.quality --cases ../examples/material ../../shared/samples/leather \\
        --out runs/quality [--bundle bundles/default] [--binary ../target/release/material-transfer] \\
        [--variant NAME=SPEC.json[@BUNDLE] ...] [--no-run]

Every case is a folder in the research layout (albedo, normal, roughness[, specular], target*,
optional mat_mask/target_mask*/config.json). Every variant (default: the bundle's defaults) is
run through the product itself, `material-transfer run`, and scored against the photo with:
  * texture: sliced Wasserstein distance between 5x5 patches of a Laplacian pyramid of the
    rendering and of the photo (per transfer rule: the material's region against the target's);
    x100, lower is closer. The same for the input maps and for the colour-match baseline (the
    input with its albedo's CIELab mean and spread moved to the photo's, an artist's "match colour");
  * structure: correlation between input and output of the low-passed albedo luminance and normal
    x and y (Gaussian, sigma = resolution / 64), their mean over the channels that have a layout
    at that scale (not only grain); 1 = the layout is kept;
  * seam_z: how unusual the wrap-around boundary of the output maps is among their pixel
    boundaries, or, in a map that repeats (tiles, courses), among the boundaries at the same place
    in each repeat (|z| < 3 is an ordinary boundary: the maps tile);
  * falloff: centre-to-corner brightness ratio of the photo and of the input and output albedo
    (a flash's lighting painted into the albedo shows as an output ratio above the input's);
  * with maps larger than the working resolution (the job's `working_resolution`): detail, the
    correlation between input and output of the band above the working resolution (albedo
    luminance, normal x and y, roughness), and the same measures for the bicubic baseline: the
    output reduced to the working resolution and enlarged again by cubic splines on the torus,
    which is what a result made at the working resolution and enlarged would look like.
Writes quality.json, quality.md and a sheet per case and variant: photo | input | colour match |
output | output tiled 2x2, then the output maps.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageDraw
from skimage import color, filters

from ..bundle.render import Light, render

MODELS = Path(__file__).resolve().parents[2]
REPO = MODELS.parent
MAPS = ("albedo", "normal", "roughness", "specular")
DEFAULTS = {"roughness": 0.5, "specular": 0.04}


# -- inputs ---------------------------------------------------------------------------------
def read_image(path: Path) -> np.ndarray:
    """Any 8/16-bit PNG, JPEG or BMP as float [H, W, C] in [0, 1]."""
    from skimage import io  # reads 16-bit RGB(A) PNGs, unlike PIL

    a = io.imread(str(path))
    a = a.astype(np.float32) / (65535.0 if a.dtype == np.uint16 else 255.0)
    return a[..., None] if a.ndim == 2 else a


def find(folder: Path, stem: str) -> Path | None:
    """`stem` with any image extension; in a job's outputs also its 16-bit PNG (`stem_16.png`)."""
    for name in (f"{stem}{ext}" for ext in (".png", ".jpg", ".jpeg", ".bmp", ".tga", "_16.png")):
        if (folder / name).exists():
            return folder / name
    return None


def resize(a: np.ndarray, res: int) -> np.ndarray:
    """[H, W, C] float to [res, res, C] (Lanczos, no crop: the service resizes photos the same way)."""
    planes = [np.asarray(Image.fromarray(a[..., c]).resize((res, res), Image.LANCZOS)) for c in range(a.shape[2])]
    return np.clip(np.stack(planes, -1), 0.0, 1.0)


def load_maps(folder: Path, res: int) -> np.ndarray:
    """[9, res, res] in [-1, 1]: albedo 0:3, normal x, y 3:5, roughness 5, specular 6:9 (the
    bundle layout; missing maps take their defaults)."""
    out = []
    p = find(folder, "albedo")
    out.append(resize(read_image(p), res)[..., :3] if p else np.full((res, res, 3), 0.5, np.float32))
    p = find(folder, "normal")
    out.append(normal_xy(read_image(p), res) if p else np.full((res, res, 2), 0.5, np.float32))
    p = find(folder, "roughness")
    out.append(resize(read_image(p), res)[..., :3].mean(-1, keepdims=True) if p
               else np.full((res, res, 1), DEFAULTS["roughness"], np.float32))
    p = find(folder, "specular")
    spec = resize(read_image(p), res) if p else np.full((res, res, 1), DEFAULTS["specular"], np.float32)
    out.append(np.repeat(spec[..., :1], 3, -1) if spec.shape[-1] < 3 else spec[..., :3])
    return np.moveaxis(np.concatenate(out, -1), -1, 0) * 2 - 1


def unit(n: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    flat = np.broadcast_to(np.array([0.0, 0.0, 1.0], np.float32), n.shape)
    return np.where(length > 1e-6, n / np.maximum(length, 1e-6), flat)


def normal_xy(a: np.ndarray, res: int) -> np.ndarray:
    """A normal map's x, y at `res` in file values [0, 1], read as the service reads it: each
    vector made unit (a missing or negative z from x and y), then again after resizing."""
    n = np.clip(2 * a[..., :3] - 1, -1, 1) if a.shape[-1] >= 3 else np.zeros(a.shape[:2] + (3,), np.float32)
    z_from_xy = np.sqrt(np.maximum(0.0, 1 - n[..., 0] ** 2 - n[..., 1] ** 2))
    n[..., 2] = np.where(n[..., 2] <= 0, z_from_xy, n[..., 2])
    n = unit(n)
    if n.shape[0] != res or n.shape[1] != res:
        n = np.stack([np.asarray(Image.fromarray(n[..., c].astype(np.float32)).resize((res, res), Image.LANCZOS))
                      for c in range(3)], -1)
        n[..., 2] = np.maximum(n[..., 2], 0)
        n = unit(n)
    return ((n[..., :2] + 1) / 2).astype(np.float32)


def load_photo(path: Path, res: int) -> np.ndarray:
    a = read_image(path)
    a = np.repeat(a[..., :1], 3, -1) if a.shape[-1] < 3 else a[..., :3]
    return np.moveaxis(resize(a, res), -1, 0)


def load_labels(path: Path, res: int) -> np.ndarray:
    """Labels as the service reads them (8-bit luminance), nearest-resized."""
    return np.asarray(Image.open(path).convert("L").resize((res, res), Image.NEAREST))


@dataclass
class Region:
    """One transfer rule: where on the material, which photo, where on the photo."""
    material: np.ndarray  # bool [res, res]
    target: int
    photo: np.ndarray  # bool [res, res]


def targets_of(folder: Path) -> list[Path]:
    if (p := find(folder, "target")) is not None:
        return [p]
    out, i = [], 0
    while (p := find(folder, f"target{i}")) is not None:
        out.append(p)
        i += 1
    return out


def regions_of(folder: Path, res: int) -> list[Region]:
    config = folder / "config.json"
    full = np.ones((res, res), bool)
    if not config.exists():
        return [Region(full, 0, full)]
    labels = json.loads(config.read_text())["labels"]
    mat = load_labels(find(folder, "mat_mask") or find(folder, "material_mask"), res)
    out = []
    for mat_label, (t, t_label) in labels.items():
        mask = find(folder, f"target_mask{t}") or (find(folder, "target_mask") if t == 0 else None)
        out.append(Region(mat == int(mat_label), int(t), load_labels(mask, res) == int(t_label)))
    return out


# -- measures -------------------------------------------------------------------------------
def render_maps(maps: np.ndarray, light: str = "point") -> np.ndarray:
    with torch.no_grad():
        return render(torch.from_numpy(maps[None].astype(np.float32)), Light.preset(light))[0].numpy()


def pyramid(img: np.ndarray, levels: int = 4) -> list[np.ndarray]:
    """Laplacian pyramid of [C, H, W]: `levels` band-pass images, then the low-pass residual."""
    out, cur = [], img
    for _ in range(levels):
        low = np.stack([filters.gaussian(c, sigma=1.0, mode="reflect") for c in cur])
        out.append(cur - low)
        cur = low[:, ::2, ::2]
    out.append(cur)
    return out


# The patches and directions are drawn from a counter-based generator that the service's
# `material::quality` implements too, so that both give the same numbers on the same images: draw
# `index` of `stream` is splitmix64's output function of `(stream << 32) | index`.
_U64 = np.uint64


def draws(stream: int, n: int) -> np.ndarray:
    """Draws 0..n of `stream` as uint64."""
    z = (_U64(stream) << _U64(32)) | np.arange(n, dtype=np.uint64)
    z = z + _U64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
    return z ^ (z >> _U64(31))


def uniforms(stream: int, n: int) -> np.ndarray:
    """n uniform numbers in [0, 1) from the top 53 bits of the draws."""
    return (draws(stream, n) >> _U64(11)).astype(np.float64) / float(1 << 53)


def normals(stream: int, n: int) -> np.ndarray:
    """n standard normal numbers, number i from draws 2i and 2i+1 (Box-Muller)."""
    u = uniforms(stream, 2 * n)
    return np.sqrt(-2.0 * np.log(1.0 - u[0::2])) * np.cos(2.0 * np.pi * u[1::2])


def stream_of(seed: int, level: int, what: int) -> int:
    """The stream of the patches of the image (0) or of the photo (1), or of the directions (2),
    at pyramid level `level` of comparison `seed`."""
    return seed * 64 + level * 4 + what


def patches(band: np.ndarray, mask: np.ndarray, k: int, stream: int, limit: int) -> np.ndarray:
    """Up to `limit` k x k patches [n, C*k*k] of `band` whose centre lies in `mask`: the
    candidates (in row-major order) with the smallest draws of `stream`."""
    c, h, w = band.shape
    r = k // 2
    ys, xs = np.nonzero(mask[r:h - r, r:w - r])
    if len(ys) == 0:
        return np.zeros((0, c * k * k), np.float32)
    pick = np.sort(np.argsort(draws(stream, len(ys)), kind="stable")[:limit])
    ys, xs = ys[pick] + r, xs[pick] + r
    offs = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]
    return np.concatenate([band[:, ys + dy, xs + dx].T for dy, dx in offs], axis=1)


def sliced_wasserstein(a: np.ndarray, b: np.ndarray, stream: int, directions: int = 128) -> float:
    """Mean over random unit directions of the L1 distance between the two sets' quantiles."""
    d = normals(stream, a.shape[1] * directions).reshape(a.shape[1], directions)
    d /= np.linalg.norm(d, axis=0, keepdims=True)
    q = (np.arange(256) + 0.5) / 256
    pa, pb = np.quantile(a @ d, q, axis=0), np.quantile(b @ d, q, axis=0)
    return float(np.abs(pa - pb).mean())


def texture_distance(img: np.ndarray, photo: np.ndarray, img_mask: np.ndarray, photo_mask: np.ndarray,
                     seed: int = 0, limit: int = 4096) -> float:
    """Sliced Wasserstein between 5x5 patches of each Laplacian level (3x3 on the residual), x100,
    averaged over the levels. The same seed draws the same patches and directions for every image
    compared with one photo."""
    total, levels = 0.0, 0
    bands_a, bands_b = pyramid(img), pyramid(photo)
    for i, (a, b) in enumerate(zip(bands_a, bands_b)):
        scale = img.shape[1] // a.shape[1]
        ma, mb = img_mask[::scale, ::scale], photo_mask[::scale, ::scale]
        k = 3 if i == len(bands_a) - 1 else 5  # the low-pass residual is small: colour, not texture
        pa = patches(a, ma, k, stream_of(seed, i, 0), limit)
        pb = patches(b, mb, k, stream_of(seed, i, 1), limit)
        if len(pa) < 16 or len(pb) < 16:
            continue
        total += sliced_wasserstein(pa, pb, stream_of(seed, i, 2))
        levels += 1
    return 100.0 * total / max(levels, 1)


def detail_band(plane: np.ndarray, working: int) -> np.ndarray:
    """The band of a [H, W] plane above a working resolution: the frequencies a working x working
    grid cannot hold (more than working / 2 cycles across along either axis), by FFT (the service's
    `material::upscale` measures the same band)."""
    n = plane.shape[-1]
    k = np.abs(np.fft.fftfreq(n, 1.0 / n))
    low = (k[:, None] <= working // 2) & (k[None, :] <= working // 2)
    spec = np.fft.fft2(plane)
    spec[low] = 0
    return np.fft.ifft2(spec).real


def detail(inp: np.ndarray, out: np.ndarray, working: int) -> float:
    """Mean correlation of the bands above `working` of input and output: albedo luminance, normal
    x and y, roughness (channels whose band has no spread in the input are left out). 1 = the
    input's detail is all there, in place; 0 = none of it."""
    r = []
    for a, b in ((luminance(inp[0:3]), luminance(out[0:3])), (inp[3], out[3]), (inp[4], out[4]), (inp[5], out[5])):
        ba, bb = detail_band(a, working), detail_band(b, working)
        if ba.std() < 1e-4:
            continue
        r.append(float((ba * bb).sum() / np.sqrt((ba * ba).sum() * (bb * bb).sum())) if bb.std() > 0 else 0.0)
    return float(np.mean(r)) if r else float("nan")


def bicubic_from_working(maps: np.ndarray, working: int) -> np.ndarray:
    """`maps` reduced to `working` (block means) and enlarged again by cubic splines around the
    torus: a working-resolution result enlarged, the baseline the full-resolution step is measured
    against."""
    from scipy import ndimage

    n = maps.shape[-1]
    k = n // working
    small = maps[:, :working * k, :working * k].reshape(maps.shape[0], working, k, working, k).mean(axis=(2, 4))
    up = np.stack([ndimage.zoom(c, n / working, order=3, mode="grid-wrap", grid_mode=True) for c in small])
    out = np.clip(up, -1, 1).astype(np.float32)
    norm = np.maximum(1.0, np.sqrt(out[3] ** 2 + out[4] ** 2))
    out[3:5] /= norm
    return out


def luminance(albedo: np.ndarray) -> np.ndarray:
    return np.tensordot([0.2126, 0.7152, 0.0722], (albedo + 1) / 2, axes=1)


def structure(inp: np.ndarray, out: np.ndarray) -> dict[str, Any]:
    """Correlation of the low-passed albedo luminance and normal x, y, input vs output; `mean` over
    the channels in which the input has a layout at this scale. A channel has none when its
    low-passed spread is no larger than what white noise of the same spread leaves after the low
    pass (about spread / (2 sqrt(pi) sigma)): the low pass then holds only the residue of the grain (the
    random blades of a grass normal map), which the transfer is meant to redraw. Such channels are
    reported, and listed under `no_layout`, but not averaged."""
    sigma = inp.shape[-1] / 64  # the layout (a brick and its joints), not the grain inside
    low = lambda a: filters.gaussian(a, sigma=sigma, mode="wrap")  # noqa: E731
    delta = np.zeros(inp.shape[-2:])
    delta[0, 0] = 1.0
    noise_gain = float(np.sqrt((low(delta) ** 2).sum()))  # the low pass's gain on white noise
    r: dict[str, Any] = {}
    no_layout: list[str] = []
    for name, a, b in (("albedo", luminance(inp[0:3]), luminance(out[0:3])), ("normal_x", inp[3], out[3]),
                       ("normal_y", inp[4], out[4])):
        la, lb = low(a), low(b)
        if la.std() < 1e-3:
            continue
        r[name] = float(np.corrcoef(la.ravel(), lb.ravel())[0, 1]) if lb.std() > 1e-6 else 0.0
        if la.std() <= a.std() * noise_gain:
            no_layout.append(name)
    kept = [v for k, v in r.items() if k not in no_layout]
    r["mean"] = float(np.mean(kept)) if kept else float("nan")
    r["no_layout"] = no_layout
    return r


# A step profile repeats m times across the map when its autocorrelation at the lag n / m is at
# least this (a grid of tiles, courses of bricks); a map that tiles repeats a whole number of times.
PERIODIC_AUTOCORRELATION = 0.7
MIN_PERIOD_PX = 8
MIN_REPEATS = 5  # four peers at least, for a spread worth dividing by


def boundary_steps(plane_stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean absolute difference across each column boundary x | x+1 and each row boundary; the
    last of each is the wrap-around one."""
    cols = np.abs(np.roll(plane_stack, -1, axis=-1) - plane_stack).mean(axis=(0, 1))
    rows = np.abs(np.roll(plane_stack, -1, axis=-2) - plane_stack).mean(axis=(0, 2))
    return cols, rows


def local_max(steps: np.ndarray) -> np.ndarray:
    """Each step the largest of itself and its two neighbours (circularly): a line that falls
    between pixels in one repeat and on a pixel in the next counts alike."""
    return np.maximum.reduce([np.roll(steps, 1), steps, np.roll(steps, -1)])


def repeats(local: np.ndarray) -> int | None:
    """How many times a step profile repeats across the map, from its `local_max` profile: the m
    whose lag n / m has the highest autocorrelation (computed from the power spectrum, so the lag
    may be fractional), then the largest multiple of it that scores nearly as high (a period's
    multiples score alike); None when no lag reaches `PERIODIC_AUTOCORRELATION`."""
    n = len(local)
    candidates = range(MIN_REPEATS, n // MIN_PERIOD_PX + 1)
    power = np.abs(np.fft.rfft(local - local.mean())) ** 2
    k = np.arange(len(power))
    power[1:(n + 1) // 2] *= 2  # one-sided spectrum: every bin but DC and Nyquist stands for two
    power[0] = 0
    if not candidates or power.sum() <= 0:
        return None
    ac = {m: float((power * np.cos(2 * np.pi * k / m)).sum() / power.sum()) for m in candidates}
    best = max(ac, key=ac.get)
    if ac[best] < PERIODIC_AUTOCORRELATION:
        return None
    return max(m for m in ac if m % best == 0 and ac[m] >= 0.9 * ac[best])


def axis_seam_z(steps: np.ndarray) -> float:
    """z-score of the wrap-around step (the last) among the interior steps. Where the profile
    repeats m times (`repeats`), of the wrap's `local_max` among those at the wrap's place in each
    repeat instead: in a grid the wrap is then judged against the grid's other lines or the tiles'
    insides, whichever it falls on."""
    n = len(steps)
    local = local_max(steps)
    m = repeats(local)
    if m is None:
        inner, seam = steps[:-1], steps[-1]
    else:
        inner = local[[int(np.floor(n - 0.5 - j * n / m)) % n for j in range(1, m)]]
        seam = local[-1]
    return float((seam - inner.mean()) / (inner.std(ddof=1) + 1e-9 * (1 + inner.mean())))


def seam_z(plane_stack: np.ndarray) -> float:
    """How unusual the wrap-around boundary is (`axis_seam_z`), per axis, the larger (the service's
    `seam_z`): |z| < 3 is an ordinary boundary."""
    return max(axis_seam_z(d) for d in boundary_steps(plane_stack))


def seam_excess(plane_stack: np.ndarray) -> float:
    """The wrap-around step over the largest interior step, per axis, the larger (the service's
    `seam_excess`): above 1 the seam is a jump like none inside the map; at most 1 it is no stronger
    than the map's own lines."""
    return float(max((d[-1] + 1e-9) / (d[:-1].max() + 1e-9) for d in boundary_steps(plane_stack)))


MAP_SLICES = (slice(0, 3), slice(3, 5), slice(5, 6))  # albedo, normal, roughness


def maps_seam_z(maps: np.ndarray) -> float:
    """The largest seam z of the albedo, normal and roughness maps."""
    return max(seam_z(maps[s]) for s in MAP_SLICES)


def maps_seam_excess(maps: np.ndarray) -> float:
    """The largest seam excess of the albedo, normal and roughness maps."""
    return max(seam_excess(maps[s]) for s in MAP_SLICES)


def falloff(rgb: np.ndarray) -> float:
    """Centre-to-corner brightness ratio of a radial fit, log luminance ~ a + b r^2, of an sRGB
    image [3, H, W] in [0, 1]: about 1 for an evenly lit albedo, well above 1 for a flash photo
    (bright centre, dark corners) or for maps that have its lighting painted in."""
    h, w = rgb.shape[1:]
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = (((xx + 0.5) / w - 0.5) ** 2 + ((yy + 0.5) / h - 0.5) ** 2).ravel()
    lum = np.tensordot([0.2126, 0.7152, 0.0722], np.clip(rgb, 0, 1) ** 2.2, axes=1).ravel()
    a = np.stack([np.ones_like(r2), r2], 1)
    b = np.linalg.lstsq(a, np.log(lum + 1e-4), rcond=None)[0][1]
    return float(np.exp(-b * 0.5))


def colour_match(maps: np.ndarray, photos: list[np.ndarray], regions: list[Region]) -> np.ndarray:
    """The baseline: each rule's material region with its albedo's CIELab mean and standard
    deviation moved to those of its photo region."""
    out = maps.copy()
    lab = color.rgb2lab(np.moveaxis((maps[0:3] + 1) / 2, 0, -1))
    for reg in regions:
        tgt = color.rgb2lab(np.moveaxis(photos[reg.target], 0, -1))[reg.photo]
        src = lab[reg.material]
        if len(src) == 0 or len(tgt) == 0:
            continue
        gain = np.where(src.std(0) > 1e-3, tgt.std(0) / np.maximum(src.std(0), 1e-3), 1.0)
        moved = (src - src.mean(0)) * gain + tgt.mean(0)
        rgb = np.clip(color.lab2rgb(moved[None]), 0, 1)[0]
        for c in range(3):
            out[c][reg.material] = rgb[:, c] * 2 - 1
    return out


# -- one case -------------------------------------------------------------------------------
@dataclass
class Variant:
    name: str
    spec: dict
    bundle: Path


def run_case(binary: Path, case: Path, variant: Variant, out: Path, log=print) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    spec_file = out / "spec.json"
    spec_file.write_text(json.dumps(variant.spec))
    t0 = time.perf_counter()
    cmd = [str(binary), "run", "--bundle", str(variant.bundle), "--material", str(case), "--spec", str(spec_file),
           "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    log(f"[quality] {case.name}/{variant.name}: ran in {time.perf_counter() - t0:.0f} s")
    return json.loads((out / "report.json").read_text())


def score_case(case: Path, out: Path, light: str = "point",
               working: int | None = None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Scores of the output in `out` (and of the input and the colour-match baseline) against the
    case's photos, at the output's resolution (texture at the photos' own when they are smaller:
    a photo shows nothing finer); and the images the sheet shows. With a `working` resolution
    below the output's, also the full-resolution measures (`detail` and the bicubic baseline)."""
    res = Image.open(find(out, "albedo")).size[0]
    output = load_maps(out, res)
    inp = load_maps(case, res)
    tex_res = min([res] + [min(Image.open(p).size) for p in targets_of(case)])
    photos = [load_photo(p, res) for p in targets_of(case)]
    tex_photos = [load_photo(p, tex_res) for p in targets_of(case)]
    regions, tex_regions = regions_of(case, res), regions_of(case, tex_res)
    matched = colour_match(inp, photos, regions)
    images = {"input": render_maps(inp, light), "colour match": render_maps(matched, light),
              "output": render_maps(output, light)}

    def texture(img: np.ndarray) -> float:
        img = img if tex_res == res else np.moveaxis(resize(np.moveaxis(img, 0, -1), tex_res), -1, 0)
        d = [texture_distance(img, tex_photos[r.target], r.material, r.photo, seed=i)
             for i, r in enumerate(tex_regions)]
        return float(np.mean(d))

    scores = {"resolution": res, "texture_resolution": tex_res, "rules": len(regions),
              "texture": {k: texture(v) for k, v in images.items()},
              "structure": structure(inp, output), "structure_colour_match": structure(inp, matched),
              "seam_z": {"output": maps_seam_z(output), "input": maps_seam_z(inp)},
              "seam_excess": {"output": maps_seam_excess(output), "input": maps_seam_excess(inp)},
              "falloff": {"photo": falloff(photos[0]), "input_albedo": falloff((inp[0:3] + 1) / 2),
                          "output_albedo": falloff((output[0:3] + 1) / 2)}}
    if working is not None and working < res:
        plain = bicubic_from_working(output, working)
        scores["full_resolution"] = {
            "working_resolution": working,
            "detail": detail(inp, output, working), "detail_bicubic": detail(inp, plain, working),
            "texture_bicubic": texture(render_maps(plain, light)),
            "seam_z_bicubic": maps_seam_z(plain)}
        # Centred on the corner where the map wraps around: a seam would cross the crop.
        crop = lambda a: np.roll(a, (CROP // 2, CROP // 2), axis=(-2, -1))[:, :CROP, :CROP]  # noqa: E731
        images["crops"] = [("input 1:1", crop(images["input"])), ("bicubic 1:1", crop(render_maps(plain, light))),
                           ("output 1:1", crop(images["output"])), ("input albedo 1:1", crop((inp[0:3] + 1) / 2)),
                           ("output albedo 1:1", crop((output[0:3] + 1) / 2))]
    images["photo"] = photos[0]
    images["maps"] = output
    return scores, images


def to_pil(img: np.ndarray) -> Image.Image:
    return Image.fromarray((np.clip(np.moveaxis(img, 0, -1), 0, 1) * 255).round().astype(np.uint8))


CROP = 256  # side of the 1:1 crops of a full-resolution sheet
MAX_CELL = 512


def sheet(images: dict[str, Any], path: Path, title: str) -> None:
    """Row 1: photo | input | colour match | output | output tiled 2x2. Row 2: the output maps.
    With full-resolution measures, row 3: 1:1 crops across the wrap-around corner of the input, the
    bicubic baseline and the output renderings and of the input and output albedo. Cells are at
    most 512 px."""
    maps = images["maps"]
    res = maps.shape[-1]
    tiled = np.tile(images["output"], (1, 2, 2))[:, ::2, ::2] if res >= 128 else np.tile(images["output"], (1, 2, 2))
    row1 = [("photo", images["photo"]), ("input", images["input"]), ("colour match", images["colour match"]),
            ("output", images["output"]), ("output 2x2", tiled)]
    normal = np.concatenate([(maps[3:5] + 1) / 2, np.ones_like(maps[:1])], 0)
    row2 = [("albedo", (maps[0:3] + 1) / 2), ("normal", normal), ("roughness", np.repeat((maps[5:6] + 1) / 2, 3, 0)),
            ("specular", (maps[6:9] + 1) / 2)]
    rows = [row1, row2] + ([images["crops"]] if "crops" in images else [])
    cell, pad = min(max(res, 192), MAX_CELL), 16
    out = Image.new("RGB", (cell * 5, len(rows) * (cell + pad) + pad), "white")
    draw = ImageDraw.Draw(out)
    draw.text((2, 2), title, fill="black")
    for row, items in enumerate(rows):
        y = pad + row * (cell + pad)
        for i, (label, img) in enumerate(items):
            draw.text((i * cell + 2, y), label, fill="black")
            pil = to_pil(img)
            # 1:1 crops keep their pixels: no resampling, padded to the cell.
            out.paste(pil if row == 2 else pil.resize((cell, cell), Image.LANCZOS), (i * cell, y + pad - 2))
    out.save(path)


# -- report ---------------------------------------------------------------------------------
def markdown(results: dict[str, Any]) -> str:
    lines = ["| case | variant | px (working) | texture: input | colour match | output | bicubic | structure "
             "| detail: output / bicubic | seam z (input -> output) | seam excess (input -> output) | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for case, variants in results["cases"].items():
        for name, r in variants.items():
            t, excess, nan = r["texture"], r.get("seam_excess", {}), float("nan")
            full = r.get("full_resolution", {})
            res = f"{r['resolution']} ({full['working_resolution']})" if full else f"{r['resolution']}"
            bicubic = f"{full['texture_bicubic']:.2f}" if full else "-"
            kept = f"{full['detail']:.2f} / {full['detail_bicubic']:.2f}" if full else "-"
            lines.append(f"| {case} | {name} | {res} | {t['input']:.2f} | {t['colour match']:.2f} | "
                         f"**{t['output']:.2f}** | {bicubic} | {r['structure']['mean']:.2f} | {kept} | "
                         f"{r['seam_z']['input']:.1f} -> {r['seam_z']['output']:.1f} | "
                         f"{excess.get('input', nan):.2f} -> {excess.get('output', nan):.2f} | "
                         f"{r.get('wall_seconds', nan):.0f} |")
    return "\n".join(lines) + "\n"


def parse_variant(text: str, bundle: Path) -> Variant:
    """NAME=SPEC[@BUNDLE]: SPEC is a JSON file or inline JSON."""
    name, _, rest = text.partition("=")
    spec_text, _, b = rest.partition("@")
    is_file = bool(spec_text) and Path(spec_text).is_file()
    spec = json.loads(Path(spec_text).read_text() if is_file else spec_text or "{}")
    return Variant(name, spec, Path(b) if b else bundle)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mattransfer.evaluation.quality", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", required=True, help="case folders (research layout)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--bundle", default=str(MODELS / "bundles" / "default"))
    ap.add_argument("--binary", default=str(REPO / "target" / "release" / "material-transfer"))
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME=SPEC[@BUNDLE], SPEC a JSON file or inline JSON (default: one variant, the defaults)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-run", action="store_true", help="score the outputs already in --out")
    a = ap.parse_args(argv)
    variants = [parse_variant(v, Path(a.bundle)) for v in a.variant] or [Variant("default", {}, Path(a.bundle))]
    out = Path(a.out)
    results: dict[str, Any] = {"cases": {}}
    if (out / "quality.json").exists():
        results = json.loads((out / "quality.json").read_text())
    for case in map(Path, a.cases):
        if not case.is_dir():
            print(f"[quality] {case}: not a folder, skipped", file=sys.stderr)
            continue
        for v in variants:
            vout = out / case.name / v.name
            spec = {"seed": a.seed, **v.spec}
            if a.no_run:  # the report the run left, for its timings and losses
                report = json.loads((vout / "report.json").read_text()) if (vout / "report.json").exists() else None
            else:
                report = run_case(Path(a.binary), case, Variant(v.name, spec, v.bundle), vout)
            working = report.get("working_resolution") if report else None
            scores, images = score_case(case, vout, working=working)
            if report is not None:
                scores["wall_seconds"] = report.get("wall_seconds")
                scores["stages"] = {k: s.get("last_losses") for k, s in report.get("stages", {}).items()}
            scores["spec"] = spec
            results["cases"].setdefault(case.name, {})[v.name] = scores
            sheet(images, out / f"{case.name}_{v.name}.png", f"{case.name} / {v.name}")
            print(f"[quality] {case.name}/{v.name}: texture input {scores['texture']['input']:.2f}, colour match "
                  f"{scores['texture']['colour match']:.2f}, output {scores['texture']['output']:.2f}; structure "
                  f"{scores['structure']['mean']:.2f}; seam z {scores['seam_z']['output']:.2f}", flush=True)
            (out / "quality.json").write_text(json.dumps(results, indent=2))
            (out / "quality.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
