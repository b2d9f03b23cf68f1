"""Fidelity of a quantized model against its float original: top-1 agreement, accuracy where labels are known and
the cosine between the two graphs' ``features`` embeddings, on held-out crop sets and on the crops of real frames'
proposals.

    python tools/quantize_check.py geomdet/models/effnet models/effnet-int8 --held-out /tmp/i13/crops_ho \
        --frames ../shared/data/real-dev/posecnn-nv ../shared/data/real-dev/m2t2 ...

Both models see the same crops (held-out PNGs; real crops cut from each proposal's box grown by the border), each
resized to its model's input as at run time; at the same input size any difference is the graph's.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geomdet.recognition import Classifier
from geomdet.recognition.preprocess import cut, resize

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_prototypes import load_crops  # noqa: E402


def real_crops(frame_dirs, border: float) -> list[np.ndarray]:
    """The uint8 pixels of every proposal's box grown by ``border`` in every frame of ``frame_dirs``."""
    from geomdet.camera import CameraModel
    from geomdet.frame import find_frames, load_png_pair
    from geomdet.pipeline import Pipeline
    from geomdet.proposals.objects import grow_boxes

    pipe = Pipeline()
    pipe.warmup()
    out = []
    for d in frame_dirs:
        camera = CameraModel.load(Path(d) / "camera.json")
        for _, cp, dp in tqdm(find_frames(d), desc=Path(d).name, file=sys.stderr, leave=False):
            frame = load_png_pair(cp, dp, camera)
            boxes = np.array([o.box for o in pipe.detect(frame).objects], np.int64).reshape(-1, 4)
            for box in grow_boxes(boxes, border, camera.color.width, camera.color.height).tolist():
                c = cut(frame.color, box)
                if c is not None:
                    out.append(c.copy())
    return out


def at_size(crops, size: int) -> np.ndarray:
    """float32 (N, size, size, 3): each crop resized as at run time."""
    return np.stack([resize(c, size) for c in crops]).astype(np.float32)


def compare(a: Classifier, b: Classifier, xa: np.ndarray, xb: np.ndarray, labels=None, chunk: int = 64) -> dict:
    """Agreement of a and b on the same crops prepared for each (xa, xb: float32 at each model's input size), and
    each one's accuracy where labels are given."""
    ra, rb = {"probs": [], "features": []}, {"probs": [], "features": []}
    for i in range(0, len(xa), chunk):
        for clf, x, r in ((a, xa, ra), (b, xb, rb)):
            res = clf.scores(x[i:i + chunk])
            r["probs"].append(res["probs"])
            r["features"].append(res["features"])
    pa, pb = np.concatenate(ra["probs"]), np.concatenate(rb["probs"])
    fa, fb = np.concatenate(ra["features"]), np.concatenate(rb["features"])
    unit = lambda f: f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)  # noqa: E731
    cos = np.sum(unit(fa) * unit(fb), axis=1)
    out = {"crops": int(len(xa)), "top1_agreement": float(np.mean(pa.argmax(1) == pb.argmax(1))),
           "embedding_cosine_median": float(np.median(cos)), "embedding_cosine_p01": float(np.quantile(cos, 0.01)),
           "embedding_cosine_min": float(cos.min()), "max_prob_abs_diff_median": float(np.median(np.abs(
               pa.max(1) - pb.max(1))))}
    if labels is not None:
        out["accuracy_a"] = float(np.mean(pa.argmax(1) == labels))
        out["accuracy_b"] = float(np.mean(pb.argmax(1) == labels))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("float_model", help="float model directory (or shipped name)")
    ap.add_argument("quant_model", help="quantized model directory")
    ap.add_argument("--held-out", nargs="*", default=[], help="labelled crop sets DATASET/CLASS/*.png")
    ap.add_argument("--frames", nargs="*", default=[], help="real frame folders (every frame's proposals)")
    a = ap.parse_args(argv)
    fa, qb = Classifier.load(a.float_model), Classifier.load(a.quant_model)
    result = {"float": str(a.float_model), "quantized": str(a.quant_model)}
    if a.held_out:
        xa, y, _ = load_crops(a.held_out, fa.classes, fa.input_size)
        xb, _, _ = load_crops(a.held_out, fa.classes, qb.input_size)
        result["held_out"] = compare(fa, qb, xa.astype(np.float32), xb.astype(np.float32), y)
    if a.frames:
        crops = real_crops(a.frames, qb.border)
        result["real"] = compare(fa, qb, at_size(crops, fa.input_size), at_size(crops, qb.input_size))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
