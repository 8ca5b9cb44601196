"""The trainer: one step runs with finite losses, checkpoints resume bit-identically, and the
exported checkpoint loads into the bundle's generator."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mattransfer.bundle.generator import Generator, GeneratorConfig, load_rosinality
from mattransfer.training.discriminator import Discriminator, DiscriminatorConfig, widen_state
from mattransfer.training.train import Run, TrainConfig, Trainer, export_generator, tiled_crop

MODELS = Path(__file__).resolve().parents[1]


def tiny_config(tmp_path: Path, **kw) -> TrainConfig:
    base = dict(name="tiny", generator=dict(resolution=16, style_dim=32, n_mlp=2, channel_base=256,
                                            channel_max=32),
                discriminator=dict(channel_base=256, channel_max=32), batch=4, d_reg_every=2,
                g_reg_every=2, sample_every_steps=0, snapshot_every_images=10 ** 9, log_every_steps=1,
                supersample=1, run_dir=str(tmp_path / "run"))
    base.update(kw)
    return TrainConfig(**base)


def params_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def run_and_resume(cfg: TrainConfig, before: int = 2, after: int = 2) -> tuple["Run", "Run"]:
    """Run a: `before` steps, a checkpoint, `after` more. Run b: resumed from that checkpoint,
    the same `after` steps. An exact resume leaves a and b equal."""
    a = Run(cfg)
    a.dir.mkdir(parents=True)
    for _ in range(before):
        a.trainer.step()
    a.save()
    for _ in range(after):
        a.trainer.step()
    b = Run(cfg)
    assert b.resume_if_possible()
    for _ in range(after):
        b.trainer.step()
    return a, b


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("bf16", [False, True])
def test_one_step_finite(tmp_path, bf16):
    t = Trainer(tiny_config(tmp_path, bf16=bf16))
    before = [p.detach().clone() for p in t.g.parameters()]
    logs = t.step()  # step 0 runs both regularisers too
    assert {"d_loss", "g_loss", "r1", "path_penalty"} <= set(logs)
    assert all(torch.isfinite(torch.tensor(v)) for v in logs.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, t.g.parameters()))
    assert t.images == 4 and t.step_count == 1


def test_checkpoint_resume_is_bit_identical(tmp_path):
    cfg = tiny_config(tmp_path)
    # Uninterrupted: 5 steps.
    a = Run(cfg)
    a.dir.mkdir(parents=True)
    for _ in range(3):
        a.trainer.step()
    a.save()
    logs_a = [a.trainer.step() for _ in range(2)]  # includes a regularisation step
    # Restarted from the file in a fresh process-like state (different global RNG state).
    torch.manual_seed(12345)
    b = Run(cfg)
    assert b.resume_if_possible()
    assert b.trainer.step_count == 3 and b.trainer.images == 12
    logs_b = [b.trainer.step() for _ in range(2)]
    assert logs_a == logs_b
    for m in ("g", "d", "g_ema"):
        assert params_equal(getattr(a.trainer, m), getattr(b.trainer, m)), m
    assert torch.equal(a.trainer.mean_path_length, b.trainer.mean_path_length)


def test_run_cli_writes_logs_samples_and_exports(tmp_path):
    cfg = tiny_config(tmp_path, sample_every_steps=2, snapshot_every_images=8)
    Run(cfg).run(max_images=12)
    run_dir = Path(cfg.run_dir)
    lines = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]
    assert lines[0]["event"] == "start" and lines[-1]["event"] == "stop"
    assert any("d_loss" in x for x in lines)
    assert list((run_dir / "samples").glob("step_*.png"))
    snaps = sorted((run_dir / "snapshots").glob("g_ema_*.pt"))
    assert snaps[0].name == "g_ema_000000000.pt" and len(snaps) >= 2
    # Continuing the same run picks up where it stopped.
    Run(cfg).run(max_images=20)
    lines = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [x for x in lines if x.get("event") == "resume"][0]["images"] == 12
    # Export: rosinality format the exporter reads (g_ema + config + training metadata).
    out = tmp_path / "g.pt"
    meta = export_generator(run_dir, out)
    assert meta["images_seen"] == 20 and meta["dataset"].startswith("procedural-")
    ck = torch.load(out, weights_only=False)
    g = Generator(GeneratorConfig(**ck["config"]))
    load_rosinality(g, str(out))
    with torch.no_grad():
        y = g(torch.randn(2, g.style_dim))
    assert y.shape == (2, 9, 16, 16) and y.abs().max() <= 1


def test_tiled_crop_wraps_and_is_differentiable():
    x = torch.arange(2 * 1 * 8 * 8, dtype=torch.float32).reshape(2, 1, 8, 8).requires_grad_(True)
    y = tiled_crop(x, 8)
    for i in range(2):  # a full-size crop of the 2x2 tiling is a circular shift
        assert any(torch.equal(y[i], torch.roll(x[i], (dy, dx), (1, 2)))
                   for dy in range(8) for dx in range(8))
    y.sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))
    assert tiled_crop(x, 4).shape == (2, 1, 4, 4)


def test_discriminator_shapes():
    d = Discriminator(DiscriminatorConfig(resolution=32, channel_base=256, channel_max=32))
    assert d(torch.randn(5, 9, 32, 32)).shape == (5, 1)


@pytest.mark.parametrize("name", sorted(p.name for p in (MODELS / "configs").glob("train_*.json")))
def test_shipped_configs_parse(name):
    cfg = TrainConfig.load(MODELS / "configs" / name)
    assert cfg.gcfg.resolution in (64, 128) and cfg.crop_size <= cfg.gcfg.resolution
    Discriminator(cfg.dcfg)  # builds


def test_new_run_from_committed_generator(tmp_path):
    cfg = tiny_config(tmp_path)
    Run(cfg).run(max_images=8)
    ckpt = tmp_path / "g.pt"
    export_generator(Path(cfg.run_dir), ckpt)
    cfg2 = tiny_config(tmp_path, run_dir=str(tmp_path / "run2"))
    r = Run(cfg2)
    r.run(max_images=12, init_generator=str(ckpt))
    ck = torch.load(Path(cfg2.run_dir) / "checkpoint.pt", weights_only=False)
    meta = ck["training"]
    assert meta["images_seen"] == 12 and meta["initialised_from"]["images_seen"] == 8
    assert meta["initialised_from"]["parts"] == ["g_ema", "g", "d"]
    # A run from that run's export keeps the chain on record.
    ckpt2 = tmp_path / "g2.pt"
    export_generator(Path(cfg2.run_dir), ckpt2)
    t = Trainer(tiny_config(tmp_path, run_dir=str(tmp_path / "run3")))
    t.init_generator_from(ckpt2)
    assert t.initialised_from["images_seen"] == 12 and t.initialised_from["parent"]["images_seen"] == 8


def test_committed_checkpoint_carries_g_and_d(tmp_path):
    """A new run from the committed checkpoint starts from the trained D and G, not a fresh D."""
    cfg = tiny_config(tmp_path)
    Run(cfg).run(max_images=8)
    ckpt = tmp_path / "g.pt"
    export_generator(Path(cfg.run_dir), ckpt)
    full = torch.load(Path(cfg.run_dir) / "checkpoint.pt", weights_only=False)
    t = Trainer(tiny_config(tmp_path, run_dir=str(tmp_path / "run2"), seed=5))
    t.init_generator_from(ckpt)
    for name, module in (("g", t.g), ("d", t.d), ("g_ema", t.g_ema)):
        assert all(torch.equal(v, full[name][k]) for k, v in module.state_dict().items()), name
    assert torch.equal(t.mean_path_length, full["state"]["mean_path_length"])
    # An exporter-only checkpoint (g_ema alone, e.g. a MaterialGAN one) still initialises G from g_ema.
    small = tmp_path / "small.pt"
    torch.save({k: full[k] for k in ("g_ema", "config", "training")}, small)
    t2 = Trainer(tiny_config(tmp_path, run_dir=str(tmp_path / "run3"), seed=5))
    t2.init_generator_from(small)
    assert params_equal(t2.g, t2.g_ema) and t2.initialised_from["parts"] == ["g_ema"]
    assert not all(torch.equal(v, full["d"][k]) for k, v in t2.d.state_dict().items())


def test_report_metrics_separate_distributions():
    from mattransfer.evaluation.report import procedural, seam_stats, swd_report

    real = procedural(24, 32, seed=1)
    real2 = procedural(24, 32, seed=2)
    noise = torch.rand(24, 9, 32, 32) * 2 - 1
    floor = swd_report(real2, real, per_image=16)["all"]["mean"]
    far = swd_report(noise, real, per_image=16)["all"]["mean"]
    assert far > 3 * floor
    assert abs(seam_stats(real)["seam_ratio"] - 1) < 0.5
    r = torch.linspace(-0.5, 0.5, 32)
    ramp = (r[:, None] + r[None, :]).expand(4, 9, 32, 32).contiguous()
    assert seam_stats(ramp)["seam_ratio"] > 10


def test_conditional_state_starts_as_the_unconditional_generator():
    """With embed_gain 0 the widened mapping computes the same w for every class; the zero class
    embedding of the projection D adds nothing: a trained run continues where it was."""
    from mattransfer.bundle.generator import conditional_state

    torch.manual_seed(0)
    cfg = GeneratorConfig(resolution=16, style_dim=32, n_mlp=2, channel_base=256, channel_max=32)
    g = Generator(cfg).eval()
    ccfg = GeneratorConfig(**{**cfg.to_dict(), "classes": ["a", "b", "c"]})
    gc = Generator(ccfg).eval()
    gc.load_state_dict(conditional_state(g.state_dict(), ccfg, embed_gain=0.0))
    z = torch.randn(6, 32)
    with torch.no_grad():
        w = g.mapping(z)
        for k in range(3):
            torch.testing.assert_close(gc.mapping(z, torch.full((6,), k)), w, rtol=1e-5, atol=1e-6)
        gc.load_state_dict(conditional_state(g.state_dict(), ccfg))  # the default gain: classes differ
        zero, one = torch.zeros(6, dtype=torch.long), torch.ones(6, dtype=torch.long)
        assert (gc.mapping(z, zero) - gc.mapping(z, one)).abs().max() > 1e-3
    d = Discriminator(DiscriminatorConfig(resolution=16, channel_base=256, channel_max=32))
    dc = Discriminator(DiscriminatorConfig(resolution=16, channel_base=256, channel_max=32, n_classes=3))
    dc.load_state_dict({**d.state_dict(), "class_embed": torch.zeros(3, 32)})
    x = torch.randn(4, 9, 16, 16)
    torch.testing.assert_close(dc(x, torch.tensor([0, 1, 2, 0])), d(x))
    with pytest.raises(ValueError, match="class"):
        dc(x)


def test_conditional_run_from_an_unconditional_checkpoint(tmp_path):
    """The committed unconditional prior starts a family-conditional run; its classes are the data's
    families, G learns a class embedding, D a projection, and the run resumes bit-identically."""
    cfg = tiny_config(tmp_path)
    Run(cfg).run(max_images=8)
    ckpt = tmp_path / "g.pt"
    export_generator(Path(cfg.run_dir), ckpt)
    ccfg = tiny_config(tmp_path, run_dir=str(tmp_path / "cond"), conditional=True)
    r = Run(ccfg)
    r.run(max_images=24, init_generator=str(ckpt))
    t = r.trainer
    assert t.g.cfg.classes == t.data.families and len(t.data.families) == 14
    assert t.initialised_from["parts"] == ["g_ema", "g", "d"]
    assert t.initialised_from["made_conditional"] == t.data.families
    assert t.d.class_embed.abs().sum() > 0  # the projection learned from the labels
    # Exact resume of the conditional run.
    a = Run(ccfg)
    assert a.resume_if_possible()
    logs_a = [a.trainer.step() for _ in range(2)]
    torch.manual_seed(999)
    b = Run(ccfg)
    assert b.resume_if_possible()
    assert [b.trainer.step() for _ in range(2)] == logs_a
    # The exported checkpoint is a conditional generator the bundle exporter loads.
    out = tmp_path / "gc.pt"
    export_generator(Path(ccfg.run_dir), out)
    g = Generator(GeneratorConfig(**torch.load(out, weights_only=False)["config"]))
    load_rosinality(g, str(out))
    assert g.cfg.classes == t.data.families and g.mean_latent(100).shape == (1, 32)
    # A conditional run refuses to resume as an unconditional one.
    with pytest.raises(SystemExit, match="conditional"):
        Run(tiny_config(tmp_path, run_dir=str(tmp_path / "cond"))).resume_if_possible()


def test_run_with_periodic_features_from_a_checkpoint_without_them(tmp_path):
    """A trained prior grows periodic coordinate features: the run starts as the checkpoint's
    generator (zero weights on the features), the feature weights learn, and the exported
    generator loads in the bundle exporter with the features in its config."""
    cfg = tiny_config(tmp_path)
    Run(cfg).run(max_images=8)
    ckpt = tmp_path / "g.pt"
    export_generator(Path(cfg.run_dir), ckpt)
    gen = dict(cfg.generator, fourier_freqs=3)
    fcfg = tiny_config(tmp_path, run_dir=str(tmp_path / "four"), generator=gen)
    r = Run(fcfg)
    r.run(max_images=0, init_generator=str(ckpt))
    g0 = Generator(GeneratorConfig(**torch.load(ckpt, weights_only=False)["config"])).eval()
    load_rosinality(g0, str(ckpt))
    w = torch.randn(2, g0.n_latent, 32)
    noises = [torch.randn(2, *s[1:]) for s in g0.noise_shapes]
    with torch.no_grad():
        torch.testing.assert_close(r.trainer.g_ema.synthesize(w, noises), g0.synthesize(w, noises),
                                   rtol=1e-4, atol=1e-5)
    assert r.trainer.initialised_from["added_fourier_features"] == 3
    r.run(max_images=16)
    n_in = cfg.gcfg.channels(8)
    assert r.trainer.g.convs[1].conv.weight[:, :, n_in:].abs().sum() > 0  # the feature weights learn
    out = tmp_path / "gf.pt"
    export_generator(Path(fcfg.run_dir), out)
    gf = Generator(GeneratorConfig(**torch.load(out, weights_only=False)["config"]))
    load_rosinality(gf, str(out))
    assert gf.cfg.fourier_freqs == 3
    # ... and a prior with axis features grows diagonal ones, again as the same function.
    dcfg = tiny_config(tmp_path, run_dir=str(tmp_path / "diag"), generator=dict(gen, fourier_diag=2))
    rd = Run(dcfg)
    rd.run(max_images=0, init_generator=str(out))
    assert rd.trainer.initialised_from["added_diagonal_features"] == 2
    with torch.no_grad():
        torch.testing.assert_close(rd.trainer.g_ema.synthesize(w, noises), gf.eval().synthesize(w, noises),
                                   rtol=1e-4, atol=1e-5)


def test_report_of_a_conditional_prior_scores_every_family(tmp_path):
    """The report's per-family section: every class against every family, and the sheet."""
    from mattransfer.evaluation import report

    cfg = tiny_config(tmp_path, conditional=True, generator=dict(resolution=32, style_dim=32, n_mlp=2,
                                                                  channel_base=256, channel_max=32))
    Run(cfg).run(max_images=4)
    out = tmp_path / "rep"
    report.main(["--run", cfg.run_dir, "--n", "8", "--curve-n", "8", "--family-n", "4", "--out", str(out)])
    r = json.loads((out / "report.json").read_text())
    pf = r["per_family"]
    assert len(pf["families"]) == 14 and 0 <= pf["own_is_nearest"] <= 14
    assert all(set(v["swd_to"]) == set(pf["families"]) and v["floor"] > 0 for v in pf["families"].values())
    # A generator of 4 images has not learned the families' layouts: its spectra are further from
    # the data's than a second procedural set is.
    assert sum(v["spectrum"] > v["spectrum_floor"] > 0 for v in pf["families"].values()) >= 12
    assert all(set(v["diversity"]) == {"albedo", "normal", "rough_spec"} and
               all(np.isfinite(x) and x >= 0 for x in v["diversity"].values()) for v in pf["families"].values())
    assert (out / "samples_by_family.png").exists() and "Per family" in (out / "report.md").read_text()


