"""Loaders: real-checkpoint key layouts load with no missing or unexpected keys, and export."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from mattransfer.bundle.export import build_modules, export_bundle
from mattransfer.bundle.generator import Generator, GeneratorConfig
from mattransfer.bundle.vgg import VGG, VGGConfig, torchvision_index

VGG19_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512, "M"]


def torchvision_vgg19_state() -> dict[str, torch.Tensor]:
    """torchvision.models.vgg19().state_dict() key names and shapes, written out independently."""
    state, idx, in_ch = {}, 0, 3
    for v in VGG19_CFG:
        if v == "M":
            idx += 1
            continue
        state[f"features.{idx}.weight"] = torch.randn(v, in_ch, 3, 3) * 0.05
        state[f"features.{idx}.bias"] = torch.randn(v) * 0.01
        in_ch, idx = v, idx + 2  # conv, relu
    for i, (o, n) in zip((0, 3, 6), ((4096, 25088), (4096, 4096), (1000, 4096))):
        state[f"classifier.{i}.weight"] = torch.randn(o, n) * 0.001
        state[f"classifier.{i}.bias"] = torch.zeros(o)
    return state


def gatys_vgg_state() -> dict[str, torch.Tensor]:
    state, in_ch = {}, 3
    for b, (n, w) in enumerate(zip((2, 2, 4, 4, 4), (64, 128, 256, 512, 512))):
        for i in range(n):
            state[f"conv{b + 1}_{i + 1}.weight"] = torch.randn(w, in_ch, 3, 3) * 0.05
            state[f"conv{b + 1}_{i + 1}.bias"] = torch.zeros(w)
            in_ch = w
    return state


def rosinality_tileable_g_ema(res: int = 512, style_dim: int = 512, n_mlp: int = 8) -> dict[str, torch.Tensor]:
    """Key names and shapes of a rosinality-format tileable MaterialGAN g_ema, written out from
    rosinality's layout (not from our module): style.1..8, input.input, convs.*, to_rgbs.*, noises.*."""
    ch = {4: 512, 8: 512, 16: 512, 32: 512, 64: 512, 128: 256, 256: 128, 512: 64}
    s: dict[str, torch.Tensor] = {}
    for i in range(1, n_mlp + 1):
        s[f"style.{i}.weight"] = torch.randn(style_dim, style_dim)
        s[f"style.{i}.bias"] = torch.zeros(style_dim)
    s["input.input"] = torch.randn(1, ch[4], 4, 4)
    blocks = int(math.log2(res)) - 2
    in_ch = ch[4]
    for j in range(blocks):
        r = 8 * 2 ** j
        out = ch[r]
        for k, (cin, up) in enumerate(((in_ch, True), (out, False))):
            p = f"convs.{2 * j + k}"
            s[f"{p}.conv.weight"] = torch.randn(1, out, cin, 3, 3)
            s[f"{p}.conv.modulation.weight"] = torch.randn(cin, style_dim)
            s[f"{p}.conv.modulation.bias"] = torch.ones(cin)
            if up:
                s[f"{p}.conv.blur.kernel"] = torch.ones(4, 4) / 4
            s[f"{p}.noise.weight"] = torch.zeros(1)
            s[f"{p}.activate.bias"] = torch.zeros(out)
            s[f"noises.noise_{2 * j + k}"] = torch.randn(1, 1, r, r)
        p = f"to_rgbs.{j}"
        s[f"{p}.conv.weight"] = torch.randn(1, 9, out, 1, 1)
        s[f"{p}.conv.modulation.weight"] = torch.randn(out, style_dim)
        s[f"{p}.conv.modulation.bias"] = torch.ones(out)
        s[f"{p}.bias"] = torch.zeros(1, 9, 1, 1)
        s[f"{p}.upsample.kernel"] = torch.ones(4, 4) / 4
        in_ch = out
    return s


def test_research_generator_topology_and_keys():
    g = Generator(GeneratorConfig())
    assert g.n_latent == 15 and len(g.noise_shapes) == 14
    assert g.noise_shapes[0][-1] == 8 and g.noise_shapes[-1][-1] == 512
    want = rosinality_tileable_g_ema()
    got = g.state_dict()
    assert set(got) == set(want)
    assert all(tuple(got[k].shape) == tuple(v.shape) for k, v in want.items())


