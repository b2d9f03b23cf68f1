"""Recognition: JAX models, training, ONNX export, onnxruntime inference, dataset acquisition.

``from geomdet.recognition import Classifier`` needs only numpy, OpenCV and onnxruntime; JAX is imported by
the training and export modules alone.
"""
from .classifier import Classifier, default_model_dir
from .modelfile import UNKNOWN, ModelDirError

__all__ = ["Classifier", "ModelDirError", "UNKNOWN", "default_model_dir"]
