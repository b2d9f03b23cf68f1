"""Several prototypes per class: the open-set rule's appearance test against the nearest of a class's prototypes.

One prototype per class (the mean training embedding, stored in the graph) sits far from real views that look
unlike the class's average render (a mug seen from the handle side, a can under warm light). Spherical k-means
over the unit embeddings of each class's training crops and their camera-augmented copies keeps k directions per
class instead; a crop's cosine to a class is its cosine to the nearest of them. No retraining: the embeddings
are the graph's ``features`` output, the prototypes live in MODEL_DIR/prototypes.npz.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

PROTOTYPES_FILE = "prototypes.npz"


def unit(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero)."""
    x = np.asarray(x, np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def spherical_kmeans(x: np.ndarray, k: int, iterations: int = 30, seed: int = 0) -> np.ndarray:
    """k unit centres of unit rows x (N, D) maximising the summed cosine of each row to its nearest centre
    (k-means++ seeding by 1 - cosine; fewer rows than k -> the rows themselves)."""
    x = unit(x)
    if len(x) <= k:
        return x.copy()
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        dist = np.maximum(1.0 - (x @ np.array(centres).T).max(axis=1), 0.0)
        centres.append(x[rng.choice(len(x), p=dist / dist.sum())] if dist.sum() > 0 else x[rng.integers(len(x))])
    c = np.array(centres)
    for _ in range(iterations):
        near = np.argmax(x @ c.T, axis=1)
        new = np.array([x[near == j].sum(0) if np.any(near == j) else c[j] for j in range(k)])
        new = unit(new)
        if np.allclose(new, c):
            break
        c = new
    return c


def fit_prototypes(features: np.ndarray, labels: np.ndarray, n_classes: int, k: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(class index (P,), unit vectors (P, D)): k spherical k-means centres per class of the embeddings
    `features` (N, D) with class indices `labels` (N,). A class with no rows is an error."""
    labels = np.asarray(labels)
    idx, vecs = [], []
    for c in range(n_classes):
        rows = features[labels == c]
        if len(rows) == 0:
            raise ValueError(f"class {c} has no embeddings to fit prototypes on")
        cen = spherical_kmeans(rows, k, seed=seed + c)
        idx.append(np.full(len(cen), c))
        vecs.append(cen)
    return np.concatenate(idx), np.concatenate(vecs)


def class_cosine(features: np.ndarray, index: np.ndarray, vectors: np.ndarray, n_classes: int) -> np.ndarray:
    """(N, C): each embedding's cosine to the nearest prototype of each class."""
    order = np.argsort(index, kind="stable")
    cls = np.asarray(index)[order]
    present, starts = np.unique(cls, return_index=True)
    out = np.full((len(features), n_classes), -1.0)
    if len(features) and len(present):
        cos = unit(features) @ np.asarray(vectors, np.float64)[order].T
        out[:, present] = np.maximum.reduceat(cos, starts, axis=1)
    return out


def write_prototypes(model_dir: str | Path, index: np.ndarray, vectors: np.ndarray, classes) -> Path:
    """Write MODEL_DIR/prototypes.npz (class names, class index per prototype, float32 unit vectors)."""
    path = Path(model_dir) / PROTOTYPES_FILE
    np.savez(path, classes=np.array(list(classes)), index=np.asarray(index, np.int32),
             vectors=unit(vectors).astype(np.float32))
    return path


def read_prototypes(model_dir: str | Path, classes) -> tuple[np.ndarray, np.ndarray] | None:
    """(index, vectors) from MODEL_DIR/prototypes.npz, None when the file is absent; ValueError naming the
    problem when it does not belong to a model of these classes."""
    path = Path(model_dir) / PROTOTYPES_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            names, index, vectors = [str(s) for s in z["classes"]], z["index"].astype(int), z["vectors"]
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{path}: not a prototypes file ({e})") from None
    if names != list(classes):
        raise ValueError(f"{path}: its classes {names} are not the model's {list(classes)}")
    if vectors.ndim != 2 or len(index) != len(vectors) or index.min() < 0 or index.max() >= len(names):
        raise ValueError(f"{path}: index and vectors do not match ({index.shape} vs {vectors.shape})")
    missing = sorted(set(range(len(names))) - set(index.tolist()))
    if missing:
        raise ValueError(f"{path}: no prototype for {', '.join(names[c] for c in missing)}")
    return index, vectors.astype(np.float64)


def embed(clf, crops: np.ndarray, augmented: int, seed: int = 0, batch: int = 64, prepare=None) -> np.ndarray:
    """Unit embeddings ((1 + augmented) * N, D) of uint8 crops (N, S, S, 3) at the model's input size: the clean
    crops, then `augmented` CAMERA-augmented copies of all of them (geomdet.recognition.augment), each copy first
    passed through `prepare(crops, rng) -> crops` where given (e.g. augment.real_background)."""
    from .augment import CAMERA, augment

    rng = np.random.default_rng(seed)
    prepare = prepare or (lambda x, _: x)
    views = [crops.astype(np.float32)] + [augment(prepare(crops, rng), rng, CAMERA) for _ in range(augmented)]
    out = [clf.scores(v[i:i + batch])["features"] for v in views for i in range(0, len(v), batch)]
    return unit(np.concatenate(out))
