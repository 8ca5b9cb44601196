"""Quality report of a trained material prior, with no pretrained network involved.

    python -m mattransfer.evaluation.report --run runs/cpu64  # every snapshot of the run
    python -m mattransfer.evaluation.report --run runs/cpu64 --checkpoint checkpoints/cpu64.pt

Measures, for generated maps against procedural maps (the training distribution):
  * sliced Wasserstein distance (SWD) of 7x7 patches of a Laplacian pyramid (Karras et al. 2018,
    ProGAN), per level and averaged, over all 9 channels and per map group, for the trained EMA
    generator, for the random-init generator (the run's 0-image snapshot) and, as the floor,
    between two independent procedural sets;
  * the same SWD over the run's saved snapshots (images seen on the x axis);
  * tileability of generated samples: wrap-around vs interior neighbour differences;
  * for a conditional prior, per family: the SWD to every family, the layout's power spectrum
    (`log_spectra`) and the samples' diversity (`pair_distance`) against the family's data.
Writes report.json, report.md, swd_curve.png and the sample sheets to --out (default <run>/report).

Projection and transfer quality on ../shared/samples (map/render L1 after projection, gan vs
pixel transfer) is `python -m mattransfer.evaluation.prior_quality`.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageDraw

from ..bundle.generator import Generator
from ..training.align import align_to
from ..training.procedural import DATASET_VERSION, ProceduralStream
from ..training.train import load_generator

MODELS = Path(__file__).resolve().parents[2]
GROUPS = {"all": slice(0, 9), "albedo": slice(0, 3), "normal": slice(3, 5), "roughness": slice(5, 6),
          "specular": slice(6, 9)}


# ---------------------------------------------------------------------------------------------
# Laplacian-pyramid sliced Wasserstein distance


def _gauss_kernel(channels: int) -> torch.Tensor:
    k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
    k2 = k[:, None] * k[None, :]
    return k2.expand(channels, 1, 5, 5).contiguous()


def _blur_wrap(x: torch.Tensor) -> torch.Tensor:
    return F.conv2d(F.pad(x, (2, 2, 2, 2), mode="circular"), _gauss_kernel(x.shape[1]).to(x.dtype), groups=x.shape[1])


def laplacian_pyramid(x: torch.Tensor, min_res: int = 16) -> list[torch.Tensor]:
    """Levels (finest first) of a Laplacian pyramid with wrap-around borders (the maps tile);
    the last level is the low-pass residual at min_res."""
    levels = []
    while x.shape[-1] > min_res:
        down = _blur_wrap(x)[..., ::2, ::2]
        up = torch.zeros_like(x)
        up[..., ::2, ::2] = down * 4
        levels.append(x - _blur_wrap(up))
        x = down
    levels.append(x)
    return levels


def patch_descriptors(level: torch.Tensor, per_image: int, gen: torch.Generator, size: int = 7
                      ) -> torch.Tensor:
    """Random size x size patches (wrap-around) of [N, C, H, W] -> [N * per_image, C * size^2]."""
    n, c, h, w = level.shape
    oy = torch.randint(0, h, (n, per_image), generator=gen)
    ox = torch.randint(0, w, (n, per_image), generator=gen)
    ar = torch.arange(size)
    iy = (oy[..., None] + ar) % h  # [n, p, s]
    ix = (ox[..., None] + ar) % w
    bi = torch.arange(n)[:, None, None, None]
    x = level.permute(0, 2, 3, 1)  # n h w c
    patches = x[bi, iy[:, :, :, None], ix[:, :, None, :]]  # n p s s c
    return patches.reshape(n * per_image, -1)


def sliced_wasserstein(a: torch.Tensor, b: torch.Tensor, gen: torch.Generator, dirs: int = 128,
                       repeats: int = 4) -> float:
    """Mean over random unit directions of the W1 distance between the 1-D projections."""
    n = min(a.shape[0], b.shape[0])
    a, b = a[:n], b[:n]
    dists = []
    for _ in range(repeats):
        d = torch.randn(a.shape[1], dirs, generator=gen, dtype=a.dtype)
        d = d / d.norm(dim=0, keepdim=True)
        pa = torch.sort(a @ d, dim=0).values
        pb = torch.sort(b @ d, dim=0).values
        dists.append((pa - pb).abs().mean().item())
    return float(np.mean(dists))


def descriptor_stats(x: torch.Tensor, seed: int = 1, per_image: int = 64) -> dict[str, list[tuple]]:
    """Per map group and pyramid level, the per-channel mean and std of x's patch descriptors:
    the normalisation `swd_report(norm=...)` takes, computed once for many comparisons."""
    out: dict[str, list[tuple]] = {}
    for name, sl in GROUPS.items():
        gen = torch.Generator().manual_seed(seed)
        out[name] = []
        for lv in laplacian_pyramid(x[:, sl].double()):
            d = patch_descriptors(lv, per_image, gen).view(x.shape[0], -1, lv.shape[1])
            out[name].append((d.mean(dim=(0, 1)), d.std(dim=(0, 1)) + 1e-8))
    return out


def swd_report(fake: torch.Tensor, real: torch.Tensor, seed: int = 0, per_image: int = 64,
               norm: dict[str, list[tuple]] | None = None) -> dict[str, Any]:
    """SWD x 1e3 per pyramid level and averaged, for all channels and per map group.

    Descriptors of both sets are normalised per channel with the statistics of the *real* set
    (so a shift of the mean colour counts, unlike ProGAN's per-set normalisation), or of `norm`
    (`descriptor_stats`) when given: a set of one family has near-constant channels (a dielectric's specular) whose
    own statistics would blow any difference up."""
    out: dict[str, Any] = {}
    for name, sl in GROUPS.items():
        gen = torch.Generator().manual_seed(seed)
        lf = laplacian_pyramid(fake[:, sl].double())
        lr = laplacian_pyramid(real[:, sl].double())
        per_level = []
        for i, (a, b) in enumerate(zip(lf, lr)):
            da = patch_descriptors(a, per_image, gen)
            db = patch_descriptors(b, per_image, gen)
            c = a.shape[1]
            db_ = db.view(db.shape[0], -1, c)
            mu, sd = norm[name][i] if norm is not None else (db_.mean(dim=(0, 1)), db_.std(dim=(0, 1)) + 1e-8)
            da = ((da.view(da.shape[0], -1, c) - mu) / sd).reshape(da.shape[0], -1)
            db = ((db_ - mu) / sd).reshape(db.shape[0], -1)
            per_level.append(1e3 * sliced_wasserstein(da, db, gen))
        out[name] = {"levels": per_level, "mean": float(np.mean(per_level))}
    return out


# ---------------------------------------------------------------------------------------------
# layout: power spectra and pair diversity

SPECTRUM_EPS = 1e-5  # power floor of the log spectra (maps in [-1, 1], orthonormal FFT)
PAIR_GROUPS = ((0, 3), (3, 5), (5, 9))  # albedo, normal, roughness + specular
PAIR_GROUP_NAMES = ("albedo", "normal", "rough_spec")


def log_spectra(maps: torch.Tensor) -> torch.Tensor:
    """Log power spectra [B, 4, H, W] of maps [B, 9, H, W]: albedo luminance, the normal (the
    powers of x and y summed, so that a quarter turn, which swaps them, keeps it), roughness and
    specular luminance; means removed. Symmetrised over the quarter turns and mirrors (the data's
    augmentations) and smoothed over 3x3 bins, which cuts the variance of one sample's spectrum.
    The maps tile, so the FFT needs no window. A grid of stripes (a sum of an x- and a y-pattern)
    has its power on the frequency axes; a running bond, a weave or veins (products, diagonals)
    off them."""
    x = maps.float()
    x = x - x.mean((2, 3), keepdim=True)
    power = torch.fft.fft2(x, norm="ortho").abs().pow(2)
    p = torch.stack([power[:, 0:3].mean(1), power[:, 3:5].sum(1), power[:, 5], power[:, 6:9].mean(1)], 1)
    mirrored = torch.roll(torch.flip(p, (3,)), 1, 3)  # k_x -> -k_x on the FFT grid
    p = (p + p.transpose(2, 3) + mirrored + mirrored.transpose(2, 3)) / 4
    p = F.avg_pool2d(F.pad(p, (1, 1, 1, 1), mode="circular"), 3, stride=1)
    return torch.log(p + SPECTRUM_EPS)


def pair_distance(a: torch.Tensor, b: torch.Tensor, pool: int = 2) -> torch.Tensor:
    """[P, 3]: per pair and map group, the L1 between a and b aligned to it (`align_to`: the 8
    quarter turns and mirrors and every circular shift), after `pool` x `pool` average pooling
    (layouts, not grain). Symmetric: the mean of a against aligned b and b against aligned a."""
    a, b = a.float(), b.float()
    ab = (a - align_to(b.detach(), a.detach())).abs()
    ba = (b - align_to(a.detach(), b.detach())).abs()
    d = 0.5 * (F.avg_pool2d(ab, pool) + F.avg_pool2d(ba, pool)) if pool > 1 else 0.5 * (ab + ba)
    return torch.stack([d[:, lo:hi].mean((1, 2, 3)) for lo, hi in PAIR_GROUPS], 1)


# ---------------------------------------------------------------------------------------------
# tileability


def seam_stats(maps: torch.Tensor) -> dict[str, float]:
    """Wrap-around vs interior neighbour differences of [N, 9, R, R] maps.

    ratio: mean |difference| across the wrap-around pairs / mean across interior pairs (about 1
    for a seamless tile, >> 1 with a seam); z: the wrap pairs' z-score among all pairs, per image
    and axis (max reported)."""
    x = maps.double()
    ratios, zs = [], []
    for dim in (2, 3):
        d = (torch.roll(x, -1, dims=dim) - x).abs()
        per = d.mean(dim=(1, 5 - dim))  # [N, pairs]
        interior, seam = per[:, :-1], per[:, -1]
        ratios.append((seam / interior.mean(dim=1)).mean().item())
        zs.append(((seam - interior.mean(1)) / (interior.std(1) + 1e-9)).max().item())
    return {"seam_ratio": float(np.mean(ratios)), "max_seam_z": float(np.max(zs))}


# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def generate(g: Generator, n: int, seed: int, batch: int = 32, cls: int | None = None) -> torch.Tensor:
    """n maps; a conditional prior draws its families in turn, or only family index `cls`."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for i in range(0, n, batch):
        b = min(batch, n - i)
        z = torch.randn(b, g.style_dim, generator=gen)
        noises = [torch.randn(b, *s[1:], generator=gen) for s in g.noise_shapes]
        k = g.cfg.n_classes  # a conditional prior: the families in turn, uniform like the data
        c = None if not k else (torch.full((b,), cls) if cls is not None else (i + torch.arange(b)) % k)
        w = g.mapping(z, c)
        out.append(g.synthesize(w[:, None].expand(-1, g.n_latent, -1), noises).float())
    return torch.cat(out)


def procedural(n: int, res: int, seed: int, families=None) -> torch.Tensor:
    return torch.from_numpy(ProceduralStream(seed, res, families).next(n))


def family_report(g: Generator, n: int, seed: int = 20_000) -> dict[str, Any]:
    """For a conditional prior: SWD of each class's samples against every family's procedural
    maps (n per set), normalised with the statistics of all families. A class that learned its
    family is nearest to it; the floor is the SWD between two procedural sets of the same family."""
    fams, res = g.cfg.classes, g.cfg.resolution
    reals = [procedural(n, res, seed + k, [f]) for k, f in enumerate(fams)]
    mixed = descriptor_stats(torch.cat(reals))  # once, not per comparison
    out: dict[str, Any] = {"n": n, "families": {}}
    for k, fam in enumerate(fams):
        fake = generate(g, n, seed=k, cls=k)
        to = [swd_report(fake, r, norm=mixed)["all"]["mean"] for r in reals]
        real2 = procedural(n, res, seed + 1000 + k, [fam])
        floor = swd_report(real2, reals[k], norm=mixed)["all"]["mean"]
        nearest = fams[int(np.argmin(to))]
        # Layout: L1 between mean log power spectra (power off the axes for bonds, weaves, veins).
        spec_real = log_spectra(reals[k]).mean(0)
        spectrum = float((log_spectra(fake).mean(0) - spec_real).abs().mean())
        spectrum_floor = float((log_spectra(real2).mean(0) - spec_real).abs().mean())
        # Diversity: mean aligned pair distance of the samples over the data's (1 = as varied).
        div_real = pair_distance(reals[k][0::2], reals[k][1::2]).mean(0)
        div_fake = pair_distance(fake[0::2], fake[1::2]).mean(0)
        diversity = {g_name: float(f / r) for g_name, f, r in zip(PAIR_GROUP_NAMES, div_fake, div_real)}
        out["families"][fam] = {"swd_own": to[k], "floor": floor, "nearest": nearest,
                                "swd_to": dict(zip(fams, to)), "spectrum": spectrum,
                                "spectrum_floor": spectrum_floor, "diversity": diversity}
        print(f"[report] class {fam}: SWD to its family {to[k]:.1f} (floor {floor:.1f}), nearest {nearest}; "
              f"spectrum L1 {spectrum:.3f} (floor {spectrum_floor:.3f}); diversity "
              + ", ".join(f"{g_name} {v:.2f}" for g_name, v in diversity.items()))
    out["own_is_nearest"] = sum(v["nearest"] == f for f, v in out["families"].items())
    return out


def family_sheet(g: Generator, path: Path, n_fake: int = 5, seed: int = 3) -> None:
    """One row per family: a procedural sample's render, then renders of the prior's samples of
    that class (head-on point light)."""
    from ..training.procedural.preview import material_row, sheet

    rows = []
    for k, fam in enumerate(g.cfg.classes):
        real = procedural(1, g.cfg.resolution, seed + k, [fam])[0].numpy()
        fake = generate(g, n_fake, seed=seed + k, cls=k).numpy()
        rows.append((fam, [material_row(m, tile_preview=False)[4] for m in (real, *fake)]))
    sheet(rows, str(path), header=["procedural"] + [f"prior {i + 1}" for i in range(n_fake)], label_width=56)


def _curve_png(points: list[tuple[int, float]], floor: float, path: Path) -> None:
    w, h, m = 640, 320, 50
    im = Image.new("RGB", (w, h), (255, 255, 255))
    dr = ImageDraw.Draw(im)
    if not points:
        im.save(path)
        return
    xs = [p[0] for p in points]
    ys = [p[1] for p in points] + [floor]
    x0, x1 = min(xs), max(max(xs), 1)
    y1 = max(ys) * 1.05
    sx = lambda x: m + (x - x0) / max(x1 - x0, 1) * (w - 2 * m)  # noqa: E731
    sy = lambda y: h - m - y / y1 * (h - 2 * m)  # noqa: E731
    dr.line([(m, h - m), (w - m, h - m)], fill=(0, 0, 0))
    dr.line([(m, m), (m, h - m)], fill=(0, 0, 0))
    dr.line([(m, sy(floor)), (w - m, sy(floor))], fill=(0, 150, 0))
    dr.text((w - m - 150, sy(floor) - 12), "procedural vs procedural", fill=(0, 150, 0))
    dr.line([(sx(x), sy(y)) for x, y in points], fill=(200, 0, 0), width=2)
    for x, y in points:
        dr.ellipse([sx(x) - 3, sy(y) - 3, sx(x) + 3, sy(y) + 3], fill=(200, 0, 0))
    dr.text((m, 10), "SWD x1e3 (Laplacian patches, all maps) vs images seen", fill=(0, 0, 0))
    dr.text((m - 40, m - 5), f"{y1:.0f}", fill=(0, 0, 0))
    dr.text((m - 10, h - m + 5), f"{x0}", fill=(0, 0, 0))
    dr.text((w - m - 40, h - m + 5), f"{x1}", fill=(0, 0, 0))
    im.save(path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mattransfer.evaluation.report")
    ap.add_argument("--run", help="run directory with snapshots/ (default runs/cpu64)",
                    default=str(MODELS / "runs" / "cpu64"))
    ap.add_argument("--checkpoint", help="trained generator (default: the run's checkpoint.pt, else its "
                    "newest snapshot)")
    ap.add_argument("--random-init", help="random-init generator (default: the run's 0-image snapshot)")
    ap.add_argument("--n", type=int, default=256, help="maps per set")
    ap.add_argument("--curve-n", type=int, default=128, help="maps per snapshot on the curve")
    ap.add_argument("--max-curve-points", type=int, default=12)
    ap.add_argument("--out", help="output folder (default: <run>/report)")
    ap.add_argument("--family-n", type=int, default=32, help="maps per set in the per-family SWD (conditional prior)")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    out = Path(a.out) if a.out else Path(a.run) / "report"
    out.mkdir(parents=True, exist_ok=True)
    snaps = sorted(Path(a.run, "snapshots").glob("g_ema_*.pt"))
    images_of = lambda p: int(re.findall(r"(\d+)", p.stem)[-1])  # noqa: E731
    run_ckpt = Path(a.run, "checkpoint.pt")
    trained_path = Path(a.checkpoint) if a.checkpoint else (
        run_ckpt if run_ckpt.exists() else (snaps[-1] if snaps else None))
    init_path = Path(a.random_init) if a.random_init else (snaps[0] if snaps and images_of(snaps[0]) == 0 else None)
    if trained_path is None:
        raise SystemExit("no generator: pass --checkpoint or a --run with snapshots/")
    g, meta = load_generator(trained_path)
    res = g.cfg.resolution
    families = meta.get("families")
    print(f"[report] trained {trained_path} ({meta.get('images_seen')} images), {res} px, n={a.n}")

    real = procedural(a.n, res, seed=10_001, families=families)
    real2 = procedural(a.n, res, seed=10_002, families=families)
    results: dict[str, Any] = {"dataset": DATASET_VERSION, "resolution": res, "n": a.n,
                               "trained": {"path": str(trained_path), "training": meta}}
    fake = generate(g, a.n, seed=1)
    results["trained"]["swd"] = swd_report(fake, real)
    results["trained"]["tiling"] = seam_stats(fake)
    results["floor"] = {"swd": swd_report(real2, real), "tiling": seam_stats(real2)}
    if init_path is not None:
        g0, meta0 = load_generator(init_path)
        fake0 = generate(g0, a.n, seed=1)
        results["random_init"] = {"path": str(init_path), "swd": swd_report(fake0, real),
                                  "tiling": seam_stats(fake0)}
    else:
        g0 = Generator(g.cfg.untrained()).eval()
        fake0 = generate(g0, a.n, seed=1)
        results["random_init"] = {"path": "fresh Generator(config), torch default seed",
                                  "swd": swd_report(fake0, real), "tiling": seam_stats(fake0)}

    if g.cfg.n_classes:
        results["per_family"] = family_report(g, a.family_n)
        family_sheet(g, out / "samples_by_family.png")

    # Curve over the run's snapshots (evenly thinned).
    curve = []
    if snaps:
        pick = snaps if len(snaps) <= a.max_curve_points else [
            snaps[int(round(i))] for i in np.linspace(0, len(snaps) - 1, a.max_curve_points)]
        real_c = real[: a.curve_n]
        for p in pick:
            gs, _ = load_generator(p)
            s = swd_report(generate(gs, a.curve_n, seed=1), real_c)
            curve.append({"images": images_of(p), "swd_all": s["all"]["mean"],
                          **{f"swd_{k}": v["mean"] for k, v in s.items() if k != "all"}})
            print(f"[report] snapshot {p.name}: SWD {s['all']['mean']:.1f}")
        floor_c = swd_report(real2[: a.curve_n], real_c)["all"]["mean"]
        _curve_png([(c["images"], c["swd_all"]) for c in curve], floor_c, out / "swd_curve.png")
        results["curve"] = {"n": a.curve_n, "floor": floor_c, "points": curve}

    # Sheets: trained, random init, procedural.
    from ..training.procedural.preview import COLUMNS, material_row, sheet
    for name, maps in (("trained", fake), ("random_init", fake0), ("procedural", real)):
        rows = [(str(i), material_row(m)) for i, m in enumerate(maps[:8].numpy())]
        sheet(rows, str(out / f"samples_{name}.png"), header=COLUMNS, label_width=30)
    (out / "report.json").write_text(json.dumps(results, indent=2))
    (out / "report.md").write_text(markdown(results))
    print((out / "report.md").read_text())


def markdown(r: dict[str, Any]) -> str:
    t = r["trained"]
    meta = t.get("training", {})
    lines = [
        "# Material prior: quality report",
        "",
        f"Generated by `python -m mattransfer.evaluation.report`. Dataset {r['dataset']}, {r['resolution']} px, "
        f"{r['n']} maps per set. Trained generator: `{Path(t['path']).name}`, "
        f"{meta.get('images_seen', '?')} images, {meta.get('steps', '?')} steps, {meta.get('date', '?')}.",
        "",
        "## Sliced Wasserstein distance to procedural maps (x1e3, lower is better)",
        "",
        "Laplacian pyramid with wrap-around borders, 7x7 patches, 64 per map and level, descriptors",
        "normalised with the procedural set's channel statistics, 4 x 128 random directions.",
        "",
        "| generator | all maps | albedo | normal | roughness | specular | levels (all maps, fine to coarse) |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, key in (("trained (EMA)", "trained"), ("random init", "random_init"),
                       ("procedural vs procedural (floor)", "floor")):
        s = r[key]["swd"]
        lv = ", ".join(f"{x:.0f}" for x in s["all"]["levels"])
        lines.append(f"| {label} | {s['all']['mean']:.1f} | {s['albedo']['mean']:.1f} | "
                     f"{s['normal']['mean']:.1f} | {s['roughness']['mean']:.1f} | "
                     f"{s['specular']['mean']:.1f} | {lv} |")
    lines += ["", "## Tileability of samples", "",
              "seam ratio: mean |difference| of the wrap-around neighbour pairs over that of interior pairs",
              "(1 = seamless); max z: the largest z-score of a wrap pair among all pairs of an image.", "",
              "| generator | seam ratio | max z |", "|---|---|---|"]
    for label, key in (("trained (EMA)", "trained"), ("random init", "random_init"), ("procedural", "floor")):
        tl = r[key]["tiling"]
        lines.append(f"| {label} | {tl['seam_ratio']:.3f} | {tl['max_seam_z']:.2f} |")
    if r.get("curve"):
        lines += ["", "## Over training (EMA snapshots)", "",
                  f"{r['curve']['n']} maps per point; floor {r['curve']['floor']:.1f}. Plot: `swd_curve.png`.", "",
                  "| images seen | SWD all | albedo | normal | roughness | specular |", "|---|---|---|---|---|---|"]
        for c in r["curve"]["points"]:
            lines.append(f"| {c['images']} | {c['swd_all']:.1f} | {c['swd_albedo']:.1f} | {c['swd_normal']:.1f} | "
                         f"{c['swd_roughness']:.1f} | {c['swd_specular']:.1f} |")
    if r.get("per_family"):
        pf = r["per_family"]
        lines += ["", "## Per family (conditional prior)", "",
                  f"SWD (all maps, x1e3) of {pf['n']} samples of each class against {pf['n']} procedural maps of each",
                  "family, descriptors normalised with the statistics of all families' maps together; a class",
                  "that learned its family is nearest to it. Floor: two procedural sets of the family.",
                  f"Own family nearest for **{pf['own_is_nearest']} of {len(pf['families'])}** classes. "
                  "Sheet: `samples_by_family.png`.",
                  "Spectrum: L1 between the mean log power spectra (albedo, normal, roughness, specular;",
                  "`report.log_spectra`) of the class's samples and of its family's maps: the layout",
                  "(power off the frequency axes for bonds, weaves and veins, on them for grids of stripes).",
                  "Diversity: the samples' mean pair distance over the family's maps' (`report.pair_distance`:",
                  "L1 after the best offset and orientation, 2x2-pooled; albedo / normal / roughness + specular;",
                  "1 = as varied as the data, well below 1 = one layout recoloured).", "",
                  "| class | SWD to its family | floor | nearest family (SWD) | spectrum L1 | floor | diversity |",
                  "|---|---|---|---|---|---|---|"]
        for f, v in pf["families"].items():
            spec = (f"{v['spectrum']:.3f} | {v['spectrum_floor']:.3f}" if "spectrum" in v else "- | -")
            div = " / ".join(f"{x:.2f}" for x in v["diversity"].values()) if "diversity" in v else "-"
            lines.append(f"| {f} | {v['swd_own']:.1f} | {v['floor']:.1f} | {v['nearest']} "
                         f"({v['swd_to'][v['nearest']]:.1f}) | {spec} | {div} |")
    lines += ["", "## Not in this report", "",
              "Projection quality (map and render L1 after projection on `../shared/samples`) and transfer",
              "comparisons (`gan` vs `pixel` prior): `python -m mattransfer.evaluation.prior_quality` "
              "(models/TRAINING.md).", "",
              "Sheets: `samples_trained.png`, `samples_random_init.png`, `samples_procedural.png`.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
