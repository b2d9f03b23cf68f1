"""Stage 6b (beyond the paper): split clusters of touching or stacked objects at concave creases.

Each object alone is mostly convex; where two objects touch or one stands on another, their surfaces meet in
a concave crease. Crease voxels are set aside, the rest of each cluster falls into pieces by connected
components, small pieces are dissolved, and crease and dissolved voxels join the nearest piece of their
cluster. A cluster with no crease stays whole.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .cluster import dense_grid, half_neighbourhood
from .kernels import components as kc
from .kernels import split as ks
from .voxels import VoxelCloud


def split_clusters(voxels: VoxelCloud, root: np.ndarray, tolerance: float = 0.02, normal_reach: int = 2,
                   min_neighbours: int = 8, crease_depth: float = 0.002, min_piece: int = 40, grow_steps: int = 8,
                   device: str = "cpu", max_dense_cells: int = 1 << 23) -> np.ndarray:
    """New component labels (smallest member index; -1 = not kept) after splitting each cluster of `root` at
    concave creases: voxels whose neighbours (within normal_reach cells) sit more than crease_depth metres in
    front of their tangent plane. Pieces under min_piece voxels are dissolved into their neighbours."""
    keep = root >= 0
    n = len(voxels)
    if not keep.any():
        return root
    wp_keep = wp.array(keep.astype(np.int32), dtype=wp.int32, device=device)
    grid = dense_grid(voxels, wp_keep, keep, max_dense_cells, device)
    if grid is None:
        return root
    origin, dense = grid
    crease = wp.empty(n, dtype=wp.int32, device=device)
    normals = wp.empty(n, dtype=wp.vec3, device=device)
    wp.launch(ks.crease_voxels, dim=n,
              inputs=[voxels.wp_grid, voxels.wp_centroids, wp_keep, origin, dense, int(normal_reach),
                      int(min_neighbours), float(crease_depth)], outputs=[crease, normals], device=device)
    piece_mask = keep & (crease.numpy() == 0)
    reach = max(1, int(np.ceil(tolerance / voxels.leaf - 1e-9)))
    parent = wp.empty(n, dtype=wp.int32, device=device)
    wp_piece = wp.array(piece_mask.astype(np.int32), dtype=wp.int32, device=device)
    wp.launch(kc.init_parents, dim=n, inputs=[wp_piece], outputs=[parent], device=device)
    wp.launch(ks.link_pieces, dim=n,
              inputs=[voxels.wp_grid, voxels.wp_centroids, wp_piece, origin, dense,
                      wp.array(half_neighbourhood(reach), dtype=wp.vec3i, device=device), float(tolerance)],
              outputs=[parent], device=device)
    pieces = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(kc.flatten_roots, dim=n, inputs=[parent, wp_piece], outputs=[pieces], device=device)
    label = pieces.numpy().copy()
    ids, counts = np.unique(label[label >= 0], return_counts=True)
    label[np.isin(label, ids[counts < min_piece])] = -1
    wp_cluster = wp.array(root.astype(np.int32), dtype=wp.int32, device=device)
    a = wp.array(label, dtype=wp.int32, device=device)
    b = wp.empty_like(a)
    for _ in range(grow_steps):
        wp.launch(kc.grow_labels, dim=n, inputs=[voxels.wp_grid, voxels.wp_centroids, wp_cluster, origin, dense, 1, a],
                  outputs=[b], device=device)
        a, b = b, a
    label = a.numpy().copy()
    lost = keep & (label < 0)
    label[lost] = root[lost] + n  # voxels no piece reached keep their cluster, apart from every piece
    return np.where(keep, label, -1).astype(np.int32)
