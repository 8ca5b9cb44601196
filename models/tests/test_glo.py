"""GLO training of the synthesis network: the fixed set is redrawn the same, a run lowers its L1,
resumes exactly, stops at its step limit with a checkpoint, and exports a generator checkpoint
that the report's loader reads, with the codes."""
from __future__ import annotations

import torch

from mattransfer.training import glo
from mattransfer.training.train import Run, export_generator, load_generator

from test_train import one_thread, params_equal, tiny_config  # noqa: F401 (one_thread: autouse fixture)


def tiny_glo(tmp_path, **kw) -> glo.GloConfig:
    ck = tmp_path / "g.pt"
    if not ck.exists():
        cfg = tiny_config(tmp_path, conditional=True)
        Run(cfg).run(max_images=4)
        export_generator(tmp_path / "run", ck)
    base = dict(name="tinyglo", init=str(ck), families=["bricks", "tiles"], per_family=4, batch=4,
                supersample=1, threads=1, sheet_every_steps=0, log_every_steps=5, run_dir=str(tmp_path / "glo"))
    base.update(kw)
    return glo.GloConfig(**base)


def test_the_set_is_the_same_each_time_and_labelled_by_class():
    classes = ["stone", "bricks", "tiles"]
    x1, c1 = glo.glo_set(["bricks", "tiles"], 3, 16, seed=7, supersample=1, classes=classes)
    x2, c2 = glo.glo_set(["bricks", "tiles"], 3, 16, seed=7, supersample=1, classes=classes)
    assert x1.shape == (6, 9, 16, 16) and torch.equal(x1, x2)
    assert c1.tolist() == [1, 1, 1, 2, 2, 2] and torch.equal(c1, c2)


def test_run_lowers_l1_resumes_exactly_and_exports(tmp_path):
    cfg = tiny_glo(tmp_path)
    r = glo.GloRun(cfg)
    every = torch.arange(r.fit.x.shape[0])
    start = r.fit.l1(every)
    r.run(max_steps=40)
    assert r.fit.l1(every) < 0.8 * start
    assert (r.dir / "checkpoint.pt").exists() and list((r.dir / "sheets").glob("step_*.png"))
    # Exact resume: 3 more steps from the checkpoint equal 3 more steps of the same run.
    for _ in range(3):
        r.one_step()
    b = glo.GloRun(cfg)
    assert b.resume_if_possible() and b.step_count == 40
    for _ in range(3):
        b.one_step()
    assert params_equal(r.fit.g, b.fit.g) and torch.equal(r.fit.codes, b.fit.codes)
    # A resume with other step sizes uses them (Adam's state_dict would restore the saved ones).
    c = glo.GloRun(glo.GloConfig(**{**cfg.__dict__, "lr": 0.001, "betas": (0.9, 0.99), "code_lr": 0.05}))
    assert c.resume_if_possible()
    assert c.fit.opt_g.param_groups[0]["lr"] == 0.001 and c.fit.opt_g.param_groups[0]["betas"] == (0.9, 0.99)
    assert c.fit.opt_c.param_groups[0]["lr"] == 0.05
    out = tmp_path / "glo.pt"
    meta = b.export(out)
    assert meta["glo"]["steps"] == 43 and meta["glo"]["tiles"] == 8 and meta["glo"]["tile_draws"] == 43 * 4
    g, training = load_generator(out)
    assert params_equal(g, b.fit.g) and training["glo"]["codes"] == "w"
    saved = torch.load(out, weights_only=False)
    assert saved["glo_codes"].shape == (8, 32) and saved["glo_classes"].tolist()[:4] == [0, 0, 0, 0]
    # The init's adversarial count and discriminator are carried (an adversarial fine-tune starts from them).
    init = torch.load(cfg.init, weights_only=False)
    assert training["images_seen"] == init["training"]["images_seen"]
    assert training["initialised_from"]["file"] == cfg.init and "mapping_fit" not in training["glo"]
    assert all(torch.equal(saved["d"][k], init["d"][k]) for k in init["d"])
    # With the mapping fit: only the mapping moved, the run's own G did not.
    fitted = b.export(tmp_path / "glo_m.pt", mapping_steps=20)
    gm, _ = load_generator(tmp_path / "glo_m.pt")
    moved = {k for k, v in gm.state_dict().items() if not torch.equal(v, g.state_dict()[k])}
    assert moved and all(k.startswith(glo.MAPPING_PREFIXES) for k in moved)
    assert params_equal(g, b.fit.g) and fitted["glo"]["mapping_fit"]["steps"] == 20
    # A new fit of the same set from that export starts from its codes; another set does not.
    again = glo.GloRun(tiny_glo(tmp_path, init=str(out), run_dir=str(tmp_path / "again")))
    assert again.codes_from == str(out) and torch.equal(again.fit.codes, b.fit.codes)
    other = glo.GloRun(tiny_glo(tmp_path, init=str(out), seed=1, run_dir=str(tmp_path / "other")))
    assert other.codes_from is None and not torch.equal(other.fit.codes, b.fit.codes)