def test_vgg_loads_torchvision_and_gatys():
    v = VGG(VGGConfig(normalisation="torchvision"))
    sd = torchvision_vgg19_state()
    v.load_torchvision(sd)
    assert torch.equal(v.weights["4_2"], sd[f"features.{torchvision_index('vgg19')[9]}.weight"])
    v2 = VGG(VGGConfig(blocks=4))
    gs = gatys_vgg_state()
    v2.load_gatys(gs)
    assert torch.equal(v2.weights["3_4"], gs["conv3_4.weight"])
    bad = dict(sd)
    bad["features.99.weight"] = torch.zeros(1)
    try:
        v.load_torchvision(bad)
    except KeyError as e:
        assert "features.99.weight" in str(e)
    else:
        raise AssertionError("unexpected key accepted")


def test_checkpoints_export(tmp_path, tiny_config):
    g_path, v_path = tmp_path / "g.pt", tmp_path / "vgg19.pth"
    torch.save({"g_ema": rosinality_tileable_g_ema(), "config": GeneratorConfig().to_dict()}, g_path)
    torch.save(torchvision_vgg19_state(), v_path)
    g, vgg, prov = build_modules(tiny_config, str(g_path), str(v_path))
    assert g.cfg.resolution == 512 and vgg.cfg.normalisation == "torchvision"
    assert prov["generator"]["source"] == "checkpoint" and len(prov["generator"]["sha256"]) == 64
    config = dict(tiny_config, refine_resolution=512)
    m = export_bundle(config, tmp_path / "bundle", str(g_path), str(v_path), verify_graphs=True,
                      only=["generator", "style_features_512"], log=lambda *_: None)
    assert m["latent"]["w_plus"]["shape"] == [1, 15, 512]
    assert m["weights"]["provenance"]["vgg"]["format"] == "torchvision"
    assert json.loads((tmp_path / "bundle" / "manifest.json").read_text())["resolution"] == 512


def test_config_names_its_generator_checkpoint(tmp_path, tiny_config, monkeypatch):
    """A bundle config with `generator_checkpoint` loads it (provenance: file, sha256, training) and
    refuses a generator block that disagrees with the checkpoint."""
    import mattransfer.bundle.export as export

    cfg = GeneratorConfig(**tiny_config["generator"])
    g0 = Generator(cfg)
    training = {"dataset": "procedural-v1", "images_seen": 8, "steps": 1, "date": "2026-12-15T00:00:00+00:00"}
    (tmp_path / "checkpoints").mkdir()
    torch.save({"g_ema": g0.state_dict(), "config": cfg.to_dict(), "training": training},
               tmp_path / "checkpoints" / "g.pt")
    monkeypatch.setattr(export, "MODELS_DIR", tmp_path)
    config = dict(tiny_config, generator_checkpoint="checkpoints/g.pt")
    g, _, prov = build_modules(config, None, None)
    assert all(torch.equal(a, b) for a, b in zip(g.state_dict().values(), g0.state_dict().values()))
    assert prov["generator"]["file"] == "g.pt" and prov["generator"]["training"] == training
    assert len(prov["generator"]["sha256"]) == 64
    wrong = dict(config, generator=dict(tiny_config["generator"], channel_max=16))
    with pytest.raises(ValueError, match="differs from the checkpoint"):
        build_modules(wrong, None, None)
    # A family-conditional checkpoint: the config's generator block names its classes too.
    ccfg = GeneratorConfig(**{**tiny_config["generator"], "classes": ["bricks", "tiles"]})
    torch.save({"g_ema": Generator(ccfg).state_dict(), "config": ccfg.to_dict(), "training": training},
               tmp_path / "checkpoints" / "gc.pt")
    cond = dict(config, generator_checkpoint="checkpoints/gc.pt")
    with pytest.raises(ValueError, match="differs from the checkpoint"):
        build_modules(cond, None, None)
    g, _, _ = build_modules(dict(cond, generator=ccfg.to_dict()), None, None)
    assert g.cfg.classes == ["bricks", "tiles"]


def test_shipped_bundle_configs_match_their_checkpoints():
    """Every committed config that names a checkpoint builds from it (the exporter's own check of
    the generator block) and records a trained generator (the default bundle's prior)."""
    models = Path(__file__).resolve().parents[1]
    for path in sorted((models / "configs").glob("*.json")):
        config = json.loads(path.read_text())
        if "generator_checkpoint" in config:
            g, _, prov = build_modules(config, None, None)
            assert g.cfg.to_dict() == GeneratorConfig(**config["generator"]).to_dict(), path.name
            assert prov["generator"]["training"]["images_seen"] > 0, path.name
