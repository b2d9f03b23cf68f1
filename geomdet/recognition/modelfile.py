"""The model directory: ``model.onnx`` + ``labels.json`` (classes, preprocessing, open-set rule).

labels.json::

    {"format": "geomdet-classifier/1", "arch": "small", "model": "model.onnx",
     "classes": ["apple", ...], "input_size": 64, "border": 0.4,
     "input": {"layout": "NHWC", "color": "RGB", "dtype": "float32", "range": [0, 255],
               "resize": "stretch; area when shrinking, bilinear when enlarging"},
     "normalisation": {"mean": [127.5, ...], "std": [127.5, ...], "in_graph": true},
     "open_set": {"min_prob": 0.5, "min_cosine": 0.85, "extent_margin": 0.01,
                  "extents": {"apple": [[lmin, smin, hmin], [lmax, smax, hmax]], ...}},
     "training": {...}}

``open_set`` (see ``classifier.decide``): when the caller passes the object's table-frame extent (metres), the
probabilities are first restricted to the classes whose ``extents`` range, widened by ``extent_margin`` metres,
holds it; then a crop is known when its top probability >= min_prob and its embedding's cosine similarity to that
class's prototype >= min_cosine (or that class's entry in the optional ``class_cosine`` map). Otherwise it is
``unknown``. With ``dims`` (class -> physical sizes, metres) and ``size_tolerance`` ({"shrink", "grow"}) a class's
size test is pose-free instead (``sizes.fits``: sorted measured sides against sorted true sides), for objects
lying on any face and measured by real depth.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

FORMAT = "geomdet-classifier/1"
LABELS_FILE = "labels.json"
MODEL_FILE = "model.onnx"
UNKNOWN = "unknown"


class ModelDirError(ValueError):
    """A model directory is missing, incomplete or corrupt."""


@dataclass(frozen=True)
class OpenSetRule:
    """Unknown-object rejection (see module docstring). min_prob, min_cosine: dimensionless; extent_margin:
    metres; extents: class -> ((longer side, shorter side, height) min, (...) max) in metres; class_cosine:
    optional class -> cosine threshold that replaces ``min_cosine`` for that class (a class whose held-out crops
    sit tightly around their prototype gets a tighter threshold than the global one); dims: optional class ->
    physical dimensions of each of its instances (metres, sorted largest first) that replace the class's ``extents`` range by the
    pose-free test of ``sizes.fits`` with ``size_tolerance`` = (shrink, grow), both relative (shrink: one value or one per sorted side), calibrated on
    real depth."""

    min_prob: float = 0.5
    min_cosine: float = -1.0
    extent_margin: float = 0.01
    extents: dict = field(default_factory=dict)
    class_cosine: dict = field(default_factory=dict)
    dims: dict = field(default_factory=dict)
    size_tolerance: tuple = (0.0, 0.0)

    def cosine_threshold(self, name: str) -> float:
        """The cosine a crop named ``name`` must reach to be known."""
        return float(self.class_cosine.get(name, self.min_cosine))

    def to_dict(self) -> dict:
        out = {"min_prob": float(self.min_prob), "min_cosine": float(self.min_cosine),
               "extent_margin": float(self.extent_margin),
               "extents": {k: [[round(float(x), 5) for x in lo], [round(float(x), 5) for x in hi]]
                           for k, (lo, hi) in self.extents.items()}}
        if self.class_cosine:
            out["class_cosine"] = {k: round(float(v), 6) for k, v in self.class_cosine.items()}
        if self.dims:
            out["dims"] = {k: [[round(float(x), 5) for x in r] for r in v] for k, v in self.dims.items()}
            shrink = self.size_tolerance[0]
            up = lambda x: math.ceil(float(x) * 1e4) / 1e4  # noqa: E731  (written rounded up: never tighter)
            out["size_tolerance"] = {"shrink": [up(x) for x in shrink] if isinstance(shrink, (list, tuple))
                                     else up(shrink), "grow": up(self.size_tolerance[1])}
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "OpenSetRule":
        ext = {str(k): (tuple(float(x) for x in v[0]), tuple(float(x) for x in v[1]))
               for k, v in (d.get("extents") or {}).items()}
        cc = {str(k): float(v) for k, v in (d.get("class_cosine") or {}).items()}
        dims = {}
        for k, v in (d.get("dims") or {}).items():
            rows = v if v and isinstance(v[0], (list, tuple)) else [v]
            dims[str(k)] = tuple(tuple(sorted((float(x) for x in r), reverse=True)) for r in rows)
            if any(len(r) != 3 or min(r) <= 0 for r in dims[str(k)]):
                raise ValueError(f"open_set.dims[{k!r}]: each instance needs three positive sizes in metres")
        tol = d.get("size_tolerance") or {}
        return cls(float(d.get("min_prob", 0.5)), float(d.get("min_cosine", -1.0)),
                   float(d.get("extent_margin", 0.01)), ext, cc, dims,
                   (_shrink(tol.get("shrink", 0.0)), float(tol.get("grow", 0.0))))


def _shrink(x):
    """size_tolerance.shrink: one number, or three (one per sorted side, largest first)."""
    if isinstance(x, (list, tuple)):
        if len(x) != 3:
            raise ValueError("open_set.size_tolerance.shrink: one number or three")
        return tuple(float(v) for v in x)
    return float(x)


@dataclass(frozen=True)
class ModelInfo:
    """Parsed labels.json. border: crop border ratio the crops were cut with (paper 0.4); input_size: pixels."""

    arch: str
    classes: tuple[str, ...]
    input_size: int
    border: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    open_set: OpenSetRule
    model_file: str = MODEL_FILE
    training: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"format": FORMAT, "arch": self.arch, "model": self.model_file, "classes": list(self.classes),
                "input_size": int(self.input_size), "border": float(self.border),
                "input": {"layout": "NHWC", "color": "RGB", "dtype": "float32", "range": [0, 255],
                          "resize": "stretch; area when shrinking, bilinear when enlarging"},
                "normalisation": {"mean": list(self.mean), "std": list(self.std), "in_graph": True},
                "open_set": self.open_set.to_dict(), "training": self.training}


def write(model_dir: str | Path, info: ModelInfo, onnx_bytes: bytes) -> Path:
    """Write model.onnx and labels.json into model_dir (created if needed)."""
    d = Path(model_dir)
    d.mkdir(parents=True, exist_ok=True)
    (d / info.model_file).write_bytes(onnx_bytes)
    (d / LABELS_FILE).write_text(json.dumps(info.to_dict(), indent=1) + "\n")
    return d


def read(model_dir: str | Path) -> tuple[ModelInfo, Path]:
    """Parse and validate ``model_dir/labels.json``; return it and the ONNX path (checked to exist)."""
    d = Path(model_dir)
    if not d.is_dir():
        raise ModelDirError(f"model directory not found: {d}")
    lp = d / LABELS_FILE
    if not lp.is_file():
        raise ModelDirError(f"{d} has no {LABELS_FILE} (a model directory holds {MODEL_FILE} + {LABELS_FILE}; "
                            f"make one with `geomdet train`)")
    try:
        raw = json.loads(lp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelDirError(f"{lp} is not valid JSON: {e}") from e
    if not isinstance(raw, dict):
        raise ModelDirError(f"{lp} must hold a JSON object")
    if raw.get("format") != FORMAT:
        raise ModelDirError(f"{lp}: format must be {FORMAT!r}, got {raw.get('format')!r}")
    missing = [k for k in ("arch", "classes", "input_size", "border", "normalisation") if k not in raw]
    if missing:
        raise ModelDirError(f"{lp} is missing field(s): {', '.join(missing)}")
    classes = raw["classes"]
    if (not isinstance(classes, list) or not classes or not all(isinstance(c, str) and c for c in classes)
            or len(set(classes)) != len(classes) or UNKNOWN in classes):
        raise ModelDirError(f"{lp}: classes must be a non-empty list of distinct names (not {UNKNOWN!r})")
    size = raw["input_size"]
    if not isinstance(size, int) or isinstance(size, bool) or size < 8:
        raise ModelDirError(f"{lp}: input_size must be an integer >= 8, got {size!r}")
    border = raw["border"]
    if not isinstance(border, (int, float)) or isinstance(border, bool) or not math.isfinite(border) or border < 0:
        raise ModelDirError(f"{lp}: border must be a number >= 0, got {border!r}")
    norm = raw["normalisation"]
    try:
        mean, std = tuple(float(x) for x in norm["mean"]), tuple(float(x) for x in norm["std"])
        open_set = OpenSetRule.from_dict(raw.get("open_set") or {})
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ModelDirError(f"{lp}: malformed normalisation or open_set block: {e}") from e
    if len(mean) != 3 or len(std) != 3:
        raise ModelDirError(f"{lp}: normalisation mean/std need 3 values each")
    model_file = str(raw.get("model", MODEL_FILE))
    mp = d / model_file
    if not mp.is_file():
        raise ModelDirError(f"{d} has no {model_file} (labels.json names it as the ONNX graph)")
    info = ModelInfo(str(raw["arch"]), tuple(classes), size, float(border), mean, std, open_set, model_file,
                     raw.get("training") or {})
    return info, mp
