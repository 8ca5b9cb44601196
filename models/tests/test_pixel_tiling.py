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

from mattransfer import losses
from mattransfer.model import SHIFT_MULTIPLE, STYLE_SLOT_WEIGHTS, StyleInputs
from mattransfer.procedural import sample
from mattransfer.render import LIGHT_PRESETS, Light, render
from mattransfer.report import seam_stats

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


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(3)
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


@needs_tiny
def test_refine_graph_keeps_the_seam_invisible(problem, tiny_builder):
    maps, target = problem
    feats = session(f"style_features_{RES}").run(None, {"image": target})
    content = session(f"content_features_circular_{RES}").run(None, {"maps": maps})[0]
    step = session("refine_wasserstein_r1")
    fixed = {"reference_maps": maps, "content_target": content, **light_inputs(),
             "style_weight": np.ones(1, np.float32), "content_weight": np.ones(1, np.float32),
             "style_layer_weights": np.array(STYLE_SLOT_WEIGHTS, np.float32),
             "reference_weight": np.array([0.1], np.float32), "smooth_weight": np.array([0.1], np.float32)}
    gen = np.random.default_rng(0)
    x, state, first = maps.copy(), {}, None
    for t in range(1, STEPS + 1):
        # A new origin for the style rendering each step, as the engine draws it.
        shift = gen.integers(0, RES // SHIFT_MULTIPLE, 2) * SHIFT_MULTIPLE
        inputs = dict(fixed, maps=x, shift=shift.astype(np.int64))
        for k, (d, i, p, w) in enumerate(style_step(gen, feats)):
            inputs.update({f"dirs_{k}": d, f"mat_idx_{k}": i, f"tgt_proj_{k}": p, f"rule_weight_{k}": w})
        loss, grad = step.run(["loss_style", "grad_maps"], inputs)
        first = first if first is not None else float(loss)
        x = adam(x, grad, state, LR, t)
    before = seam_stats(torch.from_numpy(maps))
    after = seam_stats(torch.from_numpy(x))
    assert float(loss) < 0.7 * first, "the style loss went down"
    assert np.abs(x - maps).mean() > 0.02, "the maps changed"
    # The wrap-around boundary is an ordinary one: its z-score among all boundaries stays small
    # (measured: input -0.15, after 300 steps 1.45; without the shift 2.5).
    assert after["max_seam_z"] < 3.0, (before, after)
    assert after["seam_ratio"] < 1.3, (before, after)

    # Control: the same loop with zero-padded VGG grows a seam that this check sees (measured:
    # ratio 1.66, z 8.6).
    control = zero_padded_loop(tiny_builder, maps, target, feats)
    assert control["max_seam_z"] > 5.0 and control["seam_ratio"] > after["seam_ratio"] + 0.2, (after, control)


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
