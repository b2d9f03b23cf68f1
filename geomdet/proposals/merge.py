"""Stage 8 (beyond the paper): rejoin the parts of one object that the sensor sees as two.

An object hidden in the middle by a nearer one, or whose sides return no depth (a thin rim, a dark or shiny
band), falls into two clusters. Two clusters are rejoined when their nearest voxels are less than ``max_gap``
metres apart, their tops stand at the same height above the table (within ``height_tolerance``), and the
straight gap between those nearest voxels is never seen through: at every point of it the depth image sees
a third, nearer object (an occluder), the two clusters' own surface, or nothing (no depth), and never the
table, anything behind the gap, or one of the two clusters standing in front of it (then the gap is merely
out of sight, and two objects one behind the other stay apart). The parameters are geomdet.config.MergeConfig's
fields.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..camera import Intrinsics
from ..config import MergeConfig, PlaneConfig
from ..rows import columns, take
from .cluster import cluster_labels
from .objects import table_extent
from .plane import PlaneFit
from .voxels import VoxelCloud


def nearest_pair(tree_a: cKDTree, b: np.ndarray, max_distance: float) -> tuple[int, int, float]:
    """Indices of the nearest points of two point sets (metres; the first as a cKDTree) and their distance;
    (-1, -1, inf) when none are within max_distance."""
    dist, idx = tree_a.query(b, k=1, distance_upper_bound=max_distance)
    j = int(np.argmin(dist))
    return (int(idx[j]), j, float(dist[j])) if np.isfinite(dist[j]) else (-1, -1, np.inf)


def gap_unseen(a: np.ndarray, b: np.ndarray, pair: tuple[int, int], depth: np.ndarray, owner: np.ndarray,
               stride: int, intrinsics: Intrinsics, normal: np.ndarray, d: float,
               margin: float = MergeConfig.see_through_margin, table_height: float = PlaneConfig.distance_threshold,
               step: float = MergeConfig.sample_step) -> bool:
    """Whether the segment between points a and b (metres, depth frame; ends excluded) of the objects `pair`
    is nowhere seen through in the depth image (metres), by the rule in this module's docstring. `owner`:
    object index (-1 none) of each pixel of the `stride` grid (owner[v // stride, u // stride]), where the
    samples are read; a surface within `table_height` of the table plane n.p + d = 0 is the table. At least
    one sample must have depth; a segment leaving the image counts as seen through."""
    n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 2)
    t = np.linspace(0.0, 1.0, n + 1)[1:-1, None]
    p = a + t * (b - a)
    uv = np.floor(intrinsics.project(p) + 0.5).astype(np.int64)
    h, w = depth.shape
    if not ((uv >= 0).all() and (uv[:, 0] < w).all() and (uv[:, 1] < h).all() and (p[:, 2] > 0).all()):
        return False
    uv -= uv % stride
    z = depth[uv[:, 1], uv[:, 0]].astype(np.float64)
    who = owner[uv[:, 1] // stride, uv[:, 0] // stride]
    valid = np.isfinite(z) & (z > 0)
    seen = intrinsics.deproject(uv, np.where(valid, z, 1.0))
    through = (z > p[:, 2] + margin) | (seen @ normal + d < table_height)
    in_front = (z < p[:, 2] - margin) & ((who == pair[0]) | (who == pair[1]))
    return bool(valid.any() and not (valid & (through | in_front)).any())


def merge_occluded(objects: list[np.ndarray], heights: list[float], centroids: np.ndarray, depth: np.ndarray,
                   pixel_slot: np.ndarray, slot_voxel: np.ndarray, stride: int, intrinsics: Intrinsics,
                   normal: np.ndarray, d: float, min_gap: float, table_height: float,
                   cfg: MergeConfig) -> list[list[int]]:
    """Groups of object indices to rejoin (each group sorted, singletons included) among `objects` (voxel
    index arrays into `centroids`, metres) with their top `heights` above the table n.p + d = 0 (metres), by
    the rule in this module's docstring. `pixel_slot`, `slot_voxel`: the voxel hash's pixel -> slot -> voxel
    maps (geomdet.proposals.voxels.VoxelCloud; pixels on the `stride` grid are hashed). Pairs nearer than
    `min_gap` (the cluster tolerance) are touching objects that splitting separated on purpose, and stay apart;
    a surface within `table_height` of the plane (metres) is the table."""
    max_gap, height_tolerance = cfg.max_gap, cfg.height_tolerance
    parent = list(range(len(objects)))

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    voxel_object = np.append(cluster_labels(objects, len(centroids)), -1)  # index -1 (no voxel) maps to -1
    slot_object = np.append(voxel_object[slot_voxel], -1)  # slot -1 (pixel not hashed) maps to -1
    owner = None
    points = [take(centroids, o).astype(np.float64) for o in objects]
    trees = [None] * len(objects)
    lo = [columns(p).min(axis=1) for p in points]
    hi = [columns(p).max(axis=1) for p in points]
    for i in range(len(objects)):
        for j in range(i + 1, len(objects)):
            if abs(heights[i] - heights[j]) > height_tolerance:
                continue
            if np.any(lo[i] - hi[j] > max_gap) or np.any(lo[j] - hi[i] > max_gap):
                continue
            if trees[i] is None:
                trees[i] = cKDTree(points[i])
            ia, ib, gap = nearest_pair(trees[i], points[j], max_gap)
            if not min_gap < gap <= max_gap:
                continue
            a, b = points[i][ia], points[j][ib]
            if owner is None:
                owner = slot_object[pixel_slot[::stride, ::stride]]
            if gap_unseen(a, b, (i, j), depth, owner, stride, intrinsics, normal, d, cfg.see_through_margin,
                          table_height, cfg.sample_step):
                parent[max(root(i), root(j))] = min(root(i), root(j))
    groups: dict[int, list[int]] = {}
    for k in range(len(objects)):
        groups.setdefault(root(k), []).append(k)
    return list(groups.values())


def merge_objects(voxels: VoxelCloud, objects: list[np.ndarray], extents: list[np.ndarray], fit: PlaneFit,
                  depth: np.ndarray, intrinsics: Intrinsics, stride: int, min_gap: float, table_height: float,
                  cfg: MergeConfig) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The stage: objects (voxel index arrays) and their table-frame extents with the parts of occluded objects
    rejoined; `depth` (metres) is the frame's depth image, hashed every `stride` pixels."""
    groups = merge_occluded(objects, [e[2] for e in extents], voxels.centroids, depth, voxels.pixel_slot,
                            voxels.slot_voxel, stride, intrinsics, fit.normal, fit.d, min_gap, table_height, cfg)
    if len(groups) == len(objects):
        return objects, extents
    merged = [np.concatenate([objects[k] for k in g]) for g in groups]
    return merged, [table_extent(take(voxels.centroids, m), fit)[0] if len(g) > 1 else extents[g[0]]
                    for m, g in zip(merged, groups)]
