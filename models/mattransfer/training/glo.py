"""GLO training of the synthesis network: free codes for a fixed procedural set, no discriminator.

    python -m mattransfer.training.glo --config configs/glo_cpu64.json  # start or resume
    python -m mattransfer.training.glo --config configs/glo_cpu64.json --max-minutes 60
    python -m mattransfer.training.glo export --run runs/glo64 --out runs/glo64/export.pt

A copy of the generator's synthesis network is fitted with one free code per tile (Bojanowski et
al. 2018, "Optimizing the latent space of generative networks"): `per_family` procedural tiles per
family, drawn once from `seed` (so a restart redraws the same set instead of storing it), one code
per tile started at its family's mean w, the L1 at the best offset and orientation
(`align.align_to`), `batch` tiles per step. The mapping network is untouched while the synthesis
is fitted. An adversarial loss alone does not teach the synthesis the layouts (running bonds,
weaves) that this per-tile fit does.

`export` writes a generator checkpoint whose sampler draws w either from the codes themselves
(`--sampler codebook`: `GeneratorConfig.codebook`, what the shipped prior uses) or from G's
mapping (z, c) -> w fitted to each family's codes (`--sampler mapping`, `fit_mapping`: the sliced
Wasserstein distance in W).

A run lives in runs/<name>/: checkpoint.pt (G, the codes, both optimisers, RNG, step: an exact
resume), log.jsonl, sheets/step_*.png (tiles and their fits, two per family). The export holds
`g_ema` = `g` = the fitted G, the init's discriminator (for an adversarial fine-tune with
`train --init-generator`) and the codes with their families (`glo_codes`, `glo_classes`).
"""
from __future__ import annotations

import argparse
import copy
import datetime
import json
import math
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..bundle.generator import Generator, GeneratorConfig
from .align import align_to
from .procedural import DATASET_VERSION, FAMILIES, ProceduralStream
from .train import atomic_save, load_generator

MODELS = Path(__file__).resolve().parents[2]


@dataclass
class GloConfig:
    name: str = "glo"
    init: str = "checkpoints/cpu64.pt"  # generator to start from (its G when it has one, else g_ema)
    families: list[str] | None = None  # default: the generator's classes (all families)
    per_family: int = 128
    codes: str = "w"  # "w": one w per tile (what sampling draws) | "w_plus": one per layer
    batch: int = 8
    lr: float = 0.002
    betas: tuple[float, float] = (0.0, 0.99)  # the GAN trainer's G betas
    code_lr: float = 0.01
    # "random": fresh noise maps each step; the L1 against random noise drives the fine noise
    # strengths towards zero, and with them the GAN's fine grain. "zero": the fit sees zero noise
    # and the noise strengths are frozen, so a sample keeps the grain they add (export
    # --noise-from restores strengths that a "random" stage lowered).
    noise: str = "random"
    seed: int = 0
    supersample: int = 2
    threads: int = 2
    checkpoint_every_minutes: float = 5.0
    sheet_every_steps: int = 250
    log_every_steps: int = 25
    run_dir: str | None = None
    description: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        if self.noise not in ("random", "zero"):
            raise ValueError(f"noise must be \"random\" or \"zero\", got {self.noise!r}")
        if self.codes not in ("w", "w_plus"):
            raise ValueError(f"codes must be \"w\" or \"w_plus\", got {self.codes!r}")

    @staticmethod
    def load(path: str | Path) -> "GloConfig":
        raw = json.loads(Path(path).read_text())
        if "betas" in raw:
            raw["betas"] = tuple(raw["betas"])
        return GloConfig(**raw)

    def path(self) -> Path:
        return Path(self.run_dir) if self.run_dir else MODELS / "runs" / self.name


MAPPING_PREFIXES = ("style.", "embed.", "class_offset")


