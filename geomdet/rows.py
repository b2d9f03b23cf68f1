"""Row selection and per-column reductions of narrow (N, K) arrays such as point clouds.

numpy's boolean-mask indexing, fancy row indexing and axis-0 reductions take generic strided paths on
(N, 3) arrays that run 4-10x slower than np.compress, np.take and reductions over a transposed copy. Every
stage selects and reduces point rows several times per frame, so they go through these.
"""
from __future__ import annotations

import numpy as np


def select(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The rows of `a` where the boolean `mask` is set (``a[mask]``)."""
    return np.compress(mask, a, axis=0)


def take(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """The rows of `a` at integer `index` (``a[index]``)."""
    return np.take(a, index, axis=0)


def columns(a: np.ndarray) -> np.ndarray:
    """(K, N) contiguous copy of an (N, K) array, for fast per-column reductions."""
    a = np.asarray(a)
    return np.ascontiguousarray(a.reshape(len(a), int(np.prod(a.shape[1:]))).T)


def column_mean(a: np.ndarray) -> np.ndarray:
    """Mean of each column in float64 (``a.mean(axis=0)``)."""
    return columns(a).mean(axis=1, dtype=np.float64)
