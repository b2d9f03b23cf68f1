"""Inference: one onnxruntime session per model, all crops of a frame in one batch, open-set rejection.

Imports only numpy, OpenCV and onnxruntime (no JAX), so the pipeline and the service stay light.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import modelfile
from .modelfile import UNKNOWN, ModelDirError, ModelInfo, OpenSetRule
from .preprocess import batch
from .sizes import VOXEL, fits, sorted_dims

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "default"
ENROLLED_TOLERANCE = (0.45, 0.3)  # relative (shrink, grow) for enrolled sizes when the model has no calibrated one


def default_model_dir() -> Path:
    """The shipped default model (``geomdet/models/default``: model.onnx + labels.json)."""
    return DEFAULT_MODEL


def shipped_models() -> list[str]:
    """Names of the model directories shipped in ``geomdet/models`` (``default``, ``effnet``, ...)."""
    root = DEFAULT_MODEL.parent
    return sorted(p.name for p in root.iterdir() if (p / modelfile.LABELS_FILE).is_file()) if root.is_dir() else []


def resolve_model_dir(model: str | Path | None) -> Path:
    """A model directory path, or the name of a shipped model (``default``, ``effnet``; see ``shipped_models``)
    when no directory of that name exists; None -> the default model."""
    if model is None:
        return DEFAULT_MODEL
    p = Path(model)
    if not p.exists() and isinstance(model, str) and model in shipped_models():
        return DEFAULT_MODEL.parent / model
    return p


def table_extent(extent) -> tuple[float, float, float]:
    """(width, depth, height) metres -> (larger horizontal side, smaller horizontal side, height): the form the
    open-set extent ranges are kept in, independent of the object's rotation about the table normal."""
    w, d, h = (float(x) for x in extent)
    return (max(w, d), min(w, d), h)


def size_fit(classes, rule: OpenSetRule, extent) -> np.ndarray:
    """Which classes an object of this table-frame extent (metres) could be: its (longer side, shorter side,
    height) within the class's training range widened by ``rule.extent_margin``, or, for a class with physical
    dimensions in ``rule.dims``, its sorted sides within ``rule.size_tolerance`` of them (``sizes.fits``).
    Classes with neither always fit."""
    return SizeTable(classes, rule).fit(extent)


class SizeTable:
    """A rule's size tests as arrays (one row per class range or per class instance): built once per frame, then
    one vectorised check per crop."""

    def __init__(self, classes, rule: OpenSetRule):
        self.n = len(classes)
        m = rule.extent_margin
        ranged = [(c, rule.extents[n]) for c, n in enumerate(classes) if n not in rule.dims and n in rule.extents]
        self.r_cls = np.array([c for c, _ in ranged], int)
        self.r_lo = np.array([np.asarray(lo) - m for _, (lo, _) in ranged]).reshape(-1, 3)
        self.r_hi = np.array([np.asarray(hi) + m for _, (_, hi) in ranged]).reshape(-1, 3)
        inst = [(c, d) for c, n in enumerate(classes) for d in rule.dims.get(n, ())]
        self.d_cls = np.array([c for c, _ in inst], int)
        t = np.array([d for _, d in inst], float).reshape(-1, 3)
        shrink = np.broadcast_to(np.asarray(rule.size_tolerance[0], float), (3,))
        self.d_lo = t * (1.0 - shrink) - VOXEL
        self.d_hi = t * (1.0 + float(rule.size_tolerance[1])) + VOXEL
        self.d_any = np.zeros(self.n, bool)
        self.d_any[self.d_cls] = True

    def fit(self, extent) -> np.ndarray:
        fit = np.ones(self.n, bool)
        if len(self.r_cls):
            e = np.asarray(table_extent(extent))
            fit[self.r_cls] = np.all((self.r_lo <= e) & (e <= self.r_hi), axis=1)
        if len(self.d_cls):
            m = np.asarray(sorted_dims(extent))
            ok = np.all((self.d_lo <= m) & (m <= self.d_hi), axis=1)
            hit = np.zeros(self.n, bool)
            np.logical_or.at(hit, self.d_cls, ok)
            fit[self.d_any] = hit[self.d_any]
        return fit


def gate(classes, rule: OpenSetRule, probs: np.ndarray, extents=None) -> np.ndarray:
    """Class probabilities restricted to the classes each object's size fits, renormalised (an all-zero row:
    no class fits). Rows without an extent (None, or no extents at all) are returned unchanged."""
    probs = np.asarray(probs, np.float64)
    if extents is None:
        return probs
    out = probs.copy()
    table = SizeTable(classes, rule)  # once per frame
    for i, ext in enumerate(extents):
        if ext is None:
            continue
        p = np.where(table.fit(ext), probs[i], 0.0)
        total = p.sum()
        out[i] = p / total if total > 0 else 0.0
    return out


