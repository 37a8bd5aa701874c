"""The perspective generator: network, training (both stages), ONNX export and graph rewrites, the pipeline."""