def test_class_swd_is_zero_on_the_codes_and_pairs_repeats():
    codes = torch.randn(6, 5)
    cc = torch.tensor([0, 0, 0, 1, 1, 1])
    dirs = torch.nn.functional.normalize(torch.randn(5, 16), dim=0)
    # Each code twice, shuffled within its class: the same distribution.
    w = torch.cat([codes[:3][torch.randperm(3)].repeat(2, 1), codes[3:][torch.randperm(3)].repeat(2, 1)])
    wc = torch.tensor([0] * 6 + [1] * 6)
    assert float(glo.class_swd(w, wc, codes, cc, dirs)) < 1e-10
    assert float(glo.class_swd(w + 1.0, wc, codes, cc, dirs)) > 0.1
    # Swapping the classes' codes is a distance too: each class is matched to its own codes.
    assert float(glo.class_swd(w, 1 - wc, codes, cc, dirs)) > 0.1


def test_fit_mapping_moves_each_family_to_its_codes_and_only_the_mapping(tmp_path):
    cfg = tiny_glo(tmp_path)
    g, _ = load_generator(cfg.init)
    before = {k: v.clone() for k, v in g.state_dict().items()}
    gen = torch.Generator().manual_seed(0)
    # Two tight clusters far from where the mapping draws: family 0 at +2, family 1 at -2.
    codes = torch.cat([2 + 0.1 * torch.randn(8, 32, generator=gen), -2 + 0.1 * torch.randn(8, 32, generator=gen)])
    cc = torch.tensor([0] * 8 + [1] * 8)
    out = glo.fit_mapping(g, codes, cc, steps=300, lr=0.01)
    assert out["swd_relative_after"] < 0.3 * out["swd_relative_before"]
    moved = {k for k, v in g.state_dict().items() if not torch.equal(v, before[k])}
    assert moved and all(k.startswith(glo.MAPPING_PREFIXES) for k in moved)
    with torch.no_grad():
        w = g.mapping(torch.randn(64, 32), torch.tensor([0] * 32 + [1] * 32))
    assert float(w[:32].mean()) > 1.0 and float(w[32:].mean()) < -1.0
    try:
        glo.fit_mapping(g, codes[:, None].repeat(1, 3, 1), cc, steps=1)
    except ValueError as e:
        assert "W+" in str(e)
    else:
        raise AssertionError("W+ codes must be refused")


def test_cli_trains_stops_and_exports(tmp_path):
    cfg = tiny_glo(tmp_path, codes="w_plus")
    path = tmp_path / "glo.json"
    import json
    from dataclasses import asdict

    path.write_text(json.dumps(asdict(cfg)))
    glo.main(["--config", str(path), "--max-steps", "3"])
    glo.main(["export", "--run", cfg.run_dir, "--out", str(tmp_path / "e.pt"), "--mapping-steps", "5"])
    saved = torch.load(tmp_path / "e.pt", weights_only=False)
    assert saved["training"]["glo"]["steps"] == 3 and saved["glo_codes"].dim() == 3
    assert "mapping_fit" not in saved["training"]["glo"]  # W+ codes: the mapping cannot draw them