def test_class_offset_separates_classes_fast(tmp_path):
    """The per-class w offset learns at the full rate: after a few steps the classes' mean w differ
    by more than the slow mapping alone moves them; an offset-less conditional state loads."""
    from mattransfer.bundle.generator import with_class_offset

    cfg = tiny_config(tmp_path, conditional=True, lr=0.01)
    t = Trainer(cfg)
    assert torch.equal(t.g.class_offset, torch.zeros_like(t.g.class_offset))
    for _ in range(6):
        t.step()
    assert t.g.class_offset.abs().max() > 1e-2
    state = {k: v for k, v in t.g.state_dict().items() if k != "class_offset"}
    g = Generator(t.g.cfg)
    g.load_state_dict(with_class_offset(state, t.g.cfg))
    assert torch.equal(g.class_offset, torch.zeros_like(g.class_offset))
    # The report's curve loads such snapshots (the sixth session's first 17k conditional images).
    from mattransfer.training.train import load_generator

    torch.save({"g_ema": state, "config": t.g.cfg.to_dict()}, tmp_path / "old.pt")
    assert torch.equal(load_generator(tmp_path / "old.pt")[0].class_offset, g.class_offset)


def test_swd_of_one_family_needs_the_mixed_statistics():
    """A plaster set's fine specular is flat, so its own statistics make any other set
    astronomically far; normalised with the statistics of every family's maps, plaster vs metal is
    an ordinary distance and larger than plaster vs plaster."""
    from mattransfer.evaluation.report import descriptor_stats, procedural, swd_report

    plaster, plaster2 = procedural(8, 32, 1, ["plaster"]), procedural(8, 32, 2, ["plaster"])
    from mattransfer.training.procedural import FAMILIES

    metal = procedural(8, 32, 3, ["metal"])
    mixed = descriptor_stats(torch.cat([procedural(2, 32, 4 + k, [f]) for k, f in enumerate(FAMILIES)]))
    own = swd_report(metal, plaster, per_image=16)["all"]["mean"]
    far = swd_report(metal, plaster, per_image=16, norm=mixed)["all"]["mean"]
    near = swd_report(plaster2, plaster, per_image=16, norm=mixed)["all"]["mean"]
    assert own > 1e5 and near < far < 1e5


