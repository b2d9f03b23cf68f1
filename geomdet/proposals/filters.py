"""Stage 6: which clusters are objects on the table, not pieces of the table at its edge or walls (beyond the
paper, which reports no false positives). The rule's thresholds are geomdet.config.FilterConfig's fields."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import ClusterConfig, FilterConfig
from ..rows import take
from .cluster import components_to_clusters
from .objects import table_extent
from .plane import Footprint, PlaneFit, plane_basis


@dataclass(frozen=True)
class TableRegion:
    """The table's footprint grown by the margin (objects must stand on it), grown by reach_margins margins
    (what lies beyond is not clustered) and shrunk to its inner part (what lies off it is at the edge)."""

    on_table: Footprint
    reach: Footprint
    inner: Footprint


def table_region(footprint: Footprint, cfg: FilterConfig) -> TableRegion:
    """The footprints the filters test against, from the support plane's footprint."""
    return TableRegion(footprint.grown(cfg.table_margin), footprint.grown(cfg.reach_margins * cfg.table_margin),
                       footprint.grown(-cfg.edge_margin))


def within_reach(points: np.ndarray, keep: np.ndarray, region: TableRegion) -> np.ndarray:
    """`keep` less the voxels (centroids `points`, metres) off the table's reach: walls and shelves far off the
    table cannot be on it and are not clustered."""
    keep = keep.copy()
    near = np.flatnonzero(keep)
    keep[near] = region.reach.contains(take(points, near))
    return keep


def is_object(points: np.ndarray, fit: PlaneFit, region: TableRegion, cfg: FilterConfig, max_height: float,
              leaf: float) -> tuple[bool, np.ndarray]:
    """Whether a cluster (voxel centroids, metres) is an object on the table, by the rule in FilterConfig's
    docstring, and its table-frame extent (metres). max_height: the top of the height band (metres)."""
    if region.on_table.contains(points).mean() < cfg.min_on_table:
        return False, np.zeros(3)
    extent, thickness, alignment = table_extent(points, fit)
    thin = thickness < cfg.min_thickness
    at_edge = thin and region.inner.contains(points).mean() < cfg.max_inner_share
    table_piece = at_edge and alignment > cfg.fragment_alignment and extent[2] < cfg.fragment_height
    wall = (extent[0] > cfg.max_fragment_width and thickness < cfg.wall_flatness * extent[0]) or (
        thin and extent[2] > max_height - leaf) or (at_edge and alignment < cfg.wall_alignment)
    return not (table_piece or wall), extent


@dataclass(frozen=True)
class SeenTable:
    """Where the camera sees the table itself: the plane inliers' feet rasterised on a 2-D grid in the plane
    (cell in metres, origin in plane coordinates). Unlike a Footprint's hull it has holes where something hides
    the table: under an object that stands on it, and behind objects."""

    basis: np.ndarray
    origin: np.ndarray
    cell: float
    grid: np.ndarray

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid cell (i, j) of each point's foot (may lie off the grid)."""
        ij = np.floor((self.basis @ np.asarray(points, np.float64).T - self.origin[:, None]) / self.cell)
        return ij[0].astype(np.int64), ij[1].astype(np.int64)


def seen_table(points: np.ndarray, fit: PlaneFit, cell: float) -> SeenTable:
    """The SeenTable of a plane fit over voxel centroids `points` (metres)."""
    basis = plane_basis(fit.normal.astype(np.float64))
    feet = basis @ np.asarray(take(points, np.flatnonzero(fit.inliers)), np.float64).T
    origin = feet.min(axis=1) if feet.size else np.zeros(2)
    table = SeenTable(basis, origin, cell, np.zeros((1, 1), bool))
    if feet.size:
        i, j = np.floor((feet - origin[:, None]) / cell).astype(np.int64)
        grid = np.zeros((int(i.max()) + 1, int(j.max()) + 1), bool)
        grid[i, j] = True
        table = SeenTable(basis, origin, cell, grid)
    return table


def floats(points: np.ndarray, fit: PlaneFit, table: SeenTable, cfg: FilterConfig) -> bool:
    """Whether a cluster (voxel centroids, metres) hangs above the table instead of standing on it: its lowest
    part (the cfg.float_quantile of its heights) is over cfg.max_float metres up, and the camera sees the table
    itself under most (over cfg.float_seen) of its inner footprint. An object standing on the table hides the
    table under it, and an object whose foot is hidden behind another one has the table under it hidden too, so
    neither is taken for floating; an object held in a gripper, a lamp or a shelf above the table is."""
    if float(np.quantile(fit.height(points), cfg.float_quantile)) <= cfg.max_float:
        return False
    import cv2

    i, j = table.cells(points)
    i0, j0 = i.min() - 1, j.min() - 1
    under = np.zeros((int(i.max() - i0) + 2, int(j.max() - j0) + 2), np.uint8)
    under[i - i0, j - j0] = 1
    inner = cv2.erode(under, np.ones((3, 3), np.uint8)).astype(bool)
    ii, jj = np.nonzero(inner)
    if not len(ii):
        return False
    ii, jj = ii + i0, jj + j0
    ok = (ii >= 0) & (jj >= 0) & (ii < table.grid.shape[0]) & (jj < table.grid.shape[1])
    seen = table.grid[np.where(ok, ii, 0), np.where(ok, jj, 0)] & ok
    return float(seen.mean()) > cfg.float_seen


def filter_objects(centroids: np.ndarray, root: np.ndarray, fit: PlaneFit, region: TableRegion | None,
                   cluster: ClusterConfig, cfg: FilterConfig, max_height: float,
                   leaf: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The components of `root` (label per voxel, -1 none) of cluster.min_voxels..max_voxels voxels that are
    objects on the table (`is_object`, and not hanging above it: `floats`; all of them without a table region:
    the filters off), largest first, with their table-frame extents (metres)."""
    objects, extents = [], []
    table = seen_table(centroids, fit, cfg.float_cell) if region is not None and cfg.max_float > 0 else None
    for c in components_to_clusters(root, cluster.min_voxels, cluster.max_voxels):
        cp = take(centroids, c)
        if region is None:
            ok, extent = True, table_extent(cp, fit)[0]
        else:
            ok, extent = is_object(cp, fit, region, cfg, max_height, leaf)
            ok = ok and not (table is not None and floats(cp, fit, table, cfg))
        if ok:
            objects.append(c)
            extents.append(extent)
    return objects, extents
