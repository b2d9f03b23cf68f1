"""Recognition on the GPU: each frame's crops cut from the colour image, resized and classified on the device in
one batch, by the JAX layer tuple (geomdet.recognition.layers) of a geomdet ONNX classifier with the graph's own
weights.

The resize is OpenCV's, written as two weight matrices per crop (rows, columns) over the whole image, built on
the device from the frame's box table: area averaging when the crop is at least the input size both ways,
bilinear otherwise (geomdet.recognition.preprocess), rounded to integers as OpenCV's uint8 output is. So one
compiled function per image shape and padded crop count serves every crop size, and the scores match
onnxruntime's on the host path's crops (bilinear weights are OpenCV's up to its 11-bit fixed point).
The open-set rule and enrolled classes are the host classifier's (`Classifier.decide`).
"""
from __future__ import annotations

import logging
import os
import time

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

    graph = onnx.load(str(onnx_path)).graph
    arrays = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for n in graph.node:  # an int8 (QDQ) graph's weights, dequantized: "conv1.w_3_quantized" -> "conv1.w_3"
        if n.op_type == "DequantizeLinear" and n.input[0] in arrays and n.input[0].endswith("_quantized"):
            q, scale, zero = (arrays[i] for i in n.input[:3])
            axis = next((a.i for a in n.attribute if a.name == "axis"), 1) if scale.ndim else 0
            shape = [-1 if d == axis % q.ndim else 1 for d in range(q.ndim)] if scale.ndim else []
            arrays[n.input[0][:-len("_quantized")]] = ((q.astype(np.float32) - zero.reshape(shape).astype(np.float32))
                                                       * scale.reshape(shape))
    inits = {}
    for name, a in arrays.items():
        inits[name.rsplit("_", 1)[0]] = a  # "conv1.w_3" -> "conv1.w"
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


def resize_weights(starts, stops, n: int, size: int):
    """(crops, size, n) float32 weights (JAX) resizing source pixels [start, stop) of n to `size` pixels per crop
    as OpenCV does: INTER_AREA (each output pixel the mean of the source interval it covers, partial pixels by
    their covered fraction) where the crop's ``area`` flag is set, INTER_LINEAR (half-pixel centres, clamped at
    the edges) elsewhere. starts, stops: (crops,) int32; an empty interval gets zero weights. Positions are taken
    relative to the crop's start, so float32 keeps them exact to ~1e-6 pixel."""
    import jax.numpy as jnp

    length = (stops - starts).astype(jnp.float32)[:, None, None]
    empty = length <= 0
    length = jnp.maximum(length, 1.0)
    i = jnp.arange(size, dtype=jnp.float32)[None, :, None]  # output pixel
    x = (jnp.arange(n, dtype=jnp.int32)[None, None, :] - starts[:, None, None]).astype(jnp.float32)  # source pixel
    scale = length / size
    lo = i * scale
    area = jnp.clip(jnp.minimum(x + 1.0, lo + scale) - jnp.maximum(x, lo), 0.0, None) / scale
    src = jnp.maximum((i + 0.5) * scale - 0.5, 0.0)
    i0 = jnp.minimum(jnp.floor(src), length - 1.0)
    frac = jnp.where(i0 >= length - 1.0, 0.0, src - i0)
    i1 = jnp.minimum(i0 + 1.0, length - 1.0)
    linear = jnp.where(x == i0, 1.0 - frac, 0.0) + jnp.where(x == i1, frac, 0.0)
    return jnp.where(empty, 0.0, area), jnp.where(empty, 0.0, linear)


def crop_resize(image, boxes, size: int):
    """(crops, size, size, 3) float32 crops of an HxWx3 image (JAX), each clamped box [u0, v0, u1, v1] (int32,
    u1 and v1 exclusive) resized to size x size as geomdet.recognition.preprocess.resize does (area averaging
    when the box is at least `size` both ways, bilinear otherwise) and rounded as OpenCV's uint8 output is; empty
    boxes give zeros. Two weight contractions over the whole image, so one compiled function serves every box."""
    import jax
    import jax.numpy as jnp

    h, w = image.shape[:2]
    area = ((boxes[:, 3] - boxes[:, 1]) >= size) & ((boxes[:, 2] - boxes[:, 0]) >= size)
    pick = lambda ws: jnp.where(area[:, None, None], ws[0], ws[1])
    rows = pick(resize_weights(boxes[:, 1], boxes[:, 3], h, size))
    cols = pick(resize_weights(boxes[:, 0], boxes[:, 2], w, size))
    hi = jax.lax.Precision.HIGHEST  # no TF32: the rounding to integers must see exact sums
    tmp = jnp.einsum("nsh,hwc->nswc", rows, image.astype(jnp.float32), precision=hi)
    return jnp.clip(jnp.round(jnp.einsum("nswc,ntw->nstc", tmp, cols, precision=hi)), 0.0, 255.0)


