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
    return object_verdict(extent, thickness, alignment, lambda: region.inner.contains(points).mean(), cfg,
                          max_height, leaf), extent


def object_verdict(extent: np.ndarray, thickness: float, alignment: float, inner_share, cfg: FilterConfig,
                   max_height: float, leaf: float) -> bool:
    """The rule of FilterConfig's docstring for a cluster over the table, from its table-frame extent (metres),
    thickness and alignment (geomdet.proposals.objects.table_extent); inner_share: a callable giving the share
    of its voxels over the inner footprint (asked only for a thin cluster)."""
    thin = thickness < cfg.min_thickness
    at_edge = thin and inner_share() < cfg.max_inner_share
    table_piece = at_edge and alignment > cfg.fragment_alignment and extent[2] < cfg.fragment_height
    wall = (extent[0] > cfg.max_fragment_width and thickness < cfg.wall_flatness * extent[0]) or (
        thin and extent[2] > max_height - leaf) or (at_edge and alignment < cfg.wall_alignment)
    return not (table_piece or wall)


def filter_objects(centroids: np.ndarray, root: np.ndarray, fit: PlaneFit, region: TableRegion | None,
                   cluster: ClusterConfig, cfg: FilterConfig, max_height: float,
                   leaf: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The components of `root` (label per voxel, -1 none) of cluster.min_voxels..max_voxels voxels that are
    objects (all of them without a table region: the filters off), largest first, with their table-frame
    extents (metres)."""
    objects, extents = [], []
    for c in components_to_clusters(root, cluster.min_voxels, cluster.max_voxels):
        cp = take(centroids, c)
        if region is None:
            ok, extent = True, table_extent(cp, fit)[0]
        else:
            ok, extent = is_object(cp, fit, region, cfg, max_height, leaf)
        if ok:
            objects.append(c)
            extents.append(extent)
    return objects, extents


def unclaimed_above(points: np.ndarray, heights: np.ndarray, candidates: np.ndarray, objects: list[np.ndarray],
                    fit: PlaneFit, leaf: float, gap: float, reach: float) -> np.ndarray:
    """Per object (voxel index arrays into `points`, metres), how many `candidates` voxels (a mask: above the
    table, in the workspace) that belong to no object lie over its footprint (its voxels' feet on the plane,
    on a grid of `leaf` metres grown by one cell), higher than its top + `gap` and at most its top + `reach`
    (metres): the mass of something that stands right over it, as a robot arm rises from its base (the joint
    unseen) or a gripper closes on what it holds."""
    counts = np.zeros(len(objects), np.int64)
    if not objects:
        return counts
    claimed = np.zeros(len(points), bool)
    for c in objects:
        claimed[c] = True
    tops = np.array([heights[c].max() for c in objects])
    free = np.flatnonzero(candidates & ~claimed & (heights > tops.min() + gap) & (heights <= tops.max() + reach))
    if len(free) == 0:
        return counts
    basis = plane_basis(fit.normal).astype(np.float64).T / leaf
    key = lambda idx: _cell_keys(np.floor(points[idx].astype(np.float64) @ basis).astype(np.int64))  # noqa: E731
    free_key, free_h = key(free), heights[free]
    grow = np.array([(du, dv) for du in (-1, 0, 1) for dv in (-1, 0, 1)], np.int64)
    for k, c in enumerate(objects):
        near = (free_h > tops[k] + gap) & (free_h <= tops[k] + reach)
        if not near.any():
            continue
        cells = np.floor(points[c].astype(np.float64) @ basis).astype(np.int64)
        foot = np.unique(_cell_keys((cells[:, None, :] + grow[None]).reshape(-1, 2)))
        counts[k] = int(np.count_nonzero(np.isin(free_key[near], foot)))
    return counts


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per (u, v) grid cell (|u|, |v| < 2**31)."""
    return cells[:, 0] * (1 << 32) + cells[:, 1]


def drop_overhung(points: np.ndarray, heights: np.ndarray, candidates: np.ndarray, objects: list[np.ndarray],
                  extents: list[np.ndarray], fit: PlaneFit, leaf: float,
                  cfg: FilterConfig) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The objects and extents without those something else stands over (FilterConfig.max_overhang): on real
    frames the robot's base and its gripper, whose arm above them is cut off from them by self-occlusion."""
    over = unclaimed_above(points, heights, candidates, objects, fit, leaf, cfg.overhang_gap, cfg.overhang_reach)
    whole = [k for k in range(len(objects)) if over[k] < cfg.max_overhang]
    return [objects[k] for k in whole], [extents[k] for k in whole]