@torch.no_grad()
def w_stats(g: Generator, n_per_class: int = 64, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Mean and std [K, style_dim] of mapping(z, c) per class c (K = 1 for an unconditional G),
    from fixed z (a local generator: the global RNG is untouched)."""
    gen = torch.Generator().manual_seed(seed)
    k = max(1, g.cfg.n_classes)
    z = torch.randn(k * n_per_class, g.style_dim, generator=gen).to(g.input.input.device)
    c = torch.arange(k, device=z.device).repeat_interleave(n_per_class) if g.cfg.n_classes else None
    w = g.mapping(z, c).float().view(k, n_per_class, -1)
    return w.mean(1), w.std(1) + 1e-4  # G's mapping: what the synthesis fit leaves alone


class SynthesisFit:
    """A copy of G whose synthesis weights and per-tile codes are fitted to tiles x [N, 9, R, R]
    with classes c [N] (None: unconditional); `step(idx)` is one Adam step on tiles idx."""

    def __init__(self, g: Generator, x: Tensor, c: Tensor | None, plus: bool, lr: float = 0.002,
                 betas: tuple[float, float] = (0.0, 0.99), code_lr: float = 0.01, seed: int = 0,
                 zero_noise: bool = False) -> None:
        self.g = copy.deepcopy(g).train()
        self.x, self.c, self.plus, self.zero_noise = x, c, plus, zero_noise
        means = w_stats(g, n_per_class=1000, seed=seed)[0]  # each family's mean w
        w = means[c if c is not None else torch.zeros(x.shape[0], dtype=torch.long)]
        self.codes = (w[:, None].repeat(1, g.n_latent, 1) if plus else w).clone().requires_grad_(True)
        synthesis = []
        for name, p in self.g.named_parameters():
            train = not name.startswith(MAPPING_PREFIXES)
            # Frozen noise strengths stay in the optimiser (so a run can switch `noise` and resume);
            # without a gradient Adam leaves them as they are.
            p.requires_grad_(train and not (zero_noise and name.endswith("noise.weight")))
            if train:
                synthesis.append(p)
        self.opt_g = torch.optim.Adam(synthesis, lr=lr, betas=betas)
        self.opt_c = torch.optim.Adam([self.codes], lr=code_lr)

    def draw(self, idx: Tensor, noises: list[Tensor] | None = None) -> Tensor:
        code = self.codes[idx]
        return self.g.synthesize(code if self.plus else code[:, None].expand(-1, self.g.n_latent, -1), noises)

    def zeros(self, n: int) -> list[Tensor]:
        return [torch.zeros(n, *s[1:]) for s in self.g.noise_shapes]

    def step(self, idx: Tensor) -> float:
        y = self.draw(idx, self.zeros(len(idx)) if self.zero_noise else None)
        loss = (y - align_to(self.x[idx], y.detach())).abs().mean()
        self.opt_g.zero_grad(set_to_none=True)
        self.opt_c.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_g.step()
        self.opt_c.step()
        return float(loss.detach())

    @torch.no_grad()
    def l1(self, idx: Tensor, batch: int = 64) -> float:
        """Mean L1 of tiles idx and their fits (noise at zero: the fit's own layout)."""
        total = 0.0
        for i in range(0, len(idx), batch):
            part = idx[i:i + batch]
            y = self.draw(part, self.zeros(len(part)))
            total += float((y - align_to(self.x[part], y)).abs().mean()) * len(part)
        return total / max(1, len(idx))


def class_swd(w: Tensor, wc: Tensor, codes: Tensor, cc: Tensor, dirs: Tensor) -> Tensor:
    """Mean over the classes of the squared sliced Wasserstein distance between the w of class k
    (rows of w with wc == k) and the codes of class k, along unit directions dirs [D, P]. Each class
    has r times as many w as codes (r an integer): the 1-D optimal transport then pairs the sorted
    w with each sorted code repeated r times."""
    total = w.new_zeros(())
    ks = torch.unique(cc)
    for k in ks.tolist():
        pw = (w[wc == k] @ dirs).sort(0).values
        pt = (codes[cc == k] @ dirs).sort(0).values
        r = pw.shape[0] // pt.shape[0]
        if r * pt.shape[0] != pw.shape[0]:
            raise ValueError("class_swd: each class needs an integer multiple of its codes' count")
        total = total + (pw - pt.repeat_interleave(r, 0)).pow(2).mean()
    return total / len(ks)


def nearest_code(w: Tensor, wc: Tensor, codes: Tensor, cc: Tensor) -> Tensor:
    """Mean over the classes of the squared distance (per dimension, the SWD's units) from each w
    of class k to the nearest code of class k: zero only when every sample is on a code."""
    ks = torch.unique(wc)
    total = w.new_zeros(())
    for k in ks.tolist():
        # Squared distances directly: cdist's gradient is NaN where a sample sits on a code.
        d2 = (w[wc == k][:, None] - codes[cc == k][None]).pow(2).sum(-1)
        total = total + d2.min(1).values.mean() / w.shape[1]
    return total / len(ks)


def fit_mapping(g: Generator, codes: Tensor, classes: Tensor | None, steps: int, lr: float = 0.002,
                repeats: int = 4, n_dirs: int = 128, seed: int = 0, nearest_weight: float = 0.0) -> dict[str, Any]:
    """Trains g's mapping in place so that mapping(z, c), z ~ N(0, I), is distributed as the codes
    [N, D] of class c (sliced Wasserstein distance, fresh directions and z each step; the synthesis
    is frozen). Layers with an equalised learning-rate multiplier get lr / multiplier, so that their
    effective weights move at lr like the class offsets. Returns the distance before and after on
    fixed directions and z, as a root mean square over the codes' spread along those directions.
    `nearest_weight` adds `nearest_code`: the SWD alone leaves samples between the codes, where
    the synthesis was never fitted, and the SWD keeps every code covered."""
    if codes.dim() != 2:
        raise ValueError("fit_mapping: the mapping draws one w per sample; W+ codes cannot be its target")
    gen = torch.Generator().manual_seed(seed)
    cc = classes if classes is not None else torch.zeros(codes.shape[0], dtype=torch.long)
    wc = cc.repeat_interleave(repeats)
    cond = classes is not None
    codes = codes.detach()
    slow, fast = [], []
    for name, p in g.named_parameters():
        train = name.startswith(MAPPING_PREFIXES)
        p.requires_grad_(train)
        if train:
            (fast if name.startswith("class_offset") else slow).append(p)
    opt = torch.optim.Adam([{"params": slow, "lr": lr / g.cfg.lr_mlp}, {"params": fast, "lr": lr}],
                           betas=(0.9, 0.99))

    def unit(n: int) -> Tensor:
        d = torch.randn(codes.shape[1], n, generator=gen)
        return d / d.norm(dim=0, keepdim=True)

    eval_dirs, eval_z = unit(n_dirs), torch.randn(len(wc), codes.shape[1], generator=gen)
    spread = float((codes @ eval_dirs).var(0).mean())

    def measure() -> tuple[float, float]:
        with torch.no_grad():
            w = g.mapping(eval_z, wc if cond else None)
            return (math.sqrt(float(class_swd(w, wc, codes, cc, eval_dirs)) / spread),
                    math.sqrt(float(nearest_code(w, wc, codes, cc)) / spread))

    before = measure()
    for _ in range(steps):
        z = torch.randn(len(wc), codes.shape[1], generator=gen)
        w = g.mapping(z, wc if cond else None)
        loss = class_swd(w, wc, codes, cc, unit(n_dirs))
        if nearest_weight:
            loss = loss + nearest_weight * nearest_code(w, wc, codes, cc)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    for p in g.parameters():
        p.requires_grad_(True)
    after = measure()
    return {"steps": steps, "lr": lr, "repeats": repeats, "directions": n_dirs, "nearest_weight": nearest_weight,
            "swd_relative_before": before[0], "swd_relative_after": after[0],
            "nearest_relative_before": before[1], "nearest_relative_after": after[1]}


def glo_set(families: list[str], per_family: int, res: int, seed: int, supersample: int,
            classes: list[str]) -> tuple[Tensor, Tensor]:
    """The fixed set: `per_family` tiles of each family (augmented like the training data), and
    their class indices in the generator's `classes`."""
    maps, labels = [], []
    for k, fam in enumerate(families):
        stream = ProceduralStream(seed + 1000 * k, res, [fam], supersample)
        maps.append(torch.from_numpy(stream.next(per_family)))
        labels += [classes.index(fam) if classes else 0] * per_family
    return torch.cat(maps), torch.tensor(labels, dtype=torch.long)


class GloRun:
    def __init__(self, cfg: GloConfig) -> None:
        self.cfg = cfg
        self.dir = cfg.path()
        torch.manual_seed(cfg.seed)
        from ..bundle.export import sha256_file  # the exporter's helper; onnx is imported only here

        init_path = MODELS / cfg.init  # an absolute init stays absolute
        ck = torch.load(init_path, map_location="cpu", weights_only=False)
        g, _ = load_generator({**ck, "g_ema": ck.get("g", ck["g_ema"])})
        self.init_training = ck.get("training", {})
        self.init_meta = {"file": cfg.init, "images_seen": self.init_training.get("images_seen"),
                          "sha256": sha256_file(init_path)}
        # Carried into the export, so that an adversarial fine-tune can start from it (--init-generator).
        self.init_extra = {k: ck[k] for k in ("d", "discriminator_config", "mean_path_length") if k in ck}
        self.gen_config = ck["config"]
        families = cfg.families or g.cfg.classes or list(FAMILIES)
        x, c = glo_set(families, cfg.per_family, g.cfg.resolution, cfg.seed, cfg.supersample, g.cfg.classes)
        self.families = families
        self.fit = SynthesisFit(g, x, c if g.cfg.n_classes else None, cfg.codes == "w_plus",
                                cfg.lr, cfg.betas, cfg.code_lr, cfg.seed, zero_noise=cfg.noise == "zero")
        # An export of a fit of this same set hands its codes on: a checkout without runs/
        # continues the fit from the committed file instead of restarting the codes.
        self.codes_from = None
        if ck.get("training", {}).get("glo", {}).get("set") == self.set_key() and \
                ck["glo_codes"].shape == self.fit.codes.shape:
            with torch.no_grad():
                self.fit.codes.copy_(ck["glo_codes"])
            self.codes_from = cfg.init
        self.step_count = 0
        self.stop = False

    def set_key(self) -> dict[str, Any]:
        """What fixes the tile set (and so which code belongs to which tile)."""
        return {"families": self.families, "per_family": self.cfg.per_family, "seed": self.cfg.seed,
                "supersample": self.cfg.supersample, "resolution": self.fit.x.shape[-1], "codes": self.cfg.codes}

    @property
    def ckpt_path(self) -> Path:
        return self.dir / "checkpoint.pt"

    def state_dict(self) -> dict[str, Any]:
        f = self.fit
        return {"config": asdict(self.cfg), "g": f.g.state_dict(), "codes": f.codes.detach().clone(),
                "opt_g": f.opt_g.state_dict(), "opt_c": f.opt_c.state_dict(), "step": self.step_count,
                "rng": torch.get_rng_state()}

    def resume_if_possible(self) -> bool:
        if not self.ckpt_path.exists():
            return False
        ck = torch.load(self.ckpt_path, map_location="cpu", weights_only=False)
        for key in ("init", "families", "per_family", "codes", "seed", "supersample"):
            if ck["config"].get(key) != asdict(self.cfg).get(key):
                raise SystemExit(f"{self.ckpt_path}: config key {key!r} differs from the checkpoint; "
                                 "use another run dir")
        f = self.fit
        f.g.load_state_dict(ck["g"])
        with torch.no_grad():
            f.codes.copy_(ck["codes"])
        f.opt_g.load_state_dict(ck["opt_g"])
        f.opt_c.load_state_dict(ck["opt_c"])
        # The config's step sizes win over the saved ones: a stage can change them and resume.
        for group in f.opt_g.param_groups:
            group["lr"], group["betas"] = self.cfg.lr, tuple(self.cfg.betas)
        for group in f.opt_c.param_groups:
            group["lr"] = self.cfg.code_lr
        self.step_count = int(ck["step"])
        torch.set_rng_state(ck["rng"])
        return True

    def save(self) -> None:
        atomic_save(self.state_dict(), self.ckpt_path)

    def log(self, rec: dict[str, Any]) -> None:
        with open(self.dir / "log.jsonl", "a") as fh:
            fh.write(json.dumps(rec) + "\n")

    def one_step(self) -> float:
        n = self.fit.x.shape[0]
        idx = torch.randperm(n)[:self.cfg.batch]
        self.step_count += 1
        return self.fit.step(idx)

    def write_sheet(self) -> None:
        from .procedural.preview import material_row, sheet

        per = self.cfg.per_family
        idx = torch.tensor([k * per + i for k in range(len(self.families)) for i in range(min(2, per))])
        with torch.no_grad():
            y = self.fit.draw(idx, self.fit.zeros(len(idx)))
            t = align_to(self.fit.x[idx], y)
        rows = []
        for j, i in enumerate(idx.tolist()):
            fam = self.families[i // per]
            # One render per map: material_row draws every column, the sheet keeps four.
            tile, fit = (material_row(m[j].numpy(), tile_preview=False) for m in (t, y))
            rows.append((fam, [tile[k] for k in (0, 1, 2, 4)] + [fit[k] for k in (0, 1, 2, 4)]))
        path = self.dir / "sheets" / f"step_{self.step_count:07d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        sheet(rows, str(path), header=["albedo", "normal", "rough", "render"] + ["fit " + h for h in
                                                                              ("albedo", "normal", "rough", "render")],
              label_width=56)

    def run(self, max_minutes: float | None = None, max_steps: int | None = None) -> None:
        cfg = self.cfg
        self.dir.mkdir(parents=True, exist_ok=True)
        resumed = self.resume_if_possible()
        print(f"[glo] run {self.dir} {'resumed at' if resumed else 'new,'} step {self.step_count}; "
              f"{self.fit.x.shape[0]} tiles of {len(self.families)} families, codes {cfg.codes}", flush=True)
        self.log({"event": "resume" if resumed else "start", "step": self.step_count, "time": time.time()})
        start = last_ckpt = time.time()
        losses: list[float] = []
        while not self.stop:
            if max_steps is not None and self.step_count >= max_steps:
                break
            if max_minutes is not None and time.time() - start > max_minutes * 60:
                break
            loss = self.one_step()
            if not math.isfinite(loss):
                raise FloatingPointError(f"non-finite loss at step {self.step_count}")
            losses.append(loss)
            if self.step_count % cfg.log_every_steps == 0:
                self.log({"step": self.step_count, "l1": float(np.mean(losses)), "time": time.time()})
                print(f"[glo] step {self.step_count} l1 {np.mean(losses):.4f}", flush=True)
                losses = []
            if cfg.sheet_every_steps and self.step_count % cfg.sheet_every_steps == 0:
                self.write_sheet()
            if time.time() - last_ckpt > cfg.checkpoint_every_minutes * 60:
                self.save()
                last_ckpt = time.time()
        self.save()
        self.write_sheet()
        self.log({"event": "stop", "step": self.step_count, "time": time.time()})
        print(f"[glo] stopped at step {self.step_count}; checkpoint {self.ckpt_path}", flush=True)

    def export(self, out: Path, mapping_steps: int = 0, mapping_lr: float = 0.002,
               noise_from: str | None = None, nearest_weight: float = 0.0, sampler: str = "mapping",
               codebook_mix: float = 0.5, noise_scale: float = 1.0) -> dict[str, Any]:
        """The generator checkpoint: the fitted G (the run is untouched) with its noise
        strengths taken from `noise_from`'s g_ema when given, times `noise_scale`; the init's D;
        the meta of both stages (`images_seen` stays the adversarial count of the init). Sampling:
        `sampler` "mapping" fits the mapping MLP to the codes for `mapping_steps` steps (not for W+
        codes: the mapping draws one w); "codebook" stores the codes in G (`GeneratorConfig.codebook`)."""
        if sampler not in ("mapping", "codebook"):
            raise ValueError(f"sampler must be \"mapping\" or \"codebook\", got {sampler!r}")
        f = self.fit
        gen_config = dict(self.gen_config)
        # A clone of the fitted state (the run is untouched); the noise strengths are edited in it.
        state = {k: v.detach().clone() for k, v in f.g.state_dict().items() if not k.startswith("codebook_")}
        src = torch.load(noise_from, map_location="cpu", weights_only=False)["g_ema"] if noise_from else None
        for name in state:
            if name.endswith("noise.weight"):
                state[name] = (src[name].clone() if src is not None else state[name]) * noise_scale
        init = self.init_training
        glo_meta = {"steps": self.step_count, "tile_draws": self.step_count * self.cfg.batch,
                    "tiles": int(f.x.shape[0]), "per_family": self.cfg.per_family, "codes": self.cfg.codes,
                    "code_lr": self.cfg.code_lr, "noise": self.cfg.noise, "run": self.cfg.name,
                    "noise_strengths_from": noise_from, "noise_scale": noise_scale, "sampler": sampler,
                    "set": self.set_key(), "codes_from": self.codes_from}
        # G is rebuilt from its config with this sampler (an init that sampled a codebook may be fitted on).
        for key in ("codebook", "codebook_mix"):
            gen_config.pop(key, None)
        if sampler == "codebook":
            if f.plus:
                raise ValueError("the codebook sampler draws one w per sample; W+ codes cannot be its codes")
            gen_config.update(codebook=int(f.codes.shape[0]), codebook_mix=codebook_mix)
            classes = f.c if f.c is not None else torch.zeros(f.codes.shape[0], dtype=torch.long)
            state.update(codebook_w=f.codes.detach().clone(), codebook_class=classes.clone())
        g = Generator(GeneratorConfig(**gen_config))
        g.load_state_dict(state)
        if sampler == "mapping" and mapping_steps and not f.plus:
            glo_meta["mapping_fit"] = fit_mapping(g, f.codes, f.c, mapping_steps, mapping_lr, seed=self.cfg.seed,
                                                  nearest_weight=nearest_weight)
        meta = {"dataset": DATASET_VERSION, "families": init.get("families"),
                "images_seen": init.get("images_seen"), "steps": init.get("steps"),
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "run": self.cfg.name, "glo": glo_meta,
                "initialised_from": {**self.init_meta, "training": init}}
        g_state = {k: v.detach().cpu() for k, v in g.state_dict().items()}
        atomic_save({"g_ema": g_state, "g": g_state, "config": gen_config, "training": meta,
                     **self.init_extra, "glo_codes": f.codes.detach().cpu(), "glo_classes": f.c}, out)
        return meta


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", nargs="?", default="train", choices=["train", "export"])
    ap.add_argument("--config")
    ap.add_argument("--run", help="export: the run directory (its config.json is used)")
    ap.add_argument("--out")
    ap.add_argument("--max-minutes", type=float)
    ap.add_argument("--max-steps", type=int)
    ap.add_argument("--mapping-steps", type=int, default=3000,
                    help="export: steps of the mapping fit to the codes (0: the mapping as it was)")
    ap.add_argument("--mapping-lr", type=float, default=0.002)
    ap.add_argument("--noise-from", help="export: take the noise strengths from this checkpoint's g_ema")
    ap.add_argument("--nearest-weight", type=float, default=0.0,
                    help="export: weight of the nearest-code term in the mapping fit (0: the SWD alone)")
    ap.add_argument("--sampler", choices=["mapping", "codebook"], default="mapping",
                    help="export: how samples draw w: the mapping MLP fitted to the codes, or the codes themselves")
    ap.add_argument("--codebook-mix", type=float, default=0.5,
                    help="export, codebook: a sample moves up to this fraction of the way to a second code")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="export: factor on every noise strength")
    a = ap.parse_args(argv)
    if a.command == "export":
        if not (a.run and a.out):
            raise SystemExit("export needs --run and --out")
        cfg = GloConfig.load(Path(a.run) / "config.json")
        cfg.run_dir = a.run
        r = GloRun(cfg)
        if not r.resume_if_possible():
            raise SystemExit(f"{a.run}: no checkpoint.pt")
        meta = r.export(Path(a.out), a.mapping_steps, a.mapping_lr, a.noise_from, a.nearest_weight, a.sampler,
                        a.codebook_mix, a.noise_scale)
        print(f"[glo] wrote {a.out}: {json.dumps({k: v for k, v in meta.items() if k != 'initialised_from'})}")
        return
    if not a.config:
        raise SystemExit("train needs --config")
    cfg = GloConfig.load(a.config)
    torch.set_num_threads(cfg.threads)
    r = GloRun(cfg)
    r.dir.mkdir(parents=True, exist_ok=True)
    (r.dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))

    def stop(*_: Any) -> None:
        r.stop = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    r.run(a.max_minutes, a.max_steps)


if __name__ == "__main__":
    main()