def packed_scores(layers: tuple, size: int, image, boxes, params: dict, protos):
    """Per box of the (slots, 4) int32 table: the crop of the HxWx3 uint8 image resized to size x size
    (`crop_resize`), scored by the layer tuple: (slots, classes + features [+ classes]) float32, the softmax
    probabilities, the features and, with class prototypes (classes, features), the features' cosines to them."""
    import jax
    import jax.numpy as jnp

    from .recognition.layers import apply

    logits, feats = apply(layers, params, crop_resize(image, boxes, size))
    out = [jax.nn.softmax(logits, axis=-1), feats]
    if protos is not None:
        unit = feats / jnp.maximum(jnp.linalg.norm(feats, axis=1, keepdims=True), 1e-6)
        out.append(jnp.matmul(unit, protos.T, precision=jax.lax.Precision.HIGHEST))
    return jnp.concatenate(out, axis=1)


def slot_count(n: int) -> int:
    """Crops per compiled batch: n padded to a power of two (at least MIN_SLOTS), so few shapes get compiled."""
    return max(MIN_SLOTS, 1 << int(np.ceil(np.log2(max(n, 1)))))


class DeviceClassifier:
    """A geomdet.recognition.Classifier whose crops are cut, resized and scored on a JAX device (the GPU where
    JAX has one). Same ``classify`` and ``border`` as the host classifier it wraps, which keeps the decision
    rule. Raises ValueError for an architecture or graph it cannot rebuild.

    Per frame: the uint8 colour image (from `prefetch` where the pipeline started it early) and an int32 box
    table go up, one compiled function (`packed_scores`, per image shape and padded crop count) cuts, resizes,
    normalises and scores every crop, and one packed array (probabilities,
    features[, cosines]) comes back. The compiled functions are shared by every instance (the service's workers
    compile each shape once). ``last_ms`` holds the last call's host preparation, dispatch and wait times (ms)."""

    def __init__(self, classifier, device=None):
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # share the GPU with Warp (before JAX starts)
        import jax
        import jax.numpy as jnp

        from .recognition.models import arch_layers

        self.base = classifier
        self.border = classifier.border
        self.classes = classifier.classes
        self.input_size = classifier.input_size
        self.device = device or jax.devices()[0]
        self.last_ms: dict = {}
        layers = arch_layers(classifier.info.arch, len(classifier.classes))
        path = getattr(getattr(classifier, "session", None), "_model_path", None)  # onnxruntime keeps it
        if path is None:
            raise ValueError("the classifier's onnxruntime session does not say which graph it runs")
        params, protos = onnx_params(path, layers)
        put = lambda a: jax.device_put(jnp.asarray(a, jnp.float32), self.device)
        self._params = jax.tree_util.tree_map(put, params)
        self._protos = None if protos is None else put(protos)
        self._layers = layers
        self._packed = jax.jit(packed_scores, static_argnums=(0, 1))  # compilations shared by every instance
        self._staged: tuple = (None, None)
        self._jax = jax

    def prefetch(self, color: np.ndarray) -> None:
        """Start the upload of a frame's HxWx3 uint8 colour image now (the pipeline calls this when the frame
        arrives), so that it overlaps the proposal stages; `scores` on the same array then uses it."""
        color = np.asarray(color)
        if color.ndim == 3 and color.shape[2] == 3 and color.dtype == np.uint8:
            self._staged = (color, self._jax.device_put(np.ascontiguousarray(color), self.device))

    def warmup(self, image_shape: tuple, max_crops: int = 16) -> None:
        """Compile the batch shapes up to `max_crops` crops for HxWx3 images of `image_shape`, so no frame waits
        for a compilation."""
        n = MIN_SLOTS
        while n <= slot_count(max_crops):
            self.scores(np.zeros(tuple(image_shape[:2]) + (3,), np.uint8), [[0, 0, 1, 1]] * n)
            n *= 2

    def scores(self, color: np.ndarray, crops) -> tuple[dict, np.ndarray]:
        """Scores of the non-empty crops of an HxWx3 uint8 RGB image ({"probs", "features"[, "cosine"]}, numpy)
        and which crops were non-empty."""
        t0 = time.perf_counter()
        h, w = color.shape[:2]
        boxes = np.array([clamp_box(b, w, h) for b in crops], np.int32).reshape(-1, 4)
        valid = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        n = int(valid.sum())
        table = np.zeros((slot_count(n), 4), np.int32)
        table[:n] = boxes[valid]
        put = lambda a: self._jax.device_put(a, self.device)
        staged, image = self._staged
        self._staged = (None, None)
        t1 = time.perf_counter()
        image = image if staged is color else put(np.ascontiguousarray(color))
        out = self._packed(self._layers, self.input_size, image, put(table), self._params, self._protos)
        t2 = time.perf_counter()
        out = np.asarray(out)[:n]  # the one download (and the one wait)
        t3 = time.perf_counter()
        k, f = len(self.classes), out.shape[1] - len(self.classes) * (1 + (self._protos is not None))
        res = {"probs": out[:, :k], "features": out[:, k:k + f]}
        if self._protos is not None:
            res["cosine"] = out[:, k + f:]
        self.last_ms = {"prepare": (t1 - t0) * 1e3, "dispatch": (t2 - t1) * 1e3, "wait": (t3 - t2) * 1e3,
                        "crops": n, "slots": len(table)}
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
