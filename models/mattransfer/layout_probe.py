"""Can the generator draw a family's layouts at all? Project procedural maps into its latent space.

    python -m mattransfer.layout_probe --checkpoint checkpoints/cpu64.pt --families bricks tiles

For each family, `n` procedural maps are fitted by Adam on one w (W) and on one w per layer (W+),
from the family's mean w, with the noise maps at zero, on the L1 at the best offset and
orientation (`align_to`, as the reconstruction term). The generator's weights stay fixed. If even
W+ does not reach a running bond, no mapping network or sampling trick will draw one: the
synthesis weights are what must learn it. Writes `layout_probe.json` and `layout_probe.png`
(each map, its W fit, its W+ fit: albedo, roughness, render).

    python -m mattransfer.layout_probe --checkpoint checkpoints/cpu64.pt --families bricks \
        --train-synthesis 1500 --n 32

asks the next question: can the synthesis weights learn it? A copy of G's synthesis network is
trained together with free codes for the `n` maps (GLO: Bojanowski et al. 2018), on the same L1,
8 maps per step, no discriminator. Measured on the 473k prior's G (thirteenth session, a scratch
version of this fit): after 300 steps the bricks had courses without joints, after 1500 their
running bonds were drawn (L1 0.048 with W+ codes, 0.052 with one w per tile).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch

from .encoder import align_to, w_stats
from .generator import Generator
from .procedural import ProceduralStream


def project(g: Generator, x: torch.Tensor, cls: int, plus: bool, steps: int, lr: float = 0.02,
            seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Fit maps x [N, 9, R, R] in W (plus=False) or W+; returns (fit, x aligned to it, final L1)."""
    n = x.shape[0]
    mean = w_stats(g, n_per_class=1000, seed=seed)[0][cls if g.cfg.n_classes else 0]
    w = (mean[None, None].repeat(n, g.n_latent, 1) if plus else mean[None].repeat(n, 1)).clone().requires_grad_(True)
    noises = [torch.zeros(n, *s[1:]) for s in g.noise_shapes]
    opt = torch.optim.Adam([w], lr=lr)
    for _ in range(steps):
        y = g.synthesize(w if plus else w[:, None].expand(-1, g.n_latent, -1), noises)
        loss = (y - align_to(x, y.detach())).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        y = g.synthesize(w if plus else w[:, None].expand(-1, g.n_latent, -1), noises)
        target = align_to(x, y)
    return y, target, float((y - target).abs().mean())


def fit_synthesis(g: Generator, x: torch.Tensor, cls: int, plus: bool, steps: int, batch: int = 8,
                  lr: float = 0.002, code_lr: float = 0.01, seed: int = 0,
                  log_every: int = 100) -> tuple[torch.Tensor, torch.Tensor, list[tuple[int, float]]]:
    """Train a copy of G's synthesis weights and one code per map (W or W+) to redraw x
    [N, 9, R, R] of class `cls` (`glo.SynthesisFit`; noise random in training, zero when measured).
    Returns (fits, x aligned to them, [(step, L1 of all maps)]); G itself is left as it was."""
    from .glo import SynthesisFit

    torch.manual_seed(seed)
    n = x.shape[0]
    c = torch.full((n,), cls) if g.cfg.n_classes else None
    fit = SynthesisFit(g, x, c, plus, lr=lr, code_lr=code_lr, seed=seed)
    every = torch.arange(n)
    curve = [(0, fit.l1(every))]
    for step in range(1, steps + 1):
        fit.step(torch.randperm(n)[:batch])
        if step % log_every == 0 or step == steps:
            curve.append((step, fit.l1(every)))
            print(f"[layout_probe] synthesis fit step {step}: L1 {curve[-1][1]:.4f}", flush=True)
    with torch.no_grad():
        y = fit.draw(every, fit.zeros(n))
    return y, align_to(x, y), curve


