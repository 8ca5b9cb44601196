"""Committed bundles: manifest contract, ONNX graphs in onnxruntime against the PyTorch
reference, and re-export reproducing the committed files."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from mattransfer.bundle.export import (
    FORMAT_VERSION,
    build_modules,
    check_ops,
    example_inputs,
    export_bundle,
    trace,
    traced_sha256,
)
from mattransfer.bundle.graphs import GraphBuilder

from conftest import MODELS, TINY_BUNDLE

BUNDLES = ([p for p in (MODELS / "bundles").iterdir() if (p / "manifest.json").exists()]
           if (MODELS / "bundles").exists() else [])
DEFAULT_BUNDLE = MODELS / "bundles" / "default"
needs_tiny = pytest.mark.skipif(not (TINY_BUNDLE / "manifest.json").exists(), reason="tiny bundle not exported")


@pytest.mark.parametrize("bundle", BUNDLES, ids=lambda p: p.name)
def test_manifest_contract(bundle: Path):
    m = json.loads((bundle / "manifest.json").read_text())
    assert m["format_version"] == FORMAT_VERSION and m["opset"] >= 17
    for key in ("resolution", "maps", "latent", "style_slots", "defaults", "graphs", "weights"):
        assert key in m
    prov = m["weights"]["provenance"]
    assert prov["generator"]["source"] in ("random init", "checkpoint", "training run")
    seen = set()
    for name, g in m["graphs"].items():
        model = onnx.load(str(bundle / g["file"]), load_external_data=False)
        check_ops(bundle / g["file"], model)  # standard domains, no racy ScatterND reduction
        assert [i.name for i in model.graph.input] == [t["name"] for t in g["inputs"]], name
        assert [o.name for o in model.graph.output] == [t["name"] for t in g["outputs"]], name
        for t in model.graph.initializer:
            if t.data_location == onnx.TensorProto.EXTERNAL:
                d = {e.key: e.value for e in t.external_data}
                assert d["location"] == "weights.bin"
                seen.add((int(d["offset"]), int(d["length"])))
    # Every stored tensor is referenced and stored once: the file is the sum of distinct tensors.
    stored = sum(length for _, length in seen)
    size = (bundle / "weights.bin").stat().st_size
    assert stored <= size < stored + 64 * len(seen) + 64
    latent = np.fromfile(bundle / "latent_init.bin", dtype="<f4")
    assert latent.size == int(np.prod(m["latent"]["w_plus"]["shape"]))


def test_check_ops_refuses_scatternd_with_a_reduction(tmp_path):
    h, T = onnx.helper, onnx.TensorProto
    node = h.make_node("ScatterND", ["data", "indices", "updates"], ["out"], reduction="add")
    graph = h.make_graph([node], "g", [h.make_tensor_value_info("data", T.FLOAT, [4]),
                                       h.make_tensor_value_info("indices", T.INT64, [3, 1]),
                                       h.make_tensor_value_info("updates", T.FLOAT, [3])],
                         [h.make_tensor_value_info("out", T.FLOAT, [4])])
    onnx.save(h.make_model(graph, opset_imports=[h.make_opsetid("", 18)]), tmp_path / "racy.onnx")
    with pytest.raises(RuntimeError, match="ScatterND"):
        check_ops(tmp_path / "racy.onnx")


@pytest.mark.skipif(not (DEFAULT_BUNDLE / "manifest.json").exists(), reason="default bundle not exported")
def test_rule_gradients_are_bit_identical_across_sessions_on_two_threads():
    """Resampled rule regions repeat positions. A ScatterND(add) backward of the gather would let
    onnxruntime accumulate the repeats from two threads unguarded, so the gradient would change
    from one ORT session to the next; the GatherElements / ScatterElements form must give the same
    bits in every session."""
    config = json.loads((MODELS / "configs" / "default.json").read_text())
    g, vgg, _ = build_modules(config, str(MODELS / config["generator_checkpoint"]), None)
    builder = GraphBuilder(g, vgg, int(config["refine_resolution"]), list(config["rule_variants"]))
    spec = next(s for s in builder.all() if s.name == "transfer_cramer_r4")
    xs = example_inputs(spec, g, config["defaults"])
    assert any(len(torch.unique(x)) < x.numel() for t, x in zip(spec.inputs, xs) if t.name.startswith("mat_idx_"))
    feeds = {t.name: x.numpy() for t, x in zip(spec.inputs, xs)}
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    runs = [ort.InferenceSession(str(DEFAULT_BUNDLE / "transfer_cramer_r4.onnx"), opts,
                                 providers=["CPUExecutionProvider"]).run(None, feeds) for _ in range(6)]
    for i, out in enumerate(runs[1:], 1):
        for t, a, b in zip(spec.outputs, runs[0], out):
            assert np.array_equal(a, b), f"session {i}: {t.name} differs from session 0"


def run_ort(bundle: Path, name: str, spec, xs):
    sess = ort.InferenceSession(str(bundle / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    return sess.run([t.name for t in spec.outputs], {t.name: x.numpy() for t, x in zip(spec.inputs, xs)})


@needs_tiny
@pytest.mark.parametrize("name", ["generator", "render_32", "style_features_64", "content_features_circular_64",
                                  "projection_features", "projection", "transfer_wasserstein_r4",
                                  "transfer_cramer_r1", "pixel_wasserstein_r1", "refine_cramer_r4"])
def test_onnx_matches_pytorch(tiny_builder, tiny_builder64, name):
    """ORT (fp32) against the PyTorch reference in float64 on the same inputs. Forward graphs
    agree to 1e-4 of the output's scale. Gradients: fp32 ReLU-mask and sort-order flips move
    single elements by ~1e-3 of the gradient's scale (measured up to 2e-3 here, 1.3e-2 on a
    per-pixel graph of the default bundle), so gradients are compared as a whole: relative L2
    error below 1e-2. A gradient that is exactly zero in float64 (noise maps whose injection
    weight is zero) must be exactly zero in ORT too."""
    spec32 = next(s for s in tiny_builder.all() if s.name == name)
    spec64 = next(s for s in tiny_builder64.all() if s.name == name)
    xs = example_inputs(spec32, tiny_builder.G, {})
    got = run_ort(TINY_BUNDLE, name, spec32, xs)
    want = [w.detach().numpy() for w in spec64.fn(*[x.double() if x.is_floating_point() else x for x in xs])]
    for t, a, b in zip(spec32.outputs, got, want):
        if t.name.startswith("grad_"):
            norm = float(np.linalg.norm(b))
            if norm == 0.0:
                assert not np.any(a), f"{name}.{t.name}: float64 gradient is zero, ORT's is not"
                continue
            err = float(np.linalg.norm(a - b)) / norm
            assert err < 1e-2, f"{name}.{t.name}: relative L2 error {err:.2e}"
        else:
            err = float(np.abs(a - b).max()) / max(float(np.abs(b).max()), 1e-12)
            assert err < 1e-4, f"{name}.{t.name}: err {err:.2e}"


def initializers(path: Path) -> list[tuple[str, bytes]]:
    model = onnx.load(str(path), load_external_data=True)
    return [(t.name, numpy_helper.to_array(t).tobytes()) for t in model.graph.initializer]


# The loss-and-gradient graphs (projection, transfer_*, pixel_*, refine_*) take 1-3 minutes each
# to export here (the onnxscript optimiser), the whole tiny bundle ~25 min. The re-export converts
# every light graph to ONNX and compares it with the committed file; the heavy ones are traced
# from the current code and their trace hashes compared with those their committed files were
# exported with (manifest notes.traced_sha256). test_onnx_matches_pytorch checks the committed heavy
# graphs against PyTorch. MT_FULL_REEXPORT=1 converts every graph.
HEAVY_PREFIXES = ("projection", "transfer_", "pixel_", "refine_")


def is_heavy(name: str) -> bool:
    return name != "projection_features" and name.startswith(HEAVY_PREFIXES)


@needs_tiny
def test_reexport_reproduces_committed_bundle(tmp_path, tiny_config):
    """Re-export the tiny bundle and compare graphs, weights, latent, the manifest and every
    graph's trace hash with the committed files."""
    committed = json.loads((TINY_BUNDLE / "manifest.json").read_text())
    full = os.environ.get("MT_FULL_REEXPORT") == "1"
    heavy = [n for n in committed["graphs"] if is_heavy(n)]
    only = None if full else [n for n in committed["graphs"] if not is_heavy(n)]
    assert full or {"generator", "render_64", "style_features_64", "content_features_circular_64"} <= set(only)
    export_bundle(tiny_config, tmp_path, verify_graphs=False, only=only, log=lambda *_: None)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert (tmp_path / "latent_init.bin").read_bytes() == (TINY_BUNDLE / "latent_init.bin").read_bytes()
    if full:  # a subset stores only its own tensors; its graphs' initializers are compared below
        assert (tmp_path / "weights.bin").read_bytes() == (TINY_BUNDLE / "weights.bin").read_bytes()
        assert m["notes"]["weights_stored"] == committed["notes"]["weights_stored"]
    skip = {"notes", "graphs", "weights"}  # notes: tool versions and timings of the exporting machine
    assert {k: v for k, v in m.items() if k not in skip} == {k: v for k, v in committed.items() if k not in skip}
    assert m["weights"]["provenance"] == committed["weights"]["provenance"]
    assert sorted(m["graphs"]) == sorted(only or committed["graphs"])
    for name in m["graphs"]:
        assert m["graphs"][name] == committed["graphs"][name], name
        assert m["notes"]["traced_sha256"][name] == committed["notes"]["traced_sha256"][name], name
        a = onnx.load(str(tmp_path / f"{name}.onnx"), load_external_data=False)
        b = onnx.load(str(TINY_BUNDLE / f"{name}.onnx"), load_external_data=False)
        assert [n.op_type for n in a.graph.node] == [n.op_type for n in b.graph.node], name
        assert initializers(tmp_path / f"{name}.onnx") == initializers(TINY_BUNDLE / f"{name}.onnx"), name
    if full:
        return
    g, vgg, _ = build_modules(tiny_config, None, None)
    builder = GraphBuilder(g, vgg, tiny_config["refine_resolution"], tiny_config["rule_variants"],
                           tiny_config["extra_refine_resolutions"])
    specs = {s.name: s for s in builder.all()}
    for name in heavy:
        xs = example_inputs(specs[name], g, tiny_config["defaults"])
        assert traced_sha256(trace(specs[name], xs), xs) == committed["notes"]["traced_sha256"][name], (
            f"{name}: the current code traces to another graph than the committed one was exported from "
            "(re-export the tiny bundle: make bundles)")


