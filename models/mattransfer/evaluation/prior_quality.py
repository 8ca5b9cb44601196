"""Projection and transfer quality of a material prior (the generator, not the service) on real
sample cases, in PyTorch. The service's results are judged by `mattransfer.evaluation.quality`.

    python -m mattransfer.evaluation.prior_quality --checkpoint checkpoints/cpu64.pt --samples ../../shared/samples \\
        --out runs/cpu64/report/quality [--random-init SNAPSHOT] [--proj-steps 150] [--transfer-steps 150]

For each case folder (albedo/normal/roughness[/specular] + target photo), at the generator's
resolution, with the method's losses in PyTorch (the same functions the bundle's graphs are
traced from, the VGG of the default bundle config):
  * projection of the input maps into the trained and into the random-init generator (W+ and
    noise, Adam lr 0.08, normal weight 10 -> 1): map L1 and render L1 of the result;
  * transfer towards the photo with the `gan` prior (latent of the trained generator's
    projection, Adam lr 0.02) and with the `pixel` prior (the maps themselves, lr 0.01, circular
    VGG, random wrapped origin, normal smoothness): the loss terms, and the renderings side by
    side in one image per case (input, photo, gan with trained G, gan with random-init G, pixel).
Writes quality.json, quality.md and one PNG per case to --out.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from ..bundle.generator import Generator
from ..bundle.model import SHIFT_MULTIPLE, STYLE_SLOT_WEIGHTS, Method, StyleInputs
from ..bundle.render import Light, render
from ..bundle.vgg import VGG
from .quality import find, read_image

MODELS = Path(__file__).resolve().parents[2]
MAP_WEIGHTS_END = [1.0, 1.0, 1.0, 1.0]  # albedo, normal, roughness, specular
NORMAL_WEIGHT_START = 10.0


# -- inputs ---------------------------------------------------------------------------------
def to_tensor(a: np.ndarray, res: int, channels: int) -> torch.Tensor:
    """[H, W, C] -> [1, channels, res, res], centre square crop, area resize."""
    h, w = a.shape[:2]
    s = min(h, w)
    a = a[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
    t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None]
    t = t[:, :3] if t.shape[1] >= 3 else t.expand(-1, 3, -1, -1)
    t = t[:, :channels] if channels < 3 else t
    return F.interpolate(t, size=(res, res), mode="area")


def load_case(folder: Path, res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Maps [1, 9, res, res] in [-1, 1] (defaults of REFERENCE.md for missing maps) and the
    first target photo [1, 3, res, res] in [0, 1]."""
    albedo = to_tensor(read_image(find(folder, "albedo")), res, 3)
    p = find(folder, "normal")
    normal = to_tensor(read_image(p), res, 3)[:, :2] if p else torch.full((1, 2, res, res), 0.5)
    p = find(folder, "roughness")
    rough = to_tensor(read_image(p), res, 1)[:, :1] if p else torch.full((1, 1, res, res), 0.5)
    p = find(folder, "specular")
    spec = to_tensor(read_image(p), res, 3) if p else torch.full((1, 3, res, res), 0.04)
    maps = torch.cat([albedo, normal, rough, spec], dim=1) * 2 - 1
    target = to_tensor(read_image(find(folder, "target") or find(folder, "target0")), res, 3)
    return maps.clamp(-1, 1), target


# -- the method's loops, in PyTorch ---------------------------------------------------------
def style_inputs(method: Method, target_feats: list[torch.Tensor], gen: torch.Generator) -> StyleInputs:
    """One step's directions, whole-map indices and sorted target projections per slot."""
    dirs, idx, tgt, rw = [], [], [], []
    for f in target_feats:
        c, n = f.shape[1], f.shape[2] * f.shape[3]
        d = torch.randn(c, c, generator=gen)
        d = d / d.norm(dim=0, keepdim=True)
        dirs.append(d)
        idx.append(torch.arange(n)[None])
        tgt.append(torch.sort(d.t() @ f.reshape(c, n), dim=-1).values[None])
        rw.append(torch.ones(1))
    return StyleInputs(dirs, idx, tgt, rw)


