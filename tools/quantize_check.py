"""Fidelity of a quantized model against its float original: top-1 agreement, accuracy where labels are known and
the cosine between the two graphs' ``features`` embeddings, on held-out crop sets and on the crops of real frames'
proposals.

    python tools/quantize_check.py geomdet/models/effnet models/effnet-int8 --held-out /tmp/i13/crops_ho \
        --frames ../shared/data/real-dev/posecnn-nv ../shared/data/real-dev/m2t2 ...

Both models see the same prepared crops (PNG -> RGB -> `preprocess.resize`; real crops cut by `preprocess.batch`
from each proposal's box grown by the model's border), so any difference is the graph's.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geomdet.recognition import Classifier
from geomdet.recognition.preprocess import batch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_prototypes import load_crops  # noqa: E402


def real_crops(frame_dirs, size: int, border: float) -> np.ndarray:
    """float32 (N, size, size, 3) crops of every proposal of every frame in ``frame_dirs``."""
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
            if len(boxes):
                crops = grow_boxes(boxes, border, camera.color.width, camera.color.height).tolist()
                images, valid = batch(frame.color, crops, size)
                out.append(images[valid])
    return np.concatenate(out) if out else np.zeros((0, size, size, 3), np.float32)


def compare(a: Classifier, b: Classifier, images: np.ndarray, labels=None, chunk: int = 64) -> dict:
    """Agreement of a and b on float32 crops (and each one's accuracy where labels are given)."""
    ra, rb = {"probs": [], "features": []}, {"probs": [], "features": []}
    for i in range(0, len(images), chunk):
        for clf, r in ((a, ra), (b, rb)):
            res = clf.scores(images[i:i + chunk])
            r["probs"].append(res["probs"])
            r["features"].append(res["features"])
    pa, pb = np.concatenate(ra["probs"]), np.concatenate(rb["probs"])
    fa, fb = np.concatenate(ra["features"]), np.concatenate(rb["features"])
    unit = lambda f: f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)  # noqa: E731
    cos = np.sum(unit(fa) * unit(fb), axis=1)
    out = {"crops": int(len(images)), "top1_agreement": float(np.mean(pa.argmax(1) == pb.argmax(1))),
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
        x, y, _ = load_crops(a.held_out, fa.classes, qb.input_size)
        result["held_out"] = compare(fa, qb, x.astype(np.float32), y)
    if a.frames:
        result["real"] = compare(fa, qb, real_crops(a.frames, qb.input_size, qb.border))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
