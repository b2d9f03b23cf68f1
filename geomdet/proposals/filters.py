"""Stage 6: which clusters are objects on the table, not pieces of the table at its edge or walls (beyond the
paper, which reports no false positives). The rule's thresholds are geomdet.config.FilterConfig's fields."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import ClusterConfig, FilterConfig
from ..rows import take
from .cluster import components_to_clusters
from .objects import table_extent
from .plane import Footprint, PlaneFit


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
