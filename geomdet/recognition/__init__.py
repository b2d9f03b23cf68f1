"""Recognition: JAX models, training, ONNX export, onnxruntime inference, dataset acquisition."""
