"""PyTorch reference of the material-transfer method, the exporter of its ONNX bundle, the
training of its material prior and the evaluation of both.

Three subpackages, importing one way (tests/test_layering.py checks it):
  * `bundle`: what a bundle is made from: the method's modules and losses, the traced graphs and
    the exporter;
  * `training`: the procedural data and the training of the generator (StyleGAN2, GLO);
  * `evaluation`: quality of the service's results and of a prior, reports, benchmarks.
`evaluation` may import `training` and `bundle`, `training` may import `bundle`, and `bundle`
imports neither.
"""