def decide(classes, rule: OpenSetRule, probs: np.ndarray, cosine: np.ndarray | None = None,
           extents=None) -> list[tuple[str, float, bool]]:
    """(label, score, known) per crop. With extents (metres, None entries allowed) the probabilities are first
    restricted to the size-compatible classes (``gate``); no such class -> unknown. Then the top class is known
    only if its probability >= ``rule.min_prob`` and its prototype cosine >= the class's threshold
    (``rule.cosine_threshold``: ``class_cosine[name]`` where given, else ``min_cosine``)."""
    gated = gate(classes, rule, probs, extents)
    out = []
    for i, p in enumerate(gated):
        k = int(np.argmax(p))
        score = float(p[k])
        known = score > 0 and score >= rule.min_prob
        if known and cosine is not None:
            known = float(cosine[i, k]) >= rule.cosine_threshold(classes[k])
        out.append((classes[k], score, True) if known else (UNKNOWN, score, False))
    return out


def checked_inputs(color, crops, extents=None) -> tuple[np.ndarray, list]:
    """(colour image, crop list) for `Classifier.classify`; ValueError naming what is wrong with them."""
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"colour image must be HxWx3 uint8 RGB, got {color.dtype} {color.shape}")
    crops = list(crops)
    if extents is not None and len(extents) != len(crops):
        raise ValueError(f"got {len(extents)} extents for {len(crops)} crops")
    return color, crops


