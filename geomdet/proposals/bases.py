"""Stage 9 (beyond the paper): regrow each object's base, the band just above the table that the plane's inlier
distance cut off, from the voxels there that touch the object."""
from __future__ import annotations

import numpy as np

from ..config import BaseConfig, ClusterConfig
from ..rows import columns, take
from .cluster import cluster_labels, dense_grid, grow_labels
from .voxels import VoxelCloud


def base_candidates(heights: np.ndarray, in_workspace: np.ndarray, keep: np.ndarray, floor: float,
                    cfg: BaseConfig) -> np.ndarray | None:
    """Mask of the voxels objects may regrow into: in the workspace, not clustered, with `heights` (metres above
    the plane) in (cfg.min_height, floor]; None when bases are off or the band is empty (min_height >= floor)."""
    if not cfg.enabled or not cfg.min_height < floor:
        return None
    return in_workspace & ~keep & (heights > cfg.min_height) & (heights <= floor)


def bases_and_grid(voxels: VoxelCloud, objects: list[np.ndarray], base: np.ndarray | None, cfg: BaseConfig,
                   max_dense_cells: int = ClusterConfig.max_dense_cells, device: str = "cpu"):
    """The base voxels the objects can grow into (within cfg.steps cells of their box) and one dense grid over
    objects and bases, shared by the split and base growth (None if too large or nothing there)."""
    mask = np.zeros(len(voxels), dtype=bool)
    if objects:
        mask[np.concatenate(objects)] = True
        if base is not None:
            cells = columns(np.compress(mask, voxels.grid, axis=0))
            candidates = np.flatnonzero(base)
            g = columns(take(voxels.grid, candidates))
            near = np.all((g >= cells.min(axis=1)[:, None] - cfg.steps) &
                          (g <= cells.max(axis=1)[:, None] + cfg.steps), axis=0)
            base = np.zeros(len(voxels), dtype=bool)
            base[np.compress(near, candidates)] = True
    return base, dense_grid(voxels, mask if base is None else mask | base, max_dense_cells, device)


def grow_objects(voxels: VoxelCloud, objects: list[np.ndarray], candidates: np.ndarray,
                 steps: int = BaseConfig.steps, device: str = "cpu", grid: tuple | None = None) -> list[np.ndarray]:
    """Grow each object (voxel index arrays) into the candidate voxels it touches, one cell per step, each
    candidate joining its nearest object. Used for the object's base, the band just above the table that
    the plane's inlier distance cuts off. `grid`: a `dense_grid` holding the objects and candidates."""
    if not candidates.any():
        return objects
    label = cluster_labels(objects, len(voxels))
    region = (label >= 0) | candidates
    if grid is None:
        grid = dense_grid(voxels, region, device=device)
    if grid is None:
        return objects
    origin, dense = grid
    grown = grow_labels(voxels, label, np.where(region, 0, -1), origin, dense, steps, device)
    return [np.flatnonzero(grown == k) for k in range(len(objects))]
