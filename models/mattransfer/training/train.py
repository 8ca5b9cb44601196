"""StyleGAN2 training of the tileable material generator on procedural SVBRDFs.

    python -m mattransfer.training.train --config configs/train_cpu64.json  # start or resume
    python -m mattransfer.training.train --config configs/train_cpu64.json --max-minutes 60
    python -m mattransfer.training.train export --run runs/cpu64 --out checkpoints/cpu64.pt

Recipe (StyleGAN2, rosinality's implementation; the losses are `gan_losses`): non-saturating
logistic loss, lazy R1 on reals (every `d_reg_every` D steps), lazy path-length regularisation
(every `g_reg_every` G steps), EMA of G, style mixing. The generator's output is tiled 2x2 and
randomly cropped, and so are the data (procedural materials drawn on the fly), so D sees seams
wherever they would be.

A run lives in runs/<name>/: checkpoint.pt (everything needed for an exact resume: G, D, G_ema,
both optimizers, counters, RNG states, the data stream), log.jsonl, samples/*.png and
snapshots/g_ema_<images>.pt (EMA generator only, for the quality report). Restarting the same
command continues the run from checkpoint.pt; the next step is bit-identical to an uninterrupted
run (same device, same thread count).
"""
from __future__ import annotations

import argparse
import copy
import datetime as dt
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..bundle.generator import Generator, GeneratorConfig, conditional_state, fourier_state, with_class_offset
from ..bundle.ops import wrapped_window
from .discriminator import Discriminator, DiscriminatorConfig, widen_state
from .gan_losses import d_logistic_loss, d_r1_loss, g_nonsaturating_loss, g_path_regularize
from .procedural import DATASET_VERSION, FAMILIES, LAYOUT_FAMILIES, ProceduralStream

MODELS = Path(__file__).resolve().parents[2]
FORMAT_VERSION = 1


@dataclass
class TrainConfig:
    name: str = "run"
    generator: dict = field(default_factory=dict)  # GeneratorConfig fields
    discriminator: dict = field(default_factory=dict)  # DiscriminatorConfig fields but resolution
    crop: int | None = None  # crop of the 2x2 tiling seen by D; default: the generator resolution
    batch: int = 8
    lr: float = 0.002
    betas: tuple[float, float] = (0.0, 0.99)
    r1_gamma: float | None = None  # default 10 * (crop / 256)^2 (10 at 256 px, as the paper)
    d_reg_every: int = 16
    g_reg_every: int = 4
    path_weight: float = 2.0
    path_batch_shrink: int = 2
    path_decay: float = 0.01
    style_mixing: float = 0.9
    ema_kimg: float = 10.0  # EMA half-life in thousands of images
    ema_rampup: float | None = 0.05  # half-life at most this fraction of the images seen
    seed: int = 0
    families: list[str] | None = None
    # Family-conditional G (class embedding into the mapping) and projection D: each family must
    # be produced when asked for, the standard lever against dropped modes.
    conditional: bool = False
    # Periodic features per family (conditional G only): the mean square of the feature channels'
    # modulation, times `feature_penalty`, is added to G's loss for the classes not in
    # `feature_families` (default: the procedural layout families), so those styles learn to turn
    # the features off instead of drawing plaid that a weak D lets pass (the penalty moves their
    # w, not the shared feature weights). 0: no penalty.
    feature_penalty: float = 0.0
    feature_families: list[str] | None = None
    # Relative frequency of the families in the real and the fake batches (missing: 1). More of
    # the signal for the hard families (layouts) without changing what G learns for each: the
    # conditional G and D model each family on its own, and unconditional sampling still cycles
    # the classes evenly. None: uniform.
    family_weights: dict[str, float] | None = None
    supersample: int = 2
    bf16: bool = False  # autocast the forward passes to bfloat16
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 1
    checkpoint_every_minutes: float = 5.0
    checkpoint_every_steps: int = 0  # 0: time-based only
    snapshot_every_images: int = 20000
    sample_every_steps: int = 500
    log_every_steps: int = 20
    max_images: int | None = None
    run_dir: str | None = None  # default runs/<name>

    @staticmethod
    def load(path: str | Path) -> "TrainConfig":
        raw = json.loads(Path(path).read_text())
        raw.pop("description", None)
        if "betas" in raw:
            raw["betas"] = tuple(raw["betas"])
        return TrainConfig(**raw)

    @property
    def family_names(self) -> list[str]:
        return list(self.families) if self.families else list(FAMILIES)

    @property
    def family_probs(self) -> list[float] | None:
        if not self.family_weights:
            return None
        unknown = set(self.family_weights) - set(self.family_names)
        if unknown:
            raise ValueError(f"family_weights names {sorted(unknown)}, not families of this run")
        w = [float(self.family_weights.get(f, 1.0)) for f in self.family_names]
        if min(w) <= 0:
            raise ValueError("family_weights must be positive")
        return [x / sum(w) for x in w]

    @property
    def gcfg(self) -> GeneratorConfig:
        classes = self.family_names if self.conditional else []
        return GeneratorConfig(**{**self.generator, "classes": classes})

    @property
    def crop_size(self) -> int:
        return self.crop or self.gcfg.resolution

    @property
    def dcfg(self) -> DiscriminatorConfig:
        return DiscriminatorConfig(resolution=self.crop_size, in_channels=self.gcfg.out_channels,
                                   n_classes=self.gcfg.n_classes, **self.discriminator)

    @property
    def gamma(self) -> float:
        return self.r1_gamma if self.r1_gamma is not None else 10.0 * (self.crop_size / 256.0) ** 2

    def path(self) -> Path:
        return Path(self.run_dir) if self.run_dir else MODELS / "runs" / self.name


