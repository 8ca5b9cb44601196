"""The pretrained VGG16: the loader rebuilds the ONNX file's features, the Caffe preprocessing,
and the default bundle's provenance of those weights."""
from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from mattransfer.bundle.export import load_vgg, resolve_package_file, sha256_file, vgg_from_file
from mattransfer.bundle.vgg import CAFFE_MEAN_BGR, VGG, VGGConfig, keras_onnx_convs, torchvision_index

from conftest import MODELS

DEFAULT_CONFIG = json.loads((MODELS / "configs" / "default.json").read_text())
SOURCE = DEFAULT_CONFIG["vgg_weights"]


@pytest.fixture(scope="module")
def vgg16_file():
    return resolve_package_file(SOURCE)  # checks the pinned version and the sha256


def test_keras_onnx_features_match_the_onnx_graph(vgg16_file):
    """Features rebuilt in PyTorch from the file's initializers equal the file's own block4_conv3
    activation, run by onnxruntime on the same preprocessed image."""
    vgg, prov = vgg_from_file(vgg16_file, blocks=4)
    assert prov == {"format": "keras-onnx", "arch": "vgg16"}
    model = onnx.load(str(vgg16_file))
    relu = next(n.output[0] for n in model.graph.node if n.op_type == "Relu" and "block4_conv3" in n.output[0])
    model.graph.output.append(onnx.helper.make_tensor_value_info(relu, onnx.TensorProto.FLOAT, None))
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    gen = torch.Generator().manual_seed(0)
    img = torch.rand(1, 3, 240, 240, generator=gen)
    with torch.no_grad():
        ours = vgg(img, ["relu4_3"])["relu4_3"].numpy()
        x = vgg.normalise(img).permute(0, 2, 3, 1).numpy()  # the Keras graph takes NHWC, preprocessed
    (theirs,) = sess.run([relu], {sess.get_inputs()[0].name: x})  # NCHW inside: one Transpose at the input
    assert ours.shape == theirs.shape == (1, 512, 30, 30)
    err = np.abs(ours - theirs).max() / np.abs(theirs).max()
    assert err < 1e-4, err
    assert ours.mean() > 0.01  # a live layer, not a dead ReLU


def test_block1_holds_the_published_imagenet_values(vgg16_file):
    convs = keras_onnx_convs(vgg16_file)
    assert len(convs) == 26  # 13 convolutions, weight and bias
    np.testing.assert_allclose(convs[("1_1", "bias")][:4].numpy(), [0.73429835, 0.09340367, 0.06775674, 0.8862966],
                               rtol=1e-6)


def test_caffe_preprocessing_is_bgr_with_the_bgr_mean():
    """Pure red in: the B channel is 0 - 103.939 and the R channel 255 - 123.68."""
    for norm in ("caffe", "gatys"):
        vgg = VGG(VGGConfig(normalisation=norm, blocks=1))
        red = torch.zeros(1, 3, 2, 2)
        red[:, 0] = 1.0
        x = vgg.normalise(red)[0, :, 0, 0]
        np.testing.assert_allclose(x.numpy(), [-CAFFE_MEAN_BGR[0], -CAFFE_MEAN_BGR[1], 255 - CAFFE_MEAN_BGR[2]],
                                   atol=1e-3)


def test_vgg16_torchvision_layout_loads():
    """torchvision `vgg16().state_dict()` key names (conv indices 0, 2, 5, 7, 10, 12, 14, 17, ...)."""
    assert torchvision_index("vgg16") == [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
    state, in_ch = {}, 3
    widths = [64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512]
    for i, w in zip(torchvision_index("vgg16"), widths):
        state[f"features.{i}.weight"] = torch.randn(w, in_ch, 3, 3)
        state[f"features.{i}.bias"] = torch.randn(w)
        in_ch = w
    vgg = VGG(VGGConfig(arch="vgg16", normalisation="torchvision", blocks=4))
    vgg.load_torchvision(state)
    assert torch.equal(vgg.weights["4_2"], state["features.19.weight"])


def test_config_pins_the_file_and_refuses_another(tmp_path, monkeypatch):
    vgg, prov = load_vgg(DEFAULT_CONFIG, None)
    assert vgg.cfg.arch == "vgg16" and vgg.cfg.normalisation == "caffe"
    assert prov["source"] == "package" and prov["sha256"] == SOURCE["sha256"]
    wrong = dict(DEFAULT_CONFIG, vgg_weights=dict(SOURCE, sha256="0" * 64))
    with pytest.raises(ValueError, match="sha256"):
        load_vgg(wrong, None)
    other = dict(DEFAULT_CONFIG, vgg_weights=dict(SOURCE, version="9.9.9"))
    with pytest.raises(ValueError, match="pins 9.9.9"):
        load_vgg(other, None)


def test_default_bundle_carries_the_vgg16_and_says_where_it_came_from(vgg16_file):
    bundle = MODELS / "bundles" / "default"
    m = json.loads((bundle / "manifest.json").read_text())
    prov = m["weights"]["provenance"]["vgg"]
    assert {k: prov[k] for k in ("source", "package", "version", "file", "sha256", "arch")} == {
        "source": "package", "package": SOURCE["package"], "version": SOURCE["version"], "file": SOURCE["file"],
        "sha256": sha256_file(vgg16_file), "arch": "vgg16"}
    assert "CC BY 4.0" in prov["licence"] and "Simonyan" in prov["original"]
    assert m["vgg"]["arch"] == "vgg16" and m["vgg"]["normalisation"] == "caffe"
    # The bytes in the bundle are the file's: the first convolution is stored as it is there.
    want = keras_onnx_convs(vgg16_file)[("1_1", "weight")].numpy()
    graph = onnx.load(str(bundle / "style_features_64.onnx"), load_external_data=False)
    onnx.external_data_helper.load_external_data_for_model(graph, str(bundle))
    assert any(t.dims == list(want.shape) and np.array_equal(numpy_helper.to_array(t), want)
               for t in graph.graph.initializer)
