"""Per-pixel steps keep the maps tileable.

The per-pixel graphs of the committed tiny bundle are run for a few hundred Adam steps, as the
engine runs them, on a tileable material; the wrap-around seam of the result must look like any
other pixel boundary. The same loop in PyTorch with zero-padded VGG (what the graphs must not do)
is the control: it grows a seam, so the check has power.
"""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from mattransfer.bundle import losses
from mattransfer.bundle.model import SHIFT_MULTIPLE, STYLE_SLOT_WEIGHTS, StyleInputs
from mattransfer.bundle.render import LIGHT_PRESETS, Light, render
from mattransfer.evaluation.report import seam_stats
from mattransfer.training.procedural import sample

from conftest import TINY_BUNDLE

RES = 64  # the tiny bundle's refinement resolution
STEPS = 300
LR = 0.02
needs_tiny = pytest.mark.skipif(not (TINY_BUNDLE / "manifest.json").exists(), reason="tiny bundle missing")


def adam(x: np.ndarray, g: np.ndarray, state: dict, lr: float, t: int) -> np.ndarray:
    m = state["m"] = 0.9 * state.get("m", 0) + 0.1 * g
    v = state["v"] = 0.999 * state.get("v", 0) + 0.001 * g * g
    step = lr * (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
    return np.clip(x - step, -1.0, 1.0).astype(np.float32)


def session(name: str) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(str(TINY_BUNDLE / f"{name}.onnx"), opts)


SEEDS = (3, 4, 5)


def problem(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # Rolled so that the wrap boundary crosses the material somewhere unremarkable.
    maps = np.roll(sample("plaster", RES, rng), (13, 29), axis=(1, 2))[None].astype(np.float32)
    target_maps = torch.from_numpy(sample("rust", RES, rng)[None])
    target = render(target_maps, Light.preset("dir")).numpy().astype(np.float32)
    return maps, target


def style_step(gen: np.random.Generator, target_feats: list[np.ndarray]) -> list[tuple[np.ndarray, ...]]:
    """Directions, indices (whole region), sorted target projections, rule weight per slot."""
    out = []
    for f in target_feats:
        c, n = f.shape[1], f.shape[2] * f.shape[3]
        d = gen.standard_normal((c, c)).astype(np.float32)
        d /= np.linalg.norm(d, axis=0, keepdims=True)
        proj = np.sort(d.T @ f.reshape(c, n), axis=-1)[None].astype(np.float32)
        out.append((d, np.arange(n, dtype=np.int64)[None], proj, np.ones(1, np.float32)))
    return out


def light_inputs() -> dict[str, np.ndarray]:
    p = LIGHT_PRESETS["point"]
    return {"light_pos": np.array(p["position"], np.float32), "camera_pos": np.array(p["camera"], np.float32),
            "light_power": np.array(p["power"], np.float32), "plane_size": np.array(p["size"], np.float32),
            "light_kind": np.array(p["kind"], np.float32)}


def refine_loop(maps: np.ndarray, target: np.ndarray, seed: int, shift_views: bool = True
                ) -> tuple[np.ndarray, float, float]:
    """STEPS Adam steps of the committed refine graph, as the engine runs them: the final maps,
    the first and the last style loss."""
    feats = session(f"style_features_{RES}").run(None, {"image": target})
    content = session(f"content_features_circular_{RES}").run(None, {"maps": maps})[0]
    step = session("refine_wasserstein_r1")
    fixed = {"reference_maps": maps, "content_target": content, **light_inputs(),
             "style_weight": np.ones(1, np.float32), "content_weight": np.ones(1, np.float32),
             "style_layer_weights": np.array(STYLE_SLOT_WEIGHTS, np.float32),
             "reference_weight": np.array([0.1], np.float32), "smooth_weight": np.array([0.1], np.float32)}
    gen = np.random.default_rng(seed)
    x, state, first, loss = maps.copy(), {}, None, None
    for t in range(1, STEPS + 1):
        # A new origin for the style rendering each step, as the engine draws it.
        shift = gen.integers(0, RES // SHIFT_MULTIPLE, 2) * SHIFT_MULTIPLE if shift_views else np.zeros(2)
        inputs = dict(fixed, maps=x, shift=shift.astype(np.int64))
        for k, (d, i, p, w) in enumerate(style_step(gen, feats)):
            inputs.update({f"dirs_{k}": d, f"mat_idx_{k}": i, f"tgt_proj_{k}": p, f"rule_weight_{k}": w})
        loss, grad = step.run(["loss_style", "grad_maps"], inputs)
        first = first if first is not None else float(loss)
        x = adam(x, grad, state, LR, t)
    return x, first, float(loss)


@needs_tiny
def test_refine_graph_keeps_the_seam_invisible(tiny_builder):
    zs = []
    for seed in SEEDS:
        maps, target = problem(seed)
        x, first, last = refine_loop(maps, target, seed)
        before, after = seam_stats(torch.from_numpy(maps)), seam_stats(torch.from_numpy(x))
        assert last < 0.7 * first, "the style loss went down"
        assert np.abs(x - maps).mean() > 0.02, "the maps changed"
        assert after["max_seam_z"] < 3.5 and after["seam_ratio"] < 1.3, (seed, before, after)
        zs.append(after["max_seam_z"])
    # The wrap-around boundary is an ordinary one: its z-score among all boundaries stays near
    # 0-1. Measured in PyTorch on 5 seeds: mean z 1.2 with the shifted views, 2.6 with shift 0
    # (max 3.9: the point light's jump at the border), 8-10 with zero-padded VGG.
    assert np.mean(zs) < 2.0, zs
    # Without the shifted views the same graph does worse: the shift is what keeps it seamless.
    fixed_view = [seam_stats(torch.from_numpy(refine_loop(*problem(s), s, shift_views=False)[0]))["max_seam_z"]
                  for s in SEEDS]
    assert np.mean(fixed_view) > np.mean(zs) + 0.5, (zs, fixed_view)

    # Control: the same loop with zero-padded VGG grows a seam that this check sees.
    maps, target = problem(SEEDS[0])
    feats = session(f"style_features_{RES}").run(None, {"image": target})
    control = zero_padded_loop(tiny_builder, maps, target, feats)
    assert control["max_seam_z"] > 5.0, control


def zero_padded_loop(builder, maps: np.ndarray, target: np.ndarray, feats: list[np.ndarray]) -> dict:
    m = builder.method
    light = Light.preset("point")
    ref = torch.from_numpy(maps)
    with torch.no_grad():
        ct = m.content_features(ref, m.vgg)
    x = ref.clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=LR)
    gen = np.random.default_rng(0)
    for _ in range(STEPS):
        st = style_step(gen, feats)
        style = StyleInputs(*[[torch.from_numpy(s[j]) for s in st] for j in range(4)])
        mc = torch.clamp(x, -1, 1)
        terms = m.material_terms(mc, light, ct, style, torch.ones(1), torch.ones(1),
                                 torch.tensor(STYLE_SLOT_WEIGHTS), "wasserstein", m.vgg)
        loss = terms["loss"] + 0.1 * losses.l1(mc, ref) + 0.1 * losses.normal_smoothness(mc)
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            x.clamp_(-1, 1)
    return seam_stats(x.detach())