def test_zero_noise_freezes_the_noise_strengths_and_export_can_restore_them(tmp_path):
    cfg = tiny_glo(tmp_path, noise="zero")
    r = glo.GloRun(cfg)
    noise = lambda g: {k: v.clone() for k, v in g.state_dict().items() if k.endswith("noise.weight")}  # noqa: E731
    start, start_all = noise(r.fit.g), {k: v.clone() for k, v in r.fit.g.state_dict().items()}
    r.run(max_steps=5)
    assert all(torch.equal(v, start[k]) for k, v in noise(r.fit.g).items())
    assert any(not torch.equal(v, start_all[k]) for k, v in r.fit.g.state_dict().items() if k.startswith("convs."))
    # A "random" run (the default) does train them; export --noise-from puts the source's back.
    cfg_r = tiny_glo(tmp_path, run_dir=str(tmp_path / "glo_r"))
    rr = glo.GloRun(cfg_r)
    with torch.no_grad():
        for name, p in rr.fit.g.named_parameters():
            if name.endswith("noise.weight"):
                p.fill_(0.5)
    meta = rr.export(tmp_path / "n.pt", noise_from=cfg.init)
    g, _ = load_generator(tmp_path / "n.pt")
    src = torch.load(cfg.init, weights_only=False)["g_ema"]
    assert all(torch.equal(v, src[k]) for k, v in noise(g).items())
    assert meta["glo"]["noise_strengths_from"] == cfg.init


def test_committed_glo_configs_load():
    from pathlib import Path

    paths = sorted((Path(__file__).resolve().parents[1] / "configs").glob("glo_*.json"))
    assert paths
    for path in paths:
        assert glo.GloConfig.load(path).per_family > 0, path.name
    for bad in ({"noise": "fresh"}, {"codes": "z"}):
        try:
            glo.GloConfig(**bad)
        except ValueError:
            continue
        raise AssertionError(f"{bad} must be refused")


def test_nearest_code_is_zero_on_codes_and_pulls_the_mapping_onto_them(tmp_path):
    codes = torch.randn(6, 5)
    cc = torch.tensor([0, 0, 0, 1, 1, 1])
    assert float(glo.nearest_code(codes[[2, 0, 1, 5, 3, 4]], torch.tensor([0, 0, 0, 1, 1, 1]), codes, cc)) < 1e-10
    # A midpoint of two codes is off the set; each class is measured against its own codes only.
    mid = 0.5 * (codes[0] + codes[1])[None]
    assert float(glo.nearest_code(mid, torch.tensor([0]), codes, cc)) > 0
    assert float(glo.nearest_code(codes[3:4], torch.tensor([0]), codes, cc)) > 0
    cfg = tiny_glo(tmp_path)
    gen = torch.Generator().manual_seed(0)
    targets = torch.cat([2 + torch.randn(4, 32, generator=gen), -2 + torch.randn(4, 32, generator=gen)])
    tc = torch.tensor([0] * 4 + [1] * 4)
    plain, pulled = (load_generator(cfg.init)[0] for _ in range(2))
    a = glo.fit_mapping(plain, targets, tc, steps=150, lr=0.01)
    b = glo.fit_mapping(pulled, targets, tc, steps=150, lr=0.01, nearest_weight=4.0)
    assert b["nearest_relative_after"] < a["nearest_relative_after"]