def test_feature_penalty_turns_periodic_features_off_for_irregular_families(tmp_path):
    """With the penalty, the feature modulation of the families without a regular layout falls
    far below where the same run without the penalty leaves it, and below the layout families'
    (which only share parameters with them); the training meta names the gated families."""
    gen = dict(resolution=16, style_dim=32, n_mlp=2, channel_base=256, channel_max=32, fourier_freqs=3)
    names = TrainConfig().family_names
    c = torch.arange(len(names))
    on = torch.tensor([n in ("bricks", "tiles") for n in names])

    def use(g: Generator) -> torch.Tensor:
        with torch.no_grad():
            w = g.mapping(torch.randn(len(names), 32, generator=torch.Generator().manual_seed(0)), c)
            return g.feature_styles(w[:, None].expand(-1, g.n_latent, -1)).pow(2).mean(1)

    ends, logs = [], {}
    for penalty in (0.0, 10.0):
        t = Trainer(tiny_config(tmp_path, conditional=True, generator=gen, lr=0.02, feature_penalty=penalty,
                                feature_families=["bricks", "tiles"]))
        for _ in range(120):
            logs.update(t.step())
        ends.append(use(t.g))
    free, pen = ends
    assert {"feature_use_off", "feature_use_on"} <= set(logs)
    assert t.training_meta()["feature_families"] == ["bricks", "tiles"]  # the manifest says so
    assert pen[~on].mean() < 0.5 * free[~on].mean()  # measured: 0.39
    assert pen[on].mean() > 1.5 * pen[~on].mean()  # measured: 2.0
    with pytest.raises(ValueError, match="not families"):
        Trainer(tiny_config(tmp_path, conditional=True, generator=gen, feature_penalty=1.0,
                            feature_families=["bricks", "chalk"]))