class Classifier:
    """A trained model directory, ready to classify crops.

    Attributes: ``classes`` (list of names), ``border`` (crop border ratio the model was trained with),
    ``input_size`` (pixels), ``info`` (the parsed labels.json), ``threads`` (onnxruntime intra-op threads),
    ``enrolled`` (classes added by ``geomdet enroll``: name -> prototype, threshold, sizes; see enroll.py),
    ``prototypes`` (None, or several prototypes per class from MODEL_DIR/prototypes.npz: (class index, unit
    vectors); the cosine test then uses the nearest of a class's prototypes, see prototypes.py).
    """

    def __init__(self, info: ModelInfo, session, threads: int, enrolled: dict | None = None,
                 prototypes: tuple[np.ndarray, np.ndarray] | None = None):
        self.info = info
        self.enrolled = enrolled or {}
        self.prototypes = prototypes
        self.session = session
        self.threads = threads
        self.classes = list(info.classes)
        self.border = info.border
        self.input_size = info.input_size
        self._outputs = [o.name for o in session.get_outputs()]
        self._has_cosine = "cosine" in self._outputs

    @classmethod
    def load(cls, model_dir: str | Path | None = None, threads: int | None = None) -> "Classifier":
        """Open a model directory (default: the shipped model; a shipped model's name such as ``"effnet"`` works
        too, see ``resolve_model_dir``). threads: onnxruntime intra-op threads
        (default: min(2, CPU count)). Raises ModelDirError naming what is missing or corrupt."""
        import onnxruntime as ort

        info, onnx_path = modelfile.read(resolve_model_dir(model_dir))
        threads = threads if threads is not None else min(2, os.cpu_count() or 1)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, int(threads))
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            session = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for unreadable graphs
            raise ModelDirError(f"{onnx_path} is not a loadable ONNX model: {e}") from e
        inp = session.get_inputs()
        outs = {o.name: o for o in session.get_outputs()}
        if len(inp) != 1 or inp[0].name != "image" or "probs" not in outs:
            raise ModelDirError(f"{onnx_path}: expected input 'image' and output 'probs' (a geomdet graph)")
        shape = inp[0].shape
        if len(shape) != 4 or shape[1] != info.input_size or shape[2] != info.input_size or shape[3] != 3:
            raise ModelDirError(f"{onnx_path}: input shape {shape} does not match labels.json input_size "
                                f"{info.input_size}")
        n_out = outs["probs"].shape[-1]
        if isinstance(n_out, int) and n_out != len(info.classes):
            raise ModelDirError(f"{onnx_path} has {n_out} outputs but labels.json lists {len(info.classes)} classes")
        from .enroll import read_enrolled
        from .prototypes import PROTOTYPES_FILE, read_prototypes

        try:
            enrolled = read_enrolled(resolve_model_dir(model_dir))
            prototypes = read_prototypes(resolve_model_dir(model_dir), info.classes)
        except ValueError as e:
            raise ModelDirError(str(e)) from None
        for needs, name in ((enrolled, "enrolled.json"), (prototypes, PROTOTYPES_FILE)):
            if needs and "features" not in outs:
                raise ModelDirError(f"{onnx_path} has no 'features' output, which {name} needs")
        if prototypes is not None and outs["features"].shape[-1] != prototypes[1].shape[1]:
            raise ModelDirError(f"{PROTOTYPES_FILE}: {prototypes[1].shape[1]}-d prototypes for "
                                f"{outs['features'].shape[-1]}-d features")
        return cls(info, session, int(threads), enrolled, prototypes)

    def scores(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """Run the graph on float32 (N, S, S, 3) raw RGB crops: {"probs", "features"[, "cosine"]}; with
        prototypes, "cosine" is the nearest-prototype cosine and the graph's own (to the class mean) is
        "cosine_mean"."""
        if len(images) == 0:
            n = len(self.classes)
            return {"probs": np.zeros((0, n), np.float32), "cosine": np.zeros((0, n), np.float32)}
        res = dict(zip(self._outputs, self.session.run(self._outputs,
                                                       {"image": np.ascontiguousarray(images, dtype=np.float32)})))
        return self.with_prototypes(res)

    def with_prototypes(self, res: dict) -> dict:
        """The graph's outputs with "cosine" to the nearest of each class's prototypes where the model has
        several (the graph's own cosine kept as "cosine_mean"); unchanged otherwise. Also used by the GPU path."""
        if self.prototypes is None:
            return res
        from .prototypes import class_cosine

        res = dict(res)
        if "cosine" in res:
            res["cosine_mean"] = res["cosine"]
        res["cosine"] = class_cosine(res["features"], *self.prototypes, len(self.classes)).astype(np.float32)
        return res

    def decide(self, probs: np.ndarray, cosine: np.ndarray | None = None,
               extents=None) -> list[tuple[str, float, bool]]:
        """Apply this model's open-set rule (see ``decide``)."""
        return decide(self.classes, self.info.open_set, probs, cosine, extents)

    def classify(self, color: np.ndarray, crops, extents=None) -> list[tuple[str, float, bool]]:
        """Classify pixel boxes [u0, v0, u1, v1] (u1, v1 exclusive) of an HxWx3 uint8 RGB image in one batch.

        extents: optional per-crop object size (width, depth, height) in metres in the table frame (the
        pipeline's ``DetectedObject.extent``); enables the size check of the open-set rule.
        Returns (label, score, known) per crop; rejected or empty crops come back ("unknown", score, False).
        """
        color, crops = checked_inputs(color, crops, extents)
        if not crops:
            return []
        images, valid = batch(color, crops, self.input_size)
        res = self.scores(images[valid])
        ext = [extents[i] for i in np.flatnonzero(valid)] if extents is not None else None
        out = self.decide(res["probs"], res.get("cosine"), ext)
        if self.enrolled and len(out):
            out = self._enrolled(out, res, ext)
        decided = iter(out)
        return [next(decided) if v else (UNKNOWN, 0.0, False) for v in valid]

    def _enrolled(self, decided, res, extents):
        """Rename crops that match an enrolled class: cosine to its prototype >= its threshold, size within the
        model's tolerance of one of its views (when extents are known), and closer to it than to the prototype of
        the class the model named."""
        names = list(self.enrolled)
        protos = np.stack([self.enrolled[n]["prototype"] for n in names])
        f = res["features"]
        cos = (f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)) @ protos.T
        shrink, grow = self.info.open_set.size_tolerance
        if shrink == 0 and grow == 0:
            shrink, grow = ENROLLED_TOLERANCE
        out = []
        for i, (label, score, known) in enumerate(decided):
            best, best_cos = None, -1.0
            for j, n in enumerate(names):
                e = self.enrolled[n]
                if cos[i, j] < e["min_cosine"] or cos[i, j] <= best_cos:
                    continue
                if extents is not None and extents[i] is not None and e["dims"] and not any(
                        fits(extents[i], d, shrink, grow) for d in e["dims"]):
                    continue
                best, best_cos = n, float(cos[i, j])
            own_cos = res.get("cosine_mean", res.get("cosine"))  # an enrolled prototype is one mean, as is this
            own = float(own_cos[i, self.classes.index(label)]) if known and own_cos is not None else -1.0
            out.append((best, best_cos, True) if best is not None and best_cos > own else (label, score, known))
        return out


def classify_objects(classifier, color: np.ndarray, objects: list) -> None:
    """The pipeline's classify stage: label, score and known of each DetectedObject from its crop of the RGB
    `color` image and its table-frame extent, in one batch (`classifier`: any object with Classifier.classify)."""
    names = classifier.classify(color, [o.crop for o in objects], extents=[o.extent for o in objects])
    for obj, (label, score, known) in zip(objects, names):
        obj.label, obj.score, obj.known = label, float(score), bool(known)
