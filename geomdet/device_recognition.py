"""Recognition on the GPU: each frame's crops cut from the colour image, resized and classified on the device in
one batch, by the JAX layer tuple (geomdet.recognition.layers) of a geomdet ONNX classifier with the graph's own
weights.

The resize is OpenCV's, written as two weight matrices per crop (rows, columns) over the whole image: area
averaging when the crop is at least the input size both ways, bilinear otherwise (geomdet.recognition.preprocess),
rounded to integers as OpenCV's uint8 output is. So one compiled function serves every crop size, and the
scores match onnxruntime's on the host path's crops (bilinear weights are OpenCV's up to its 11-bit fixed point).
The open-set rule and enrolled classes are the host classifier's (`Classifier.decide`).
"""
from __future__ import annotations

import logging
import os

import numpy as np

from .recognition.classifier import UNKNOWN, checked_inputs
from .recognition.preprocess import clamp_box

MIN_SLOTS = 4  # crops per batch are padded to a power of two (at least this), so few shapes get compiled


def onnx_params(onnx_path, layers: tuple) -> tuple[dict, np.ndarray | None]:
    """The weights of a geomdet ONNX graph (geomdet.recognition.onnx_export) as the params of its layer tuple,
    and its class prototypes (None without a ``cosine`` output). Raises ValueError when a layer's weights are
    missing."""
    import onnx
    from onnx import numpy_helper

    from .recognition.layers import Conv, Dense, Residual

    inits = {}
    for t in onnx.load(str(onnx_path)).graph.initializer:
        base = t.name.rsplit("_", 1)[0]  # "conv1.w_3" -> "conv1.w"
        inits[base] = numpy_helper.to_array(t)
    params = {}

    def walk(seq):
        for layer in seq:
            if isinstance(layer, Residual):
                walk(layer.body)
            elif isinstance(layer, (Conv, Dense)):
                w, b = inits.get(layer.name + ".w"), inits.get(layer.name + ".b")
                if w is None or b is None:
                    raise ValueError(f"{onnx_path} has no weights for layer {layer.name!r}")
                params[layer.name] = {"w": w.transpose(2, 3, 1, 0) if isinstance(layer, Conv) else w, "b": b}

    walk(layers)
    protos = inits.get("prototypes_t")
    return params, (None if protos is None else np.ascontiguousarray(protos.T))


def model_layers(arch: str, n_classes: int) -> tuple:
    """The layer tuple of a classifier architecture (labels.json ``arch``)."""
    from .recognition import models

    return models.arch_layers(arch, n_classes)


def area_weights(start: int, stop: int, n: int, size: int) -> np.ndarray:
    """(size, n) weights of OpenCV's INTER_AREA shrinking source pixels [start, stop) of n to `size` pixels:
    each output pixel the mean of the source interval it covers, partial pixels by their covered fraction."""
    scale = (stop - start) / size
    lo = start + np.arange(size)[:, None] * scale
    x = np.arange(n)[None, :]
    return np.clip(np.minimum(x + 1, lo + scale) - np.maximum(x, lo), 0.0, None) / scale


def linear_weights(start: int, stop: int, n: int, size: int) -> np.ndarray:
    """(size, n) weights of OpenCV's INTER_LINEAR resizing source pixels [start, stop) of n to `size` pixels
    (half-pixel centres, clamped at the edges)."""
    length = stop - start
    src = (np.arange(size) + 0.5) * (length / size) - 0.5
    src = np.clip(src, 0.0, None)
    i0 = np.minimum(np.floor(src).astype(np.int64), length - 1)
    frac = np.where(i0 >= length - 1, 0.0, src - i0)
    i1 = np.minimum(i0 + 1, length - 1)
    w = np.zeros((size, n))
    rows = np.arange(size)
    np.add.at(w, (rows, start + i0), 1.0 - frac)
    np.add.at(w, (rows, start + i1), frac)
    return w