def _perturbed(d: Discriminator, seed: int) -> Discriminator:
    """A D with non-trivial biases and class vectors, as a trained one has."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in d.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
    return d


def test_widened_discriminator_is_the_same_function():
    """`widen_state` gives a wider D the trained D's function; the new channels then learn."""
    old = DiscriminatorConfig(resolution=16, channel_base=256, channel_max=32, n_classes=3)
    new = DiscriminatorConfig(resolution=16, channel_base=256, channel_max=32, n_classes=3,
                              channels_at={"8": 48, "16": 40})
    assert old.widths() == [32, 32, 16] and new.widths() == [32, 48, 40]
    d0 = _perturbed(Discriminator(old), 0).eval()
    d1 = Discriminator(new)
    d1.load_state_dict(widen_state(d0.state_dict(), old, new))
    x, c = torch.randn(8, 9, 16, 16), torch.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    with torch.no_grad():
        torch.testing.assert_close(d1(x, c), d0(x, c), rtol=1e-5, atol=1e-5)
    # The new channels are live: they carry features, and their outgoing weights get gradients.
    d1(x, c).sum().backward()
    new_cols = d1.blocks[1].conv1.weight.grad[:, 32:]
    assert new_cols.abs().sum() > 0
    assert d1.blocks[0].conv2.weight[32:].abs().sum() > 0  # new rows drawn as a fresh layer's
    with pytest.raises(ValueError, match="narrow"):
        widen_state(d1.state_dict(), new, old)
    with pytest.raises(ValueError, match="4x4"):
        widen_state(d0.state_dict(), old, DiscriminatorConfig(resolution=16, channel_base=256, channel_max=32,
                                                              n_classes=3, channels_at={"4": 40}))


