"""What a bundle is made from: the generator, the VGG, the renderer, the method's losses, the
loss-and-gradient graphs and the exporter that traces them to ONNX. Imports neither `training`
nor `evaluation`."""
