"""Stage 5: Euclidean clustering as connected components over the occupied voxels (Warp union-find)."""
from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np
import warp as wp

from ..config import ClusterConfig
from ..kernels import components as kc
from ..rows import columns, take
from ..warp_arrays import index_to_warp, mask_to_warp, to_warp
from .voxels import VoxelCloud


@lru_cache(maxsize=8)
def half_neighbourhood(reach: int) -> np.ndarray:
    """Grid offsets within `reach` cells (Chebyshev), one of each +/- pair, origin excluded: (K, 3) int32."""
    offs = [o for o in itertools.product(range(-reach, reach + 1), repeat=3) if o > (0, 0, 0)]
    return np.asarray(offs, dtype=np.int32)


def cell_reach(tolerance: float, leaf: float) -> int:
    """Grid cells (at least one) within which voxel centroids can lie `tolerance` metres apart."""
    return max(1, int(np.ceil(tolerance / leaf - 1e-9)))


def dense_grid(voxels: VoxelCloud, keep: np.ndarray, max_cells: int = ClusterConfig.max_dense_cells,
               device: str = "cpu") -> tuple[wp.vec3i, wp.array] | None:
    """Dense int32 grid over the kept voxels' bounding box (cell = voxel index, -1 = empty) and its origin cell;
    None when the box has more than max_cells cells. The stages after the plane share one such grid over
    every voxel they may touch; each kernel still checks its own mask."""
    index = np.flatnonzero(keep)
    kept = columns(take(voxels.grid, index))
    if kept.shape[1] == 0:
        return None
    lo = kept.min(axis=1)
    shape = kept.max(axis=1) - lo + 1
    if int(np.prod(shape.astype(np.int64))) > max_cells:
        return None
    origin = wp.vec3i(*lo.tolist())
    dense = wp.full(tuple(int(x) for x in shape), -1, dtype=wp.int32, device=device)
    wp.launch(kc.scatter_dense, dim=len(index), inputs=[index_to_warp(index, device), voxels.wp_grid, origin],
              outputs=[dense], device=device)
    return origin, dense


def cluster_voxels(voxels: VoxelCloud, keep: np.ndarray, tolerance: float = ClusterConfig.tolerance,
                   device: str = "cpu", max_dense_cells: int = ClusterConfig.max_dense_cells,
                   grid: tuple | None = None) -> np.ndarray:
    """Component label per voxel (-1 for voxels not kept): kept voxels whose centroids lie within `tolerance`
    metres (and whose cells are within ceil(tolerance / leaf) cells) are connected. Labels are the smallest
    voxel index of each component, so they do not depend on thread order.

    Neighbours are looked up in `grid` (a `dense_grid` holding at least the kept voxels) or one built over the
    kept voxels' bounding box when it has at most max_dense_cells cells, else in the voxel hash table."""
    n = len(voxels)
    if n == 0:
        return np.zeros(0, dtype=np.int32)
    if grid is None:
        grid = dense_grid(voxels, keep, max_dense_cells, device)
    return link_components(voxels, keep, tolerance, grid, device)


def link_components(voxels: VoxelCloud, keep: np.ndarray, tolerance: float, grid: tuple | None,
                    device: str) -> np.ndarray:
    """Component label per voxel (smallest member index, -1 for voxels not kept) by union-find over the kept
    voxels within `tolerance` metres and ceil(tolerance / leaf) cells of each other, looked up in `grid` (a
    `dense_grid` holding them) or, when None, in the voxel hash table."""
    n = len(voxels)
    reach = cell_reach(tolerance, voxels.leaf)
    if grid is None:
        kernel = kc.link_neighbours
        lookup = [voxels.wp_keys, voxels.wp_slot_voxel, to_warp(half_neighbourhood(reach), wp.vec3i, device)]
    else:
        kernel = kc.link_neighbours_dense
        lookup = [*grid, reach]
    index = index_to_warp(np.flatnonzero(keep), device)
    parent = to_warp(np.arange(n, dtype=np.int32), wp.int32, device)
    wp.launch(kernel, dim=index.shape[0],
              inputs=[index, voxels.wp_grid, voxels.wp_centroids, mask_to_warp(keep, device), *lookup,
                      float(tolerance)], outputs=[parent], device=device)
    root = wp.full(n, -1, dtype=wp.int32, device=device)
    wp.launch(kc.flatten_roots, dim=index.shape[0], inputs=[index, parent], outputs=[root], device=device)
    return root.numpy()


def components_to_clusters(root: np.ndarray, min_voxels: int = ClusterConfig.min_voxels,
                           max_voxels: int | None = None) -> list[np.ndarray]:
    """Voxel index arrays of the components with min_voxels <= size <= max_voxels, largest first."""
    kept = np.flatnonzero(root >= 0)
    if len(kept) == 0:
        return []
    label = np.take(root, kept)
    order = np.argsort(label, kind="stable")
    label = label[order]
    starts = np.flatnonzero(np.r_[True, label[1:] != label[:-1]])
    counts = np.diff(np.r_[starts, len(label)])
    groups = np.split(kept[order], starts[1:])
    ok = [g for g, c in zip(groups, counts) if c >= min_voxels and (max_voxels is None or c <= max_voxels)]
    return sorted(ok, key=lambda g: (-len(g), int(g[0])))


def cluster_labels(clusters: list[np.ndarray], n: int) -> np.ndarray:
    """(n,) int32 position in `clusters` of the cluster holding each of n voxels, -1 for none (the inverse of
    components_to_clusters)."""
    label = np.full(n, -1, dtype=np.int32)
    for k, c in enumerate(clusters):
        label[c] = k
    return label


def grow_labels(voxels: VoxelCloud, label: np.ndarray, group: np.ndarray, origin, dense, steps: int,
                device: str) -> np.ndarray:
    """Grow labels (-1 = none) into unlabelled voxels of the same group (-1 = outside), one cell per step, each
    voxel taking its nearest labelled neighbour's label."""
    index = np.flatnonzero((np.asarray(group) >= 0) & (np.asarray(label) < 0))
    wp_index = index_to_warp(index, device)
    wp_group = mask_to_warp(group, device)
    a = to_warp(np.array(label, dtype=np.int32), wp.int32, device)  # copies: the steps write to them
    b = to_warp(np.array(label, dtype=np.int32), wp.int32, device)
    for _ in range(steps):
        wp.launch(kc.grow_labels, dim=len(index), inputs=[wp_index, voxels.wp_grid, voxels.wp_centroids, wp_group,
                                                          origin, dense, 1, a], outputs=[b], device=device)
        a, b = b, a
    return a.numpy()