def test_trace_hash_sees_code_weights_and_shapes(tiny_builder, tiny_config):
    """The hash that pins the heavy graphs changes with the traced code, with any weight and with
    the input shapes, and not from one trace to the next."""
    spec = next(s for s in tiny_builder.all() if s.name == "style_features_32")
    xs = example_inputs(spec, tiny_builder.G, tiny_config["defaults"])
    base = traced_sha256(trace(spec, xs), xs)
    assert traced_sha256(trace(spec, xs), xs) == base
    one_more_op = dataclasses.replace(spec, fn=lambda *a: tuple(y * 2 for y in spec.fn(*a)))
    assert traced_sha256(trace(one_more_op, xs), xs) != base
    conv = next(p for p in tiny_builder.vgg.parameters() if p.dim() == 4)
    kept = conv.detach().clone()
    with torch.no_grad():
        conv[0, 0, 0, 0] += 1e-3
    try:
        assert traced_sha256(trace(spec, xs), xs) != base
    finally:
        with torch.no_grad():
            conv.copy_(kept)
    assert traced_sha256(trace(spec, xs), xs) == base
    small = [x[..., :16, :16] if x.dim() == 4 else x for x in xs]
    assert traced_sha256(trace(spec, small), small) != base


def test_generator_with_periodic_features_exports(tmp_path, tiny_modules, tiny_config):
    """A generator with periodic coordinate features (axis and diagonal) exports with standard ops
    and runs in ORT as in PyTorch (the features become constants of the graph)."""
    from mattransfer.bundle.export import export_graph
    from mattransfer.bundle.generator import Generator, GeneratorConfig

    g, vgg, _ = tiny_modules
    torch.manual_seed(0)
    gf = Generator(GeneratorConfig(**{**g.cfg.to_dict(), "fourier_freqs": 4, "fourier_diag": 3,
                                      "fourier_diag_max_res": g.cfg.resolution // 2})).eval()
    assert gf.cfg.fourier_channels(gf.cfg.resolution // 2) > 4 * 3 ** 2
    builder = GraphBuilder(gf, vgg, tiny_config["refine_resolution"], tiny_config["rule_variants"])
    spec = next(s for s in builder.all() if s.name == "generator")
    xs = example_inputs(spec, gf, {})
    export_graph(spec, xs, tmp_path / "generator.onnx")
    check_ops(tmp_path / "generator.onnx")
    (got,) = run_ort(tmp_path, "generator", spec, xs)
    (want,) = [w.detach().numpy() for w in spec.fn(*xs)]
    assert float(np.abs(got - want).max()) < 1e-4 * max(float(np.abs(want).max()), 1e-6)