def test_codebook_export_samples_on_segments_between_codes_of_the_class(tmp_path):
    from mattransfer.bundle.generator import GeneratorConfig
    from mattransfer.evaluation.report import generate

    cfg = tiny_glo(tmp_path)
    r = glo.GloRun(cfg)
    r.run(max_steps=2)
    fitted = {k: v.clone() for k, v in r.fit.g.state_dict().items() if k.endswith("noise.weight")}
    with torch.no_grad():  # distinct codes (two steps leave most at their family's mean)
        r.fit.codes.copy_(torch.randn(r.fit.codes.shape, generator=torch.Generator().manual_seed(2)))
    meta = r.export(tmp_path / "cb.pt", sampler="codebook", codebook_mix=0.5, noise_scale=0.5)
    assert meta["glo"]["sampler"] == "codebook" and "mapping_fit" not in meta["glo"]
    g, _ = load_generator(tmp_path / "cb.pt")
    assert g.cfg.codebook == 8 and torch.equal(g.codebook_w, r.fit.codes.detach())
    assert all(torch.allclose(g.state_dict()[k], 0.5 * v) for k, v in fitted.items())
    codes, cc = r.fit.codes.detach(), r.fit.c
    z = torch.randn(300, g.style_dim, generator=torch.Generator().manual_seed(1))
    for k in (0, 1):
        c = torch.full((300,), int(cc[cc == cc.unique()[k]][0]))
        w = g.mapping(z, c)
        assert torch.equal(w, g.mapping(z, c))  # z fixes the sample
        own = codes[cc == c[0]]
        # Each w is on a segment from a code of its class toward another, at most half way.
        best = torch.full((300,), float("inf"))
        for a in own:
            for b in own:
                d = b - a
                t = ((w - a) @ d / d.dot(d).clamp_min(1e-12)).clamp(0, 0.5)
                best = torch.minimum(best, (w - a - t[:, None] * d).norm(dim=1))
        assert float(best.max()) < 1e-4
        # Every code of the class is drawn as a first code (mix 0: exactly the codes).
        g0 = glo.Generator(GeneratorConfig(**{**g.cfg.__dict__, "codebook_mix": 0.0}))
        g0.load_state_dict(g.state_dict())
        on_code = (g0.mapping(z, c)[:, None] == own[None]).all(-1)
        assert bool(on_code.any(1).all()) and bool(on_code.any(0).all())
    maps = generate(g, 4, seed=0, cls=int(cc[0]))  # the tiny prior has classes the set leaves out
    assert maps.shape == (4, 9, g.cfg.resolution, g.cfg.resolution) and bool(torch.isfinite(maps).all())
    assert "codebook" not in GeneratorConfig().to_dict() and g.cfg.to_dict()["codebook"] == 8
    # A random init of the architecture (report, quality, export without a checkpoint) has no codes.
    fresh = glo.Generator(g.cfg.untrained())
    assert fresh.cfg.codebook == 0 and fresh.mean_latent(8).shape == (1, g.style_dim)


def test_a_codebook_prior_trains_adversarially_from_its_export(tmp_path):
    """train --init-generator on a codebook export: G draws w from the stored codes (no gradient
    reaches them), the path-length penalty is taken on the synthesis, the codes stay as exported."""
    cfg = tiny_glo(tmp_path, families=None, per_family=1)  # every class of the tiny prior has a code
    r = glo.GloRun(cfg)
    r.run(max_steps=1)
    r.export(tmp_path / "cb.pt", sampler="codebook")
    exported = torch.load(tmp_path / "cb.pt", weights_only=False)
    gen = {**tiny_config(tmp_path).generator, "codebook": exported["config"]["codebook"], "codebook_mix": 0.5}
    tcfg = tiny_config(tmp_path, conditional=True, generator=gen, style_mixing=0.0, run_dir=str(tmp_path / "ft"))
    start = exported["training"]["images_seen"] or 0
    Run(tcfg).run(max_images=start + 8, init_generator=str(tmp_path / "cb.pt"))
    ck = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=False)
    g_state = ck["g"]
    assert torch.equal(g_state["codebook_w"], exported["g_ema"]["codebook_w"])
    assert any(not torch.equal(g_state[k], v) for k, v in exported["g"].items() if k.startswith("convs."))