def project(method: Method, maps: torch.Tensor, light: Light, steps: int, seed: int
            ) -> tuple[torch.Tensor, list[torch.Tensor], dict[str, float]]:
    g = method.G
    gen = torch.Generator().manual_seed(seed)
    w = g.mean_latent(2000, seed=seed).unsqueeze(1).repeat(1, g.n_latent, 1).requires_grad_(True)
    noises = [torch.randn(s, generator=gen).requires_grad_(True) for s in g.noise_shapes]
    with torch.no_grad():
        targets = method.projection_features(maps, light)
    opt = torch.optim.Adam([w, *noises], lr=0.08)
    for it in range(steps):
        frac = it / max(1, steps - 1)
        nw = NORMAL_WEIGHT_START + (MAP_WEIGHTS_END[1] - NORMAL_WEIGHT_START) * frac
        mw = torch.tensor([MAP_WEIGHTS_END[0], nw, MAP_WEIGHTS_END[2], MAP_WEIGHTS_END[3]])
        t = method.projection(w, noises, maps, targets, light, mw, torch.tensor([1e-3]), torch.tensor([1.0]))
        opt.zero_grad()
        t["loss"].backward()
        opt.step()
    with torch.no_grad():
        out = g.synthesize(w, noises)
        metrics = {"map_l1": float((out - maps).abs().mean()),
                   "render_l1": float((render(out, light) - render(maps, light)).abs().mean()),
                   "loss": float(t["loss"])}
    return w.detach(), [n.detach() for n in noises], metrics


def transfer_gan(method: Method, w: torch.Tensor, noises: list[torch.Tensor], target: torch.Tensor,
                 light: Light, steps: int, seed: int) -> tuple[torch.Tensor, dict[str, float]]:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        feats = method.style_features(target)
        content = method.content_features(method.G.synthesize(w, noises))
    w = w.clone().requires_grad_(True)
    noises = [n.clone().requires_grad_(True) for n in noises]
    opt = torch.optim.Adam([w, *noises], lr=0.02)
    terms = first = None
    for _ in range(steps):
        terms = method.transfer(w, noises, light, content, style_inputs(method, feats, gen), torch.ones(1),
                                torch.ones(1), torch.tensor(STYLE_SLOT_WEIGHTS), "wasserstein")
        first = first or {k: float(terms[k].detach()) for k in ("loss", "loss_style", "loss_content")}
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    with torch.no_grad():
        out = method.G.synthesize(w, noises)
    return out, {"first": first, "last": {k: float(terms[k].detach()) for k in ("loss", "loss_style", "loss_content")}}


