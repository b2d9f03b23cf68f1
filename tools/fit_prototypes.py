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
from geomdet.recognition.augment import real_background
from geomdet.recognition.preprocess import resize
from geomdet.recognition.prototypes import class_cosine, embed, fit_prototypes, write_prototypes


def load_crops(roots, classes, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint8 (N, size, size, 3) RGB crops, class indices and each crop's tight box in its size x size pixels
    (from metadata.jsonl's box and crop; the whole crop where a file has no record) of every CLASS/*.png."""
    images, labels, boxes = [], [], []
    for root in roots:
        for c, name in enumerate(classes):
            folder = Path(root) / name
            meta = {}
            if (folder / "metadata.jsonl").is_file():
                for line in (folder / "metadata.jsonl").read_text().splitlines():
                    if line.strip():
                        row = json.loads(line)
                        meta[row["file"]] = row
            for f in tqdm(sorted(folder.glob("*.png")), desc=f"{Path(root).name}/{name}", file=sys.stderr,
                          leave=False):
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise OSError(f"cannot read {f}")
                images.append(resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), size))
                labels.append(c)
                row = meta.get(f.name)
                if row and "box" in row and "crop" in row:
                    (b0, b1, b2, b3), (c0, c1, c2, c3) = row["box"], row["crop"]
                    sx, sy = size / max(c2 - c0, 1), size / max(c3 - c1, 1)
                    boxes.append([(b0 - c0) * sx, (b1 - c1) * sy, (b2 - c0) * sx, (b3 - c1) * sy])
                else:
                    boxes.append([0, 0, size, size])
    if not images:
        raise SystemExit(f"no crops of the model's classes under {', '.join(map(str, roots))}")
    return np.stack(images), np.array(labels), np.array(boxes, float)


def load_backgrounds(paths) -> list[np.ndarray]:
    """RGB photographs to paste behind crops (read here, never copied anywhere)."""
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise OSError(f"cannot read background {p}")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="model directory (written into)")
    ap.add_argument("--crops", nargs="+", required=True, help="crop sets the prototypes are fitted on")
    ap.add_argument("--held-out", nargs="+", required=True, help="crop sets the threshold is calibrated on")
    ap.add_argument("--k", type=int, default=8, help="prototypes per class (default 8)")
    ap.add_argument("--augmented", type=int, default=3, help="CAMERA-augmented copies per crop (default 3)")
    ap.add_argument("--quantile", type=float, default=0.01, help="held-out own-class cosine quantile (0.01)")
    ap.add_argument("--backgrounds", nargs="*", default=[], help="real photographs (e.g. mOSD *-color.png) "
                    "pasted around the tight box of the augmented copies of the --crops")
    ap.add_argument("--background-p", type=float, default=0.5, help="share of augmented copies given one (0.5)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    clf = Classifier.load(a.model)
    x, y, boxes = load_crops(a.crops, clf.classes, clf.input_size)
    prepare = None
    if a.backgrounds:
        bgs = load_backgrounds(a.backgrounds)
        prepare = lambda crops, rng: real_background(crops, boxes, bgs, rng, a.background_p)  # noqa: E731
    f = embed(clf, x, a.augmented, a.seed, prepare=prepare)
    index, vectors = fit_prototypes(f, np.tile(y, 1 + a.augmented), len(clf.classes), a.k, a.seed)
    hx, hy, _ = load_crops(a.held_out, clf.classes, clf.input_size)
    hf = embed(clf, hx, a.augmented, a.seed + 1)
    own = class_cosine(hf, index, vectors, len(clf.classes))[np.arange(len(hf)), np.tile(hy, 1 + a.augmented)]
    threshold = float(np.quantile(own, a.quantile))
    write_prototypes(a.model, index, vectors, clf.classes)
    lp = a.model / "labels.json"
    raw = json.loads(lp.read_text())
    single = raw.get("training", {}).get("prototypes", {}).get("min_cosine_single", raw["open_set"]["min_cosine"])
    raw["open_set"]["min_cosine"] = round(threshold, 4)
    raw.setdefault("training", {})["prototypes"] = {
        "k": a.k, "augmented": a.augmented, "fitted_on": len(f), "backgrounds": len(a.backgrounds),
        "background_p": a.background_p if a.backgrounds else 0.0, "calibrated_on": len(hf), "quantile": a.quantile,
        "min_cosine_single": single}
    lp.write_text(json.dumps(raw, indent=1) + "\n")
    print(f"{len(vectors)} prototypes ({a.k} per class) from {len(f)} embeddings; min_cosine {threshold:.4f} "
          f"({a.quantile:.0%} of {len(hf)} held-out views)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