def test_run_with_a_wider_discriminator_from_a_checkpoint(tmp_path):
    """A new run with a wider D continues the committed checkpoint's trained D as the same function."""
    cfg = tiny_config(tmp_path, conditional=True)
    Run(cfg).run(max_images=8)
    ckpt = tmp_path / "g.pt"
    export_generator(Path(cfg.run_dir), ckpt)
    wide = tiny_config(tmp_path, conditional=True, run_dir=str(tmp_path / "wide"),
                       discriminator=dict(cfg.discriminator, channels_at={"8": 48}))
    t = Trainer(wide)
    t.init_generator_from(ckpt)
    assert t.initialised_from["parts"] == ["g_ema", "g", "d"]
    assert t.initialised_from["widened_discriminator"] == {"from": [32, 32, 16], "to": [32, 48, 16]}
    full = torch.load(ckpt, weights_only=False)
    d0 = Discriminator(DiscriminatorConfig(**full["discriminator_config"]))
    d0.load_state_dict(full["d"])
    x, c = torch.randn(4, 9, 16, 16), torch.tensor([0, 3, 7, 13])
    with torch.no_grad():
        torch.testing.assert_close(t.d(x, c), d0(x, c), rtol=1e-5, atol=1e-5)
    logs = t.step()
    assert np.isfinite(logs["d_loss"]) and np.isfinite(logs["g_loss"])


def test_family_weights_shift_real_and_fake_batches(tmp_path):
    """`family_weights` draws the weighted families more often, in the data and in the fakes alike."""
    t = Trainer(tiny_config(tmp_path, conditional=True, family_weights={"bricks": 13.0}))
    assert t.data.families[0] == "bricks" and abs(t.cfg.family_probs[0] - 0.5) < 1e-9
    fake = torch.cat([t.fake_classes(4) for _ in range(100)])
    assert 0.4 < (fake == 0).float().mean() < 0.6
    _, labels = t.data.next_labeled(120)
    assert 0.35 < (labels == 0).mean() < 0.65
    assert t.training_meta()["family_weights"] == {"bricks": 13.0}
    with pytest.raises(ValueError, match="not families"):
        _ = tiny_config(tmp_path, family_weights={"lava": 2.0}).family_probs

