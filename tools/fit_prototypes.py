"""Several prototypes per class for a model directory (geomdet.recognition.prototypes), and the cosine threshold
recalibrated for them, without retraining the network.

    python tools/fit_prototypes.py MODEL_DIR --crops data/crops crops_clutter --held-out crops_ho --k 8

The embeddings of the --crops sets (clean + --augmented CAMERA copies of each crop) are clustered per class
(spherical k-means, --k per class) into MODEL_DIR/prototypes.npz; `open_set.min_cosine` in labels.json is set
to the --quantile of the held-out crops' (clean + augmented) cosine to their own class's nearest prototype, the
rule the shipped threshold was calibrated by (1 %); the one-prototype threshold is kept in
`training.prototypes.min_cosine_single`.
Crop sets: DATASET/CLASS/*.png (geomdet collect); a folder named `unknown` is skipped.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from geomdet.recognition import Classifier
from geomdet.recognition.preprocess import resize
from geomdet.recognition.prototypes import class_cosine, embed, fit_prototypes, write_prototypes


def load_crops(roots, classes, size: int) -> tuple[np.ndarray, np.ndarray]:
    """uint8 (N, size, size, 3) RGB crops and class indices of every CLASS/*.png under the roots."""
    images, labels = [], []
    for root in roots:
        for c, name in enumerate(classes):
            files = sorted((Path(root) / name).glob("*.png"))
            for f in tqdm(files, desc=f"{Path(root).name}/{name}", file=sys.stderr, leave=False):
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise OSError(f"cannot read {f}")
                images.append(resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), size))
                labels.append(c)
    if not images:
        raise SystemExit(f"no crops of the model's classes under {', '.join(map(str, roots))}")
    return np.stack(images), np.array(labels)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="model directory (written into)")
    ap.add_argument("--crops", nargs="+", required=True, help="crop sets the prototypes are fitted on")
    ap.add_argument("--held-out", nargs="+", required=True, help="crop sets the threshold is calibrated on")
    ap.add_argument("--k", type=int, default=8, help="prototypes per class (default 8)")
    ap.add_argument("--augmented", type=int, default=3, help="CAMERA-augmented copies per crop (default 3)")
    ap.add_argument("--quantile", type=float, default=0.01, help="held-out own-class cosine quantile (0.01)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    clf = Classifier.load(a.model)
    x, y = load_crops(a.crops, clf.classes, clf.input_size)
    f = embed(clf, x, a.augmented, a.seed)
    index, vectors = fit_prototypes(f, np.tile(y, 1 + a.augmented), len(clf.classes), a.k, a.seed)
    hx, hy = load_crops(a.held_out, clf.classes, clf.input_size)
    hf = embed(clf, hx, a.augmented, a.seed + 1)
    own = class_cosine(hf, index, vectors, len(clf.classes))[np.arange(len(hf)), np.tile(hy, 1 + a.augmented)]
    threshold = float(np.quantile(own, a.quantile))
    write_prototypes(a.model, index, vectors, clf.classes)
    lp = a.model / "labels.json"
    raw = json.loads(lp.read_text())
    single = raw.get("training", {}).get("prototypes", {}).get("min_cosine_single", raw["open_set"]["min_cosine"])
    raw["open_set"]["min_cosine"] = round(threshold, 4)
    raw.setdefault("training", {})["prototypes"] = {
        "k": a.k, "augmented": a.augmented, "fitted_on": len(f), "calibrated_on": len(hf), "quantile": a.quantile,
        "min_cosine_single": single}
    lp.write_text(json.dumps(raw, indent=1) + "\n")
    print(f"{len(vectors)} prototypes ({a.k} per class) from {len(f)} embeddings; min_cosine {threshold:.4f} "
          f"({a.quantile:.0%} of {len(hf)} held-out views)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
