"""`geomdet enroll`: add an object as a class from the user's own camera, without retraining (the paper's
Algorithm 2, made quick).

The object stands alone on the table; for every frame with exactly one proposal its crop is cut with the model's
border and, with a few augmented copies (``augment.CAMERA``: pose, colour, camera effects), run through the
model's frozen graph. The mean unit embedding (``features`` output) becomes the class's prototype, and the
proposals' measured extents its size. Both go into ``MODEL_DIR/enrolled.json``, which ``Classifier`` reads:

    {"format": "geomdet-enrolled/1",
     "classes": {"mug_blue": {"prototype": [...], "min_cosine": 0.8, "dims": [[l, m, s], ...], "views": 20,
                              "source": "...", "created": "..."}}}

A crop is named an enrolled class when its cosine to that prototype reaches the class's ``min_cosine`` (the
model's own threshold, or ``--min-cosine``), its size fits one of the enrolled views' sizes
(``sizes.fits`` with the model's size tolerance) and it is closer to the enrolled prototype than to the
prototype of the class the model itself names (see ``Classifier.classify``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ENROLLED_FILE = "enrolled.json"
FORMAT = "geomdet-enrolled/1"
AUGMENTED = 4  # augmented copies per view


def read_enrolled(model_dir: str | Path) -> dict:
    """The enrolled classes of a model directory: name -> {"prototype": (D,) unit float32, "min_cosine",
    "dims": [(3,) sorted metres], ...}; {} when there is no enrolled.json. Raises ValueError when it is corrupt."""
    path = Path(model_dir) / ENROLLED_FILE
    if not path.is_file():
        return {}
    try:
        raw = json.loads(path.read_text())
        if raw.get("format") != FORMAT:
            raise ValueError(f"format must be {FORMAT!r}")
        out = {}
        for name, c in raw["classes"].items():
            p = np.asarray(c["prototype"], np.float32)
            if p.ndim != 1 or not np.isfinite(p).all() or np.linalg.norm(p) == 0:
                raise ValueError(f"class {name!r}: prototype must be a non-zero vector")
            out[str(name)] = {**c, "prototype": p / np.linalg.norm(p), "min_cosine": float(c["min_cosine"]),
                              "dims": [tuple(float(x) for x in d) for d in c.get("dims", [])]}
        return out
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path} is not a valid enrolment file: {e}") from None


def views(frames, pipe, border: float):
    """(crop RGB, extent metres) of every frame with exactly one proposal; also counts of the skipped frames."""
    from ..proposals.objects import grow_boxes

    out, skipped = [], {}
    for name, frame, _ in frames:
        if frame.color is None:
            skipped["without colour"] = skipped.get("without colour", 0) + 1
            continue
        det = pipe.detect(frame)
        if len(det.objects) != 1:
            key = "with no proposal" if not det.objects else "with several proposals"
            skipped[key] = skipped.get(key, 0) + 1
            continue
        o = det.objects[0]
        h, w = frame.color.shape[:2]
        u0, v0, u1, v1 = grow_boxes(np.array([o.box]), border, w, h)[0]
        if u1 > u0 and v1 > v0:
            out.append((frame.color[v0:v1, u0:u1], list(o.extent)))
    return out, skipped


def enroll(clf, crops: list, label: str, min_cosine: float | None = None, seed: int = 0) -> dict:
    """The enrolled-class record of ``label`` from (crop, extent) views: prototype = unit mean of the unit
    embeddings of each crop and AUGMENTED augmented copies."""
    from .augment import CAMERA, augment
    from .preprocess import resize

    if not crops:
        raise ValueError("no usable view of the object (every frame had no or several proposals)")
    size = clf.input_size
    clean = np.stack([resize(np.ascontiguousarray(c), size) for c, _ in crops])
    rng = np.random.default_rng(seed)
    batch = [clean.astype(np.float32)] + [augment(clean, rng, CAMERA) for _ in range(AUGMENTED)]
    feats = np.concatenate([clf.scores(b)["features"] for b in batch])
    unit = feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-12)
    proto = unit.mean(0)
    proto /= np.linalg.norm(proto)
    return {"prototype": [round(float(x), 6) for x in proto],
            "min_cosine": float(clf.info.open_set.min_cosine if min_cosine is None else min_cosine),
            "dims": [sorted((round(float(x), 4) for x in e), reverse=True) for _, e in crops],
            "views": len(crops), "view_cosine_min": round(float((unit @ proto).min()), 4)}


def write_enrolled(model_dir: str | Path, label: str, record: dict) -> Path:
    """Add or replace ``label`` in MODEL_DIR/enrolled.json."""
    path = Path(model_dir) / ENROLLED_FILE
    raw = json.loads(path.read_text()) if path.is_file() else {"format": FORMAT, "classes": {}}
    raw["classes"][label] = record
    path.write_text(json.dumps(raw, indent=1) + "\n")
    return path
