"""What a run's discriminator rates as real, per procedural family and for the generator.

    python -m mattransfer.dprobe --run runs/cpu64 [--batches 60]

Why: the sample sheets show which families the generator makes; this shows which families D
has learned to recognise. A family that D scores high but G never produces is one G has not
learned yet (rather than one D cannot see). Real batches mix families, as in training: the
minibatch-stddev layer would otherwise mark a one-family batch as fake for its low diversity.
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from .procedural import sample_batch
from .train import Trainer, TrainConfig, sample_maps, tiled_crop


@torch.no_grad()
def family_scores(t: Trainer, batches: int = 60, seed: int = 7) -> dict[str, dict[str, float]]:
    """Mean D logit and fraction scored real (> 0) per family over `batches` mixed real batches,
    and for G_ema and G over `batches // 2` batches each; in the run's precision."""
    cfg, d = t.cfg, t.d
    b, crop, res = cfg.batch, cfg.crop_size, cfg.gcfg.resolution
    rng = np.random.default_rng(seed)
    scores: dict[str, list[float]] = defaultdict(list)
    with t._autocast():
        for _ in range(batches):
            x, fams = sample_batch(rng, b, res, t.data.families, cfg.supersample)
            c = torch.tensor([t.data.families.index(f) for f in fams]) if t.g.cfg.n_classes else None
            p = d(tiled_crop(torch.from_numpy(x).to(t.device), crop), c).float().flatten().tolist()
            for f, v in zip(fams, p):
                scores[f].append(v)
        for name, g in (("G_ema", t.g_ema), ("G", t.g)):
            for k in range(max(1, batches // 2)):
                fake = sample_maps(g, b, seed + k, t.device).to(t.device)
                n_cls = g.cfg.n_classes  # sample_maps cycles the classes from 0
                c = torch.arange(b) % n_cls if n_cls else None
                scores[name] += d(tiled_crop(fake, crop), c).float().flatten().tolist()
    return {k: {"n": len(v), "mean": float(np.mean(v)), "p_real": float(np.mean(np.array(v) > 0))}
            for k, v in scores.items()}


def load_run(run: Path) -> Trainer:
    t = Trainer(TrainConfig.load(run / "config.json"), device=torch.device("cpu"))
    t.load_state_dict(torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False))
    return t


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mattransfer.dprobe")
    ap.add_argument("--run", required=True, help="run directory with config.json and checkpoint.pt")
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    t = load_run(Path(a.run))
    print(f"D of {a.run} at {t.images} images; mean logit (> 0: scored real), fraction scored real")
    for k, v in sorted(family_scores(t, a.batches).items(), key=lambda kv: kv[1]["mean"]):
        print(f"{k:10s} n={v['n']:4d}  mean {v['mean']:+.2f}  real {v['p_real']:.2f}")


if __name__ == "__main__":
    main()