# ---------------------------------------------------------------------------------------------
# pieces of the recipe


def tiled_crop(x: Tensor, crop: int) -> Tensor:
    """Random crop (one offset per sample) of the 2x2 tiling of x [B, C, R, R] (crop <= R):
    equal to wrapping the image, so seams land anywhere in the crop. Differentiable."""
    b, _, h, w = x.shape
    oy = torch.randint(0, h, (b,), device=x.device)
    ox = torch.randint(0, w, (b,), device=x.device)
    return wrapped_window(x, oy, ox, crop)


def make_wplus(g: Generator, batch: int, mixing: float, device: torch.device,
               c: Tensor | None = None) -> Tensor:
    """W+ for a batch: one z per sample, or (with probability `mixing`) two z with a random
    crossover layer (style mixing regularisation). A conditional G mixes within the class c."""
    n = g.n_latent
    if mixing > 0 and torch.rand(()).item() < mixing:
        z = torch.randn(2, batch, g.style_dim, device=device)
        w1, w2 = g.mapping(z[0], c), g.mapping(z[1], c)
        cross = int(torch.randint(1, n, ()).item())
        return torch.cat([w1[:, None].expand(-1, cross, -1), w2[:, None].expand(-1, n - cross, -1)], dim=1)
    w = g.mapping(torch.randn(batch, g.style_dim, device=device), c)
    return w[:, None].expand(-1, n, -1)


def requires_grad(m: nn.Module, flag: bool) -> None:
    for p in m.parameters():
        p.requires_grad_(flag)


@torch.no_grad()
def ema_update(g_ema: nn.Module, g: nn.Module, beta: float) -> None:
    for pe, p in zip(g_ema.parameters(), g.parameters()):
        pe.lerp_(p.detach(), 1.0 - beta)
    for be, b in zip(g_ema.buffers(), g.buffers()):
        be.copy_(b)


