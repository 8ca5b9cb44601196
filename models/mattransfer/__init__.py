"""PyTorch reference of the material-transfer method and the exporter of its ONNX bundle."""
