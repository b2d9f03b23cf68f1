"""A crop dataset on disk: ``DATASET/CLASS/NNNN.png`` plus ``DATASET/CLASS/metadata.jsonl``.

Each metadata line describes one crop: ``{"file": "0000.png", "label": CLASS, "source": ..., "frame": NAME,
"box": [u0, v0, u1, v1], "crop": [u0, v0, u1, v1], "centroid": [x, y, z], "extent": [w, d, h], "border": 0.4}``
(pixels in the colour image; metres in the depth-camera / table frame). ``collect`` writes it, ``train`` reads it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .preprocess import resize

METADATA = "metadata.jsonl"


class DatasetError(ValueError):
    """A dataset folder is missing, empty or inconsistent."""


@dataclass(frozen=True)
class Sample:
    """One stored crop: its image path, class name and metadata record."""

    path: Path
    label: str
    meta: dict


def next_index(class_dir: Path) -> int:
    """First unused NNNN index in a class folder."""
    nums = [int(p.stem) for p in class_dir.glob("*.png") if p.stem.isdigit()]
    return max(nums) + 1 if nums else 0


def append(dataset: str | Path, label: str, crop: np.ndarray, meta: dict) -> Path:
    """Store an HxWx3 uint8 RGB crop as the next ``DATASET/label/NNNN.png`` and append its metadata line."""
    import cv2

    d = Path(dataset) / label
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{next_index(d):04d}.png"
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2BGR)):
        raise DatasetError(f"cannot write {path}")
    with open(d / METADATA, "a") as f:
        f.write(json.dumps({"file": path.name, "label": label, **meta}) + "\n")
    return path


def scan(dataset: str | Path, classes: list[str] | None = None) -> list[Sample]:
    """List the dataset's crops (class folders in sorted order, or ``classes`` only). PNGs without a metadata
    line are included with empty metadata."""
    root = Path(dataset)
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    dirs = sorted(p for p in root.iterdir() if p.is_dir()) if classes is None else [root / c for c in classes]
    out = []
    for d in dirs:
        if not d.is_dir():
            raise DatasetError(f"class folder not found: {d}")
        meta = {}
        mp = d / METADATA
        if mp.is_file():
            for line in mp.read_text().splitlines():
                if line.strip():
                    rec = json.loads(line)
                    meta[rec.get("file")] = rec
        for p in sorted(d.glob("*.png")):
            out.append(Sample(p, d.name, meta.get(p.name, {})))
    if not out:
        raise DatasetError(f"no crops (CLASS/NNNN.png) in {root}")
    return out


def load_images(samples: list[Sample], size: int) -> np.ndarray:
    """Read and resize the crops to uint8 (N, size, size, 3) RGB."""
    import cv2

    out = np.zeros((len(samples), size, size, 3), np.uint8)
    for i, s in enumerate(samples):
        img = cv2.imread(str(s.path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"cannot read crop {s.path}")
        out[i] = resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), size)
    return out


def split(labels: np.ndarray, val_fraction: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Stratified random split of sample indices into (train, val); every class with >= 2 samples gets at least
    one validation sample."""
    rng = np.random.default_rng(seed)
    train, val = [], []
    for c in np.unique(labels):
        idx = rng.permutation(np.flatnonzero(labels == c))
        n_val = int(round(val_fraction * len(idx)))
        n_val = min(max(n_val, 1 if len(idx) >= 2 else 0), len(idx) - 1) if len(idx) > 1 else 0
        val.extend(idx[:n_val])
        train.extend(idx[n_val:])
    return np.sort(np.asarray(train, int)), np.sort(np.asarray(val, int))