class Trainer:
    """All state of one run; `step()` is one D + one G iteration (with lazy regularisation)."""

    def __init__(self, cfg: TrainConfig, device: torch.device | None = None) -> None:
        self.cfg = cfg
        if device is None:
            want = cfg.device
            device = torch.device("cuda" if (want in ("auto", "cuda") and torch.cuda.is_available()) else "cpu")
            if want == "cuda" and device.type != "cuda":
                raise RuntimeError("config asks for CUDA but torch.cuda.is_available() is False")
        self.device = device
        if cfg.bf16 and device.type == "cpu" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            # Emulated bf16 is many times slower than fp32 (a 64 px step takes minutes instead of
            # seconds on an AVX2-only CPU). The config stays as asked (a resume must match it).
            print(f"[train] warning: this CPU has no bf16 units (torch: {torch.backends.cpu.get_cpu_capability()}); "
                  "bf16 autocast is emulated and far slower than fp32: set \"bf16\": false", flush=True)
        torch.manual_seed(cfg.seed)
        self.g = Generator(cfg.gcfg).to(device)
        self.d = Discriminator(cfg.dcfg).to(device)
        self.g_ema = copy.deepcopy(self.g).eval()
        requires_grad(self.g_ema, False)
        g_ratio = cfg.g_reg_every / (cfg.g_reg_every + 1)
        d_ratio = cfg.d_reg_every / (cfg.d_reg_every + 1)
        self.g_opt = torch.optim.Adam(self.g.parameters(), lr=cfg.lr * g_ratio,
                                      betas=(cfg.betas[0] ** g_ratio, cfg.betas[1] ** g_ratio))
        self.d_opt = torch.optim.Adam(self.d.parameters(), lr=cfg.lr * d_ratio,
                                      betas=(cfg.betas[0] ** d_ratio, cfg.betas[1] ** d_ratio))
        probs = cfg.family_probs
        if probs is not None and not cfg.conditional:
            raise ValueError("family_weights needs a conditional run (fakes of a chosen family)")
        self.data = ProceduralStream(cfg.seed + 1, cfg.gcfg.resolution, cfg.families, cfg.supersample, probs)
        self.fake_probs = None if probs is None else torch.tensor(probs, device=device)
        if cfg.feature_penalty > 0:
            if not (cfg.conditional and cfg.gcfg.fourier_freqs):
                raise ValueError("feature_penalty needs a conditional generator with periodic features")
            allowed = LAYOUT_FAMILIES if cfg.feature_families is None else cfg.feature_families
            unknown = set(allowed) - set(cfg.family_names)
            if unknown:
                raise ValueError(f"feature_families {sorted(unknown)} are not families of this run")
            self.feature_allowed = torch.tensor([f in allowed for f in cfg.family_names], device=device)
        self.step_count = 0
        self.images = 0
        self.mean_path_length = torch.zeros((), device=device)
        self.started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
        self.last: dict[str, float] = {}
        self.initialised_from: dict[str, Any] | None = None

    # -- one iteration --------------------------------------------------------------------
    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)

    def real_batch(self) -> tuple[Tensor, Tensor | None]:
        maps, labels = self.data.next_labeled(self.cfg.batch)
        c = torch.from_numpy(labels).to(self.device) if self.g.cfg.n_classes else None
        return torch.from_numpy(maps).to(self.device), c

    def fake_classes(self, n: int) -> Tensor | None:
        """Drawn as the data's families are (uniform, or `family_weights`)."""
        k = self.g.cfg.n_classes
        if not k:
            return None
        if self.fake_probs is not None:
            return torch.multinomial(self.fake_probs, n, replacement=True)
        return torch.randint(0, k, (n,), device=self.device)

    def step(self) -> dict[str, float]:
        cfg, g, d = self.cfg, self.g, self.d
        b, crop = cfg.batch, cfg.crop_size
        real, real_c = self.real_batch()
        logs: dict[str, float] = {}

        # Discriminator.
        requires_grad(g, False)
        requires_grad(d, True)
        with self._autocast():
            fake_c = self.fake_classes(b)
            with torch.no_grad():
                fake = g.synthesize(make_wplus(g, b, cfg.style_mixing, self.device, fake_c))
            fake_pred = d(tiled_crop(fake.float(), crop), fake_c)
            real_pred = d(tiled_crop(real, crop), real_c)
            d_loss = d_logistic_loss(real_pred.float(), fake_pred.float())
        d.zero_grad(set_to_none=True)
        d_loss.backward()
        self.d_opt.step()
        logs.update(d_loss=d_loss.item(), real_score=real_pred.float().mean().item(),
                    fake_score=fake_pred.float().mean().item())

        if cfg.d_reg_every > 0 and self.step_count % cfg.d_reg_every == 0:
            real_crop = tiled_crop(real, crop).detach().requires_grad_(True)
            with self._autocast():
                pred = d(real_crop, real_c)
            r1 = d_r1_loss(pred.float(), real_crop)
            d.zero_grad(set_to_none=True)
            (cfg.gamma / 2 * r1 * cfg.d_reg_every + 0 * pred[0, 0].float()).backward()
            self.d_opt.step()
            logs["r1"] = r1.item()

        # Generator.
        requires_grad(g, True)
        requires_grad(d, False)
        with self._autocast():
            fake_c = self.fake_classes(b)
            w_plus = make_wplus(g, b, cfg.style_mixing, self.device, fake_c)
            fake = g.synthesize(w_plus)
            g_loss = g_nonsaturating_loss(d(tiled_crop(fake.float(), crop), fake_c).float())
        loss = g_loss
        if cfg.feature_penalty > 0:
            # Through w only: the irregular classes' styles move off the features, while the
            # shared feature weights stay D's to shape for the layout families.
            use = g.feature_styles(w_plus.float(), through_w_only=True).pow(2).mean(1)  # per sample
            off = ~self.feature_allowed[fake_c]
            if off.any():
                loss = loss + cfg.feature_penalty * use[off].mean()
                logs["feature_use_off"] = use[off].mean().item()
            if (~off).any():
                logs["feature_use_on"] = use[~off].mean().item()
        g.zero_grad(set_to_none=True)
        loss.backward()
        self.g_opt.step()
        logs["g_loss"] = g_loss.item()

        if cfg.g_reg_every > 0 and cfg.path_weight > 0 and self.step_count % cfg.g_reg_every == 0:
            pb = max(1, b // cfg.path_batch_shrink)
            with self._autocast():
                w_plus = make_wplus(g, pb, cfg.style_mixing, self.device, self.fake_classes(pb))
                if not w_plus.requires_grad:  # a codebook's w: the penalty is on the synthesis alone
                    w_plus = w_plus.detach().requires_grad_(True)
                img = g.synthesize(w_plus).float()
            penalty, self.mean_path_length, lengths = g_path_regularize(img, w_plus, self.mean_path_length,
                                                                        cfg.path_decay)
            g.zero_grad(set_to_none=True)
            (cfg.path_weight * cfg.g_reg_every * penalty + 0 * img[0, 0, 0, 0]).backward()
            self.g_opt.step()
            logs.update(path_penalty=penalty.item(), path_length=lengths.mean().item())

        return self._finish_step(logs)

    def _finish_step(self, logs: dict[str, float]) -> dict[str, float]:
        """EMA of G and the counters (a step counts its batch of data images)."""
        cfg, b = self.cfg, self.cfg.batch
        ema_nimg = cfg.ema_kimg * 1000.0
        if cfg.ema_rampup is not None:
            ema_nimg = min(ema_nimg, (self.images + b) * cfg.ema_rampup)
        ema_update(self.g_ema, self.g, 0.5 ** (b / max(ema_nimg, 1e-8)))
        self.step_count += 1
        self.images += b
        self.last = logs
        return logs

    # -- state ----------------------------------------------------------------------------
    def training_meta(self) -> dict[str, Any]:
        return {
            "dataset": DATASET_VERSION,
            "families": self.data.families,
            "images_seen": self.images,
            "steps": self.step_count,
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "started": self.started,
            "run": self.cfg.name,
            "batch": self.cfg.batch,
            "crop": self.cfg.crop_size,
            "r1_gamma": self.cfg.gamma,
            "bf16": self.cfg.bf16,
            "device": self.device.type,
            **({"initialised_from": self.initialised_from} if self.initialised_from else {}),
            **({"family_weights": self.cfg.family_weights} if self.cfg.family_weights else {}),
            **feature_gate_meta(asdict(self.cfg)),
        }

    def state_dict(self) -> dict[str, Any]:
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {
            "format": FORMAT_VERSION,
            "g": self.g.state_dict(),
            "d": self.d.state_dict(),
            "g_ema": self.g_ema.state_dict(),
            "g_optim": self.g_opt.state_dict(),
            "d_optim": self.d_opt.state_dict(),
            "config": self.cfg.gcfg.to_dict(),
            "discriminator_config": self.cfg.dcfg.to_dict(),
            "train_config": asdict(self.cfg),
            "training": self.training_meta(),
            "state": {"step": self.step_count, "images": self.images,
                      "mean_path_length": self.mean_path_length.cpu(), "rng": rng,
                      "data": self.data.state(), "started": self.started,
                      "initialised_from": self.initialised_from},
        }

    def load_state_dict(self, ck: dict[str, Any]) -> None:
        self.g.load_state_dict(ck["g"])
        self.d.load_state_dict(ck["d"])
        self.g_ema.load_state_dict(ck["g_ema"])
        self.g_opt.load_state_dict(ck["g_optim"])
        self.d_opt.load_state_dict(ck["d_optim"])
        st = ck["state"]
        self.step_count = int(st["step"])
        self.images = int(st["images"])
        self.mean_path_length = st["mean_path_length"].to(self.device)
        self.data.load_state(st["data"])
        self.started = st.get("started", self.started)
        self.initialised_from = st.get("initialised_from")
        torch.set_rng_state(st["rng"]["torch"])
        if self.device.type == "cuda" and "cuda" in st["rng"]:
            torch.cuda.set_rng_state_all(st["rng"]["cuda"])

    def init_generator_from(self, path: str | Path) -> None:
        """Start a new run from a committed checkpoint. G_ema always comes from it; G and D too when
        it carries them (`train export` writes both, so a checkout without `runs/` continues with a
        trained discriminator). The image and step counters continue from its metadata; the Adam
        moments are fresh (betas (0, 0.99): the second moments rebuild within ~100 steps)."""
        from ..bundle.export import sha256_file  # the exporter's helper; onnx is imported only here

        ck = torch.load(path, map_location=self.device, weights_only=False)
        gcfg = self.cfg.gcfg
        ck_gcfg = GeneratorConfig(**ck["config"])
        # An unconditional checkpoint may start a conditional run (`conditional_state`).
        widen = gcfg.n_classes > 0 and not ck_gcfg.n_classes
        # ... and one without periodic features a run with them (`fourier_state`).
        add_fourier = gcfg.fourier_freqs > 0 and not ck_gcfg.fourier_freqs
        # ... and one without diagonal features (with or without axis ones) a run with them.
        add_diag = gcfg.fourier_diag > 0 and not ck_gcfg.fourier_diag
        grown = replace(ck_gcfg, classes=gcfg.classes if widen else ck_gcfg.classes)
        if add_fourier:
            grown = replace(grown, fourier_freqs=gcfg.fourier_freqs, fourier_max_res=gcfg.fourier_max_res,
                            fourier_gain=gcfg.fourier_gain)
        if add_diag:
            grown = replace(grown, fourier_diag=gcfg.fourier_diag, fourier_diag_max_res=gcfg.fourier_diag_max_res)
        if grown != gcfg:
            raise SystemExit(f"{path}: generator config {ck['config']} differs from the run's {gcfg.to_dict()}")
        g_state, ema_state = ck.get("g", ck["g_ema"]), ck["g_ema"]
        if widen:
            g_state, ema_state = conditional_state(g_state, gcfg), conditional_state(ema_state, gcfg)
        if add_fourier or add_diag:
            g_state, ema_state = fourier_state(g_state, gcfg), fourier_state(ema_state, gcfg)
        g_state, ema_state = with_class_offset(g_state, gcfg), with_class_offset(ema_state, gcfg)
        self.g_ema.load_state_dict(ema_state)
        self.g.load_state_dict(g_state)
        dcfg = self.cfg.dcfg
        with_d = "d" in ck and "discriminator_config" in ck
        widen_d = False
        if with_d:
            ck_dcfg = DiscriminatorConfig(**ck["discriminator_config"])
            if widen:
                ck_dcfg = replace(ck_dcfg, n_classes=dcfg.n_classes)
            # A wider D (more channels at some resolutions) starts as the trained one (`widen_state`).
            same_but_width = replace(ck_dcfg, channel_base=dcfg.channel_base, channel_max=dcfg.channel_max,
                                     channels_at=dcfg.channels_at) == dcfg
            widen_d = same_but_width and ck_dcfg.widths() != dcfg.widths()
            with_d = same_but_width
        if with_d:
            d_state = {k: v.cpu() for k, v in ck["d"].items()}
            if widen:
                d_state["class_embed"] = torch.zeros_like(self.d.class_embed).cpu()
            if widen_d:
                d_state = widen_state(d_state, ck_dcfg, dcfg, seed=self.cfg.seed)
            self.d.load_state_dict(d_state)
            self.mean_path_length = ck["mean_path_length"].to(self.device)
        meta = ck.get("training", {})
        self.images = int(meta.get("images_seen", 0))
        self.step_count = int(meta.get("steps", 0))
        self.initialised_from = {"file": str(path), "images_seen": self.images, "steps": self.step_count,
                                 "sha256": sha256_file(path),
                                 "parts": ["g_ema"] + (["g", "d"] if with_d else []),
                                 **({"made_conditional": gcfg.classes} if widen else {}),
                                 **({"added_fourier_features": gcfg.fourier_freqs} if add_fourier else {}),
                                 **({"added_diagonal_features": gcfg.fourier_diag} if add_diag else {}),
                                 **({"widened_discriminator": {"from": ck_dcfg.widths(), "to": dcfg.widths()}}
                                    if widen_d else {}),
                                 # The checkpoint's own origin, so the chain of runs stays on record.
                                 **({"parent": meta["initialised_from"]} if meta.get("initialised_from") else {})}

    def generator_checkpoint(self) -> dict[str, Any]:
        """The exporter's format: rosinality key `g_ema`, `config`, `training`."""
        return {"g_ema": {k: v.detach().cpu() for k, v in self.g_ema.state_dict().items()},
                "config": self.cfg.gcfg.to_dict(), "training": self.training_meta()}


def load_generator(path: Path | dict[str, Any]) -> tuple[Generator, dict[str, Any]]:
    """G_ema and the training metadata of a checkpoint file (or of one already loaded)."""
    ck = path if isinstance(path, dict) else torch.load(path, map_location="cpu", weights_only=False)
    cfg = GeneratorConfig(**ck["config"])
    g = Generator(cfg)
    # Snapshots of a conditional run from before the class offset existed (zero offset) load too.
    g.load_state_dict(with_class_offset(ck["g_ema"], cfg))
    return g.eval(), ck.get("training", {})


def atomic_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# samples


@torch.no_grad()
def sample_maps(g: Generator, n: int, seed: int, device: torch.device, truncation: float = 1.0) -> Tensor:
    """n maps from fixed latents and noises (a local generator: the training RNG is untouched); a
    conditional G cycles through its classes."""
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(n, g.style_dim, generator=gen).to(device)
    noises = [torch.randn(n, *s[1:], generator=gen).to(device) for s in g.noise_shapes]
    w = g.mapping(z)
    if truncation < 1.0:
        w = g.mean_latent(2000, seed=seed) + truncation * (w - g.mean_latent(2000, seed=seed))
    return g.synthesize(w[:, None].expand(-1, g.n_latent, -1), noises).float().cpu()


def write_sample_sheet(g: Generator, path: Path, device: torch.device, n: int = 8, seed: int = 1234,
                       title: str | None = None) -> None:
    from .procedural.preview import COLUMNS, material_row, sheet

    classes = g.cfg.classes
    n = max(n, len(classes))  # one row per family at least
    maps = sample_maps(g, n, seed, device).numpy()
    rows = [(title if title is not None and not i else (classes[i % len(classes)] if classes else str(i)),
             material_row(m)) for i, m in enumerate(maps)]
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet(rows, str(path), header=COLUMNS, label_width=56 if classes else 40)


# ---------------------------------------------------------------------------------------------
# the run loop


class Run:
    def __init__(self, cfg: TrainConfig, device: torch.device | None = None) -> None:
        self.cfg = cfg
        self.dir = cfg.path()
        self.trainer = Trainer(cfg, device)
        self.ckpt_path = self.dir / "checkpoint.pt"
        self.log_path = self.dir / "log.jsonl"
        self.stop = False

    def resume_if_possible(self) -> bool:
        if not self.ckpt_path.exists():
            return False
        ck = torch.load(self.ckpt_path, map_location=self.trainer.device, weights_only=False)
        saved = ck["train_config"]
        defaults = asdict(TrainConfig())
        for key in ("generator", "discriminator", "batch", "crop", "seed", "supersample", "families", "conditional"):
            if saved.get(key, defaults[key]) != asdict(self.cfg).get(key):
                raise SystemExit(f"{self.ckpt_path}: config key {key!r} differs from the checkpoint "
                                 f"({saved.get(key)!r} vs {asdict(self.cfg).get(key)!r}); use another run dir")
        self.trainer.load_state_dict(ck)
        return True

    def save(self) -> None:
        t = self.trainer
        atomic_save(t.state_dict(), self.ckpt_path)

    def snapshot(self) -> None:
        t = self.trainer
        atomic_save(t.generator_checkpoint(), self.dir / "snapshots" / f"g_ema_{t.images:09d}.pt")

    def log(self, rec: dict[str, Any]) -> None:
        with open(self.log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def run(self, max_minutes: float | None = None, max_images: int | None = None,
            init_generator: str | None = None) -> None:
        cfg, t = self.cfg, self.trainer
        self.dir.mkdir(parents=True, exist_ok=True)
        resumed = self.resume_if_possible()
        if init_generator and not resumed:
            t.init_generator_from(init_generator)
            print(f"[train] G and G_ema initialised from {init_generator} ({t.images} images)", flush=True)
        (self.dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
        n_g = sum(p.numel() for p in t.g.parameters())
        n_d = sum(p.numel() for p in t.d.parameters())
        print(f"[train] run {self.dir} {'resumed at' if resumed else 'new,'} step {t.step_count}, "
              f"{t.images} images; G {n_g / 1e6:.2f}M params, D {n_d / 1e6:.2f}M, device {t.device}, "
              f"threads {torch.get_num_threads()}, bf16 {cfg.bf16}, r1 gamma {cfg.gamma:.3g}", flush=True)
        self.log({"event": "resume" if resumed else "start", "step": t.step_count, "images": t.images,
                  "g_params": n_g, "d_params": n_d, "time": time.time()})
        if not resumed:
            self.snapshot()  # at 0 images: the random-init generator, for the report
            write_sample_sheet(t.g_ema, self.dir / "samples" / f"step_{t.step_count:07d}.png", t.device)
        max_images = max_images if max_images is not None else cfg.max_images
        start = time.time()
        last_ckpt = time.time()
        interval_t, interval_imgs = time.time(), 0
        next_snapshot = (t.images // cfg.snapshot_every_images + 1) * cfg.snapshot_every_images
        acc: dict[str, list[float]] = {}
        while not self.stop:
            if max_images is not None and t.images >= max_images:
                break
            if max_minutes is not None and time.time() - start > max_minutes * 60:
                break
            logs = t.step()
            interval_imgs += cfg.batch
            for k, v in logs.items():
                acc.setdefault(k, []).append(v)
            if not all(math.isfinite(v) for v in logs.values()):
                self.log({"event": "non-finite", "step": t.step_count, **logs})
                raise FloatingPointError(f"non-finite loss at step {t.step_count}: {logs}")
            if t.step_count % cfg.log_every_steps == 0:
                now = time.time()
                rec = {"step": t.step_count, "images": t.images, "time": now,
                       "images_per_s": interval_imgs / max(now - interval_t, 1e-9),
                       **{k: float(np.mean(v)) for k, v in acc.items()}}
                self.log(rec)
                print("[train] " + " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                            for k, v in rec.items() if k != "time"), flush=True)
                acc = {}
                interval_t, interval_imgs = now, 0
            if cfg.sample_every_steps and t.step_count % cfg.sample_every_steps == 0:
                write_sample_sheet(t.g_ema, self.dir / "samples" / f"step_{t.step_count:07d}.png", t.device)
            if t.images >= next_snapshot:
                self.snapshot()
                next_snapshot += cfg.snapshot_every_images
            due_steps = cfg.checkpoint_every_steps and t.step_count % cfg.checkpoint_every_steps == 0
            if due_steps or time.time() - last_ckpt > cfg.checkpoint_every_minutes * 60:
                self.save()
                last_ckpt = time.time()
        self.save()
        self.snapshot()
        write_sample_sheet(t.g_ema, self.dir / "samples" / f"step_{t.step_count:07d}.png", t.device)
        self.log({"event": "stop", "step": t.step_count, "images": t.images, "time": time.time()})
        print(f"[train] stopped at step {t.step_count}, {t.images} images; checkpoint {self.ckpt_path}",
              flush=True)


def feature_gate_meta(train_config: dict[str, Any]) -> dict[str, Any]:
    """What a manifest should say about the per-family gate on the periodic features."""
    penalty = train_config.get("feature_penalty", 0.0)
    if not penalty:
        return {}
    fams = train_config.get("feature_families")
    return {"feature_penalty": penalty, "feature_families": list(LAYOUT_FAMILIES if fams is None else fams)}


def export_generator(run_dir: Path, out: Path) -> dict[str, Any]:
    """Write the committed checkpoint from a run's checkpoint: the exporter's part (g_ema, config,
    training) plus G, D and the mean path length, so that a new run can continue from it
    (`--init-generator`). The Adam moments stay in runs/ (they would more than double the size)."""
    ck = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    small = {k: ck[k] for k in ("g_ema", "config", "training", "g", "d", "discriminator_config")}
    # From the run's config, so that every export names the gate.
    small["training"] = {**small["training"], **feature_gate_meta(ck["train_config"])}
    small["mean_path_length"] = ck["state"]["mean_path_length"]
    atomic_save(small, out)
    return small["training"]


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "export":
        ap = argparse.ArgumentParser(prog="python -m mattransfer.training.train export")
        ap.add_argument("--run", required=True, help="run directory holding checkpoint.pt")
        ap.add_argument("--out", required=True)
        a = ap.parse_args(argv[1:])
        meta = export_generator(Path(a.run), Path(a.out))
        print(f"wrote {a.out}: {json.dumps(meta)}")
        return
    ap = argparse.ArgumentParser(prog="python -m mattransfer.training.train")
    ap.add_argument("--config", required=True)
    ap.add_argument("--run-dir", help="override runs/<name>")
    ap.add_argument("--max-minutes", type=float)
    ap.add_argument("--max-images", type=int)
    ap.add_argument("--threads", type=int, help="torch threads (default: the config's)")
    ap.add_argument("--bf16", choices=["on", "off"], help="override the config's bf16 autocast")
    ap.add_argument("--init-generator", help="new run only: start G and G_ema from this g_ema checkpoint "
                    "(e.g. checkpoints/cpu64.pt)")
    a = ap.parse_args(argv)
    cfg = TrainConfig.load(a.config)
    if a.run_dir:
        cfg.run_dir = a.run_dir
    if a.bf16:
        cfg.bf16 = a.bf16 == "on"
    torch.set_num_threads(a.threads or cfg.threads)
    run = Run(cfg)

    def _stop(signum, frame):  # finish the step, checkpoint, exit
        run.stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    run.run(a.max_minutes, a.max_images, a.init_generator)


if __name__ == "__main__":
    main()
