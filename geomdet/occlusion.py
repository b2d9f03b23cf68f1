"""Stage 6c (beyond the paper): rejoin the parts of an object that a nearer object cuts in two.

Seen behind another object, one object can fall into two clusters, one on each side of the occluder. Two
clusters are rejoined when their nearest voxels are less than ``max_gap`` metres apart, their tops stand at
the same height above the table (within ``height_tolerance``), and the straight gap between those nearest
voxels is hidden all along: at every point of it the depth image sees something nearer the camera (or has
no depth, as at an occluder's edges), so the sensor cannot tell the two apart. A gap the camera sees through
(the table, or what lies behind) is real.
"""
from __future__ import annotations

import numpy as np

from .camera import Intrinsics
from .rows import take


def nearest_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The nearest points of two (N, 3) point sets (metres) and their distance."""
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    i, j = np.unravel_index(int(np.argmin(d2)), d2.shape)
    return a[i], b[j], float(np.sqrt(max(d2[i, j], 0.0)))


def gap_hidden(a: np.ndarray, b: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, margin: float = 0.01,
               step: float = 0.005) -> bool:
    """Whether the segment between points a and b (metres, depth frame), ends excluded, lies behind what the
    depth image (metres) sees along it: each point at least `margin` metres farther than the observed depth at
    its pixel or on invalid depth (sensors lose depth at an occluder's edges), and most of it behind something.
    A segment leaving the image counts as seen."""
    n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 2)
    t = np.linspace(0.0, 1.0, n + 1)[1:-1, None]
    p = a + t * (b - a)
    uv = np.floor(intrinsics.project(p) + 0.5).astype(np.int64)
    h, w = depth.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (p[:, 2] > 0)
    if not inside.all():
        return False
    z = depth[uv[:, 1], uv[:, 0]]
    valid = np.isfinite(z) & (z > 0)
    behind = valid & (z < p[:, 2] - margin)
    return bool(np.all(behind | ~valid) and behind.mean() >= 0.5)


def merge_occluded(objects: list[np.ndarray], heights: list[float], centroids: np.ndarray, depth: np.ndarray,
                   intrinsics: Intrinsics, min_gap: float, max_gap: float = 0.2,
                   height_tolerance: float = 0.015) -> list[list[int]]:
    """Groups of object indices to rejoin (each group sorted, singletons included) among `objects` (voxel
    index arrays into `centroids`, metres) with their top `heights` above the table (metres), by the rule in
    this module's docstring. Pairs nearer than `min_gap` (the cluster tolerance) are touching objects that
    splitting separated on purpose, and stay apart."""
    parent = list(range(len(objects)))

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    points = [take(centroids, o).astype(np.float64) for o in objects]
    lo = [p.min(axis=0) for p in points]
    hi = [p.max(axis=0) for p in points]
    for i in range(len(objects)):
        for j in range(i + 1, len(objects)):
            if abs(heights[i] - heights[j]) > height_tolerance:
                continue
            if np.any(lo[i] - hi[j] > max_gap) or np.any(lo[j] - hi[i] > max_gap):
                continue
            a, b, gap = nearest_pair(points[i], points[j])
            if min_gap < gap <= max_gap and gap_hidden(a, b, depth, intrinsics):
                parent[max(root(i), root(j))] = min(root(i), root(j))
    groups: dict[int, list[int]] = {}
    for k in range(len(objects)):
        groups.setdefault(root(k), []).append(k)
    return list(groups.values())