def probe(g: Generator, families: list[str], n: int, steps: int, seed: int = 4242) -> tuple[dict[str, Any], list]:
    for p in g.parameters():
        p.requires_grad_(False)
    out: dict[str, Any] = {"n": n, "steps": steps, "families": {}}
    rows = []
    for fam in families:
        cls = g.cfg.classes.index(fam) if g.cfg.n_classes else 0
        x = torch.from_numpy(ProceduralStream(seed, g.cfg.resolution, [fam]).next(n))
        fit_w, tgt, l1_w = project(g, x, cls, plus=False, steps=steps)
        fit_p, _, l1_p = project(g, x, cls, plus=True, steps=steps)
        out["families"][fam] = {"w": l1_w, "w_plus": l1_p}
        print(f"[layout_probe] {fam}: L1 after {steps} steps, W {l1_w:.4f}, W+ {l1_p:.4f}", flush=True)
        rows.append((fam, tgt, fit_w, align_to(fit_p, tgt)))
    return out, rows


def main(argv: list[str] | None = None) -> None:
    from .procedural.preview import material_row, sheet
    from .report import load_generator

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--families", nargs="+", default=["bricks", "tiles", "fabric", "marble"])
    ap.add_argument("--n", type=int, default=3, help="procedural maps per family")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--train-synthesis", type=int, default=0, metavar="STEPS",
                    help="instead: train the synthesis weights with free codes (GLO) for STEPS steps")
    ap.add_argument("--codes", choices=["w", "w_plus"], default="w_plus", help="codes of --train-synthesis")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="folder (default: runs/layout_probe/<checkpoint name>)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    g, _ = load_generator(Path(a.checkpoint))
    out = Path(a.out) if a.out else Path(__file__).resolve().parents[1] / "runs" / "layout_probe" / Path(a.checkpoint).stem
    out.mkdir(parents=True, exist_ok=True)
    if a.train_synthesis:
        synthesis_fit(g, a, out)
        return
    result, rows = probe(g, a.families, a.n, a.steps)
    (out / "layout_probe.json").write_text(json.dumps({"checkpoint": str(a.checkpoint), **result}, indent=2))
    picks = (0, 2, 4)  # albedo, roughness, render
    sheet_rows = []
    for fam, tgt, fit_w, fit_p in rows:
        for i in range(tgt.shape[0]):
            for label, m in ((f"{fam} map", tgt[i]), ("W fit", fit_w[i]), ("W+ fit", fit_p[i])):
                row = material_row(m.numpy(), tile_preview=False)
                sheet_rows.append((label, [row[j] for j in picks]))
    sheet(sheet_rows, str(out / "layout_probe.png"), header=["albedo", "roughness", "render"], label_width=64)
    print(f"[layout_probe] wrote {out}/layout_probe.json and layout_probe.png")


def synthesis_fit(g: Generator, a: argparse.Namespace, out: Path) -> None:
    from .procedural.preview import material_row, sheet

    result: dict[str, Any] = {"checkpoint": str(a.checkpoint), "n": a.n, "steps": a.train_synthesis,
                              "codes": a.codes, "families": {}}
    rows = []
    for fam in a.families:
        cls = g.cfg.classes.index(fam) if g.cfg.n_classes else 0
        x = torch.from_numpy(ProceduralStream(4242, g.cfg.resolution, [fam]).next(a.n))
        fit, tgt, curve = fit_synthesis(g, x, cls, a.codes == "w_plus", a.train_synthesis)
        result["families"][fam] = {"curve": curve, "l1": curve[-1][1]}
        for i in range(min(6, a.n)):
            for label, m in ((f"{fam} map", tgt[i]), ("fit", fit[i])):
                row = material_row(m.numpy(), tile_preview=False)
                rows.append((label, [row[j] for j in (0, 1, 2, 4)]))
    (out / "synthesis_fit.json").write_text(json.dumps(result, indent=2))
    sheet(rows, str(out / "synthesis_fit.png"), header=["albedo", "normal", "roughness", "render"], label_width=64)
    print(f"[layout_probe] wrote {out}/synthesis_fit.json and synthesis_fit.png")


if __name__ == "__main__":
    main()