def transfer_pixel(method: Method, maps: torch.Tensor, target: torch.Tensor, light: Light, steps: int,
                   seed: int, smooth: float = 2.0) -> tuple[torch.Tensor, dict[str, float]]:
    gen = torch.Generator().manual_seed(seed)
    res = maps.shape[-1]
    with torch.no_grad():
        feats = method.style_features(target, method.vgg_circular)
        content = method.content_features(maps, method.vgg_circular)
    x = maps.clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=0.01)
    keys = ("loss", "loss_style", "loss_content", "loss_smoothness")
    terms = first = None
    for _ in range(steps):
        shift = torch.randint(0, res // SHIFT_MULTIPLE, (2,), generator=gen) * SHIFT_MULTIPLE
        terms = method.pixel(x, maps, light, content, style_inputs(method, feats, gen), torch.ones(1), torch.ones(1),
                             torch.tensor(STYLE_SLOT_WEIGHTS), torch.tensor([0.1]), torch.tensor([smooth]), shift,
                             "wasserstein")
        first = first or {k: float(terms[k].detach()) for k in keys}
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        with torch.no_grad():
            x.clamp_(-1, 1)
    return x.detach(), {"first": first, "last": {k: float(terms[k].detach()) for k in keys}}


# -- report ---------------------------------------------------------------------------------
def to_png(img: torch.Tensor) -> Image.Image:
    return Image.fromarray((img[0].permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8))


def side_by_side(images: list[tuple[str, torch.Tensor]], path: Path, scale: int = 2) -> None:
    from PIL import ImageDraw
    res = images[0][1].shape[-1] * scale
    sheet = Image.new("RGB", (res * len(images), res + 14), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (label, img) in enumerate(images):
        sheet.paste(to_png(img).resize((res, res), Image.NEAREST), (i * res, 14))
        draw.text((i * res + 2, 1), label, fill="black")
    sheet.save(path)


def evaluate(cases: list[Path], trained: Generator, random_init: Generator, vgg: VGG, out: Path,
             proj_steps: int, transfer_steps: int, seed: int = 0, log=print) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    res = trained.cfg.resolution
    light = Light.preset("point")
    m_trained, m_random = Method(trained, vgg), Method(random_init, vgg)
    results: dict[str, Any] = {"resolution": res, "proj_steps": proj_steps, "transfer_steps": transfer_steps,
                               "light": "point", "cases": {}}
    for case in cases:
        maps, target = load_case(case, res)
        r: dict[str, Any] = {}
        w, nz, r["projection_trained"] = project(m_trained, maps, light, proj_steps, seed)
        w0, nz0, r["projection_random_init"] = project(m_random, maps, light, proj_steps, seed)
        gan, r["transfer_gan_trained"] = transfer_gan(m_trained, w, nz, target, light, transfer_steps, seed)
        gan0, r["transfer_gan_random_init"] = transfer_gan(m_random, w0, nz0, target, light, transfer_steps, seed)
        pix, r["transfer_pixel"] = transfer_pixel(m_trained, maps, target, light, transfer_steps, seed)
        with torch.no_grad():
            side_by_side([("input", render(maps, light)), ("photo", target),
                          ("proj trained", render(trained.synthesize(w, nz), light)),
                          ("gan trained", render(gan, light)), ("gan random G", render(gan0, light)),
                          ("pixel", render(pix, light))], out / f"{case.name}.png")
        results["cases"][case.name] = r
        log(f"[quality] {case.name}: projection map L1 trained {r['projection_trained']['map_l1']:.4f} "
            f"vs random {r['projection_random_init']['map_l1']:.4f}")
    (out / "quality.json").write_text(json.dumps(results, indent=2))
    (out / "quality.md").write_text(markdown(results))
    return results


def markdown(r: dict[str, Any]) -> str:
    lines = [f"Projection and transfer at {r['resolution']} px ({r['proj_steps']} projection, "
             f"{r['transfer_steps']} transfer steps, point light).", "",
             "| case | proj map L1 trained | random init | proj render L1 trained | random init | "
             "gan style loss trained (first -> last) | random init | pixel style loss |",
             "|---|---|---|---|---|---|---|---|"]
    for name, c in r["cases"].items():
        pt, pr = c["projection_trained"], c["projection_random_init"]
        g, g0, p = c["transfer_gan_trained"], c["transfer_gan_random_init"], c["transfer_pixel"]
        lines.append(f"| {name} | {pt['map_l1']:.4f} | {pr['map_l1']:.4f} | {pt['render_l1']:.4f} | "
                     f"{pr['render_l1']:.4f} | "
                     f"{g['first']['loss_style']:.2f} -> {g['last']['loss_style']:.2f} | "
                     f"{g0['first']['loss_style']:.2f} -> {g0['last']['loss_style']:.2f} | "
                     f"{p['first']['loss_style']:.2f} -> {p['last']['loss_style']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    from ..bundle.export import load_vgg
    from ..training.train import load_generator
    ap = argparse.ArgumentParser(prog="python -m mattransfer.evaluation.prior_quality", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="trained generator (train.py export or run checkpoint)")
    ap.add_argument("--random-init", help="random-init generator (default: a fresh one of the same config, seed 0)")
    ap.add_argument("--samples", default=str(MODELS.parent.parent / "shared" / "samples"))
    ap.add_argument("--cases", nargs="*", default=["leather", "grass", "tile", "brick1"])
    ap.add_argument("--vgg-config", default=str(MODELS / "configs" / "default.json"),
                    help="bundle config whose VGG the losses use")
    ap.add_argument("--proj-steps", type=int, default=150)
    ap.add_argument("--transfer-steps", type=int, default=150)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cases = [Path(a.samples) / c for c in a.cases if (Path(a.samples) / c).is_dir()]
    if not cases:
        raise SystemExit(f"no sample cases under {a.samples}")
    trained, _ = load_generator(Path(a.checkpoint))
    if a.random_init:
        random_init, _ = load_generator(Path(a.random_init))
    else:
        torch.manual_seed(0)
        random_init = Generator(trained.cfg.untrained()).eval()
    cfg = json.loads(Path(a.vgg_config).read_text())
    vgg, _ = load_vgg(cfg, None)  # the bundle config's VGG, as the exporter builds it
    for p in list(trained.parameters()) + list(random_init.parameters()) + list(vgg.parameters()):
        p.requires_grad_(False)
    r = evaluate(cases, trained, random_init, vgg.eval(), Path(a.out), a.proj_steps, a.transfer_steps)
    print(markdown(r))


if __name__ == "__main__":
    main()