def crop_weights(box, height: int, width: int, size: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Row and column weights (size x height, size x width) resizing pixel box [u0, v0, u1, v1] of an image to
    size x size as geomdet.recognition.preprocess.resize does; None for an empty box."""
    u0, v0, u1, v1 = clamp_box(box, width, height)
    if u1 <= u0 or v1 <= v0:
        return None
    weights = area_weights if (v1 - v0) >= size and (u1 - u0) >= size else linear_weights
    return weights(v0, v1, height, size), weights(u0, u1, width, size)


class DeviceClassifier:
    """A geomdet.recognition.Classifier whose crops are cut, resized and scored on a JAX device (the GPU where
    JAX has one). Same ``classify`` and ``border`` as the host classifier it wraps, which keeps the decision
    rule. Raises ValueError for an architecture or graph it cannot rebuild."""

    def __init__(self, classifier, device=None):
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # share the GPU with Warp (before JAX starts)
        import jax
        import jax.numpy as jnp

        from .recognition.layers import apply

        self.base = classifier
        self.border = classifier.border
        self.classes = classifier.classes
        self.input_size = classifier.input_size
        self.device = device or jax.devices()[0]
        layers = model_layers(classifier.info.arch, len(classifier.classes))
        path = getattr(getattr(classifier, "session", None), "_model_path", None)  # onnxruntime keeps it
        if path is None:
            raise ValueError("the classifier's onnxruntime session does not say which graph it runs")
        params, protos = onnx_params(path, layers)
        put = lambda a: jax.device_put(jnp.asarray(a, jnp.float32), self.device)
        self._params = jax.tree_util.tree_map(put, params)
        self._protos = None if protos is None else put(protos)
        hi = jax.lax.Precision.HIGHEST  # no TF32: the rounding to integers must see exact sums

        def scores(image, rows, cols, params, protos):
            img = image.astype(jnp.float32)
            tmp = jnp.einsum("nsh,hwc->nswc", rows, img, precision=hi)
            crops = jnp.round(jnp.einsum("nswc,ntw->nstc", tmp, cols, precision=hi))
            logits, feats = apply(layers, params, jnp.clip(crops, 0.0, 255.0))
            out = {"probs": jax.nn.softmax(logits, axis=-1), "features": feats}
            if protos is not None:
                unit = feats / jnp.maximum(jnp.linalg.norm(feats, axis=1, keepdims=True), 1e-6)
                out["cosine"] = jnp.matmul(unit, protos.T, precision=hi)
            return out

        self._scores = jax.jit(scores)
        self._jax = jax

    def scores(self, color: np.ndarray, crops) -> tuple[dict, np.ndarray]:
        """Scores of the non-empty crops of an HxWx3 uint8 RGB image ({"probs", "features"[, "cosine"]}, numpy)
        and which crops were non-empty."""
        h, w = color.shape[:2]
        weights = [crop_weights(b, h, w, self.input_size) for b in crops]
        valid = np.array([x is not None for x in weights], bool)
        n = int(valid.sum())
        slots = max(MIN_SLOTS, 1 << int(np.ceil(np.log2(max(n, 1)))))
        rows = np.zeros((slots, self.input_size, h), np.float32)
        cols = np.zeros((slots, self.input_size, w), np.float32)
        for k, (r, c) in enumerate(x for x in weights if x is not None):
            rows[k], cols[k] = r, c
        put = lambda a: self._jax.device_put(a, self.device)
        out = self._scores(put(np.ascontiguousarray(color)), put(rows), put(cols), self._params, self._protos)
        res = {k: np.asarray(v)[:n] for k, v in out.items()}
        return (self.base.with_prototypes(res) if hasattr(self.base, "with_prototypes") else res), valid

    def classify(self, color: np.ndarray, crops, extents=None) -> list[tuple[str, float, bool]]:
        """As geomdet.recognition.Classifier.classify, the crops scored on the device in one batch."""
        color, crops = checked_inputs(color, crops, extents)
        if not crops:
            return []
        res, valid = self.scores(color, crops)
        ext = [extents[i] for i in np.flatnonzero(valid)] if extents is not None else None
        out = self.base.decide(res["probs"], res.get("cosine"), ext)
        if self.base.enrolled and len(out):
            out = self.base._enrolled(out, res, ext)
        decided = iter(out)
        return [next(decided) if v else (UNKNOWN, 0.0, False) for v in valid]



def on_gpu(classifier, ordinal: int = 0):
    """The classifier for a pipeline on GPU `ordinal`: a DeviceClassifier on JAX's GPU of that number where JAX
    has one and can rebuild the model, else the classifier itself (the reason logged)."""
    if classifier is None or isinstance(classifier, DeviceClassifier) or not hasattr(classifier, "decide"):
        return classifier
    try:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        import jax

        return DeviceClassifier(classifier, jax.devices("gpu")[ordinal])
    except (ImportError, RuntimeError, ValueError, IndexError) as e:  # no JAX, no JAX GPU, or a graph it cannot read
        logging.getLogger("geomdet").info("classifier stays on the host CPU: %s", e)
        return classifier
