"""Stage 10b (beyond the paper): close the pinholes of the objects' masks in the label image.

An object's pixels are gathered through the voxels its cluster owns, so a pixel whose point fell into a voxel
of no object (a cell the downsampling stride never hashed, a speck of sensor noise) leaves a hole inside the
object's mask, a ragged piece of boundary where the object is whole. A hole is filled with the label around it
when it is small, enclosed by that one label, and not seen through: only its pixels with depth no farther than
`max_behind` metres behind the object pixels bordering it join (a mug handle's eye, which shows the table
behind, stays open; pixels without depth stay out, having no point). The joined pixels are measured with the
object, so the label image still holds exactly each object's measured points.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..camera import CameraModel
from ..config import MaskConfig
from .objects import ObjectPixels


NONE = (np.zeros(0, np.int64),) * 3


def hole_pixels(labels: np.ndarray, depth: np.ndarray, min_depth: float = 0.0, max_depth: float = np.inf,
                max_hole_fraction: float = MaskConfig.max_hole_fraction,
                max_behind: float = MaskConfig.max_behind) -> tuple[np.ndarray, ...]:
    """Rows, columns and labels of the pixels that fill the pinholes of the label image (uint16, 0 = none) by
    the rule of this module's docstring: holes of up to `max_hole_fraction` of the image's pixels; `depth` in
    metres on the same grid, pixels from min_depth to max_depth metres."""
    rows = np.flatnonzero(labels.max(axis=1))
    if len(rows) == 0:
        return NONE
    cols = np.flatnonzero(labels[rows[0]:rows[-1] + 1].max(axis=0))  # the labelled window's columns
    win = np.s_[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    lab, z = labels[win], depth[win]
    n, comp = cv2.connectedComponents((lab == 0).astype(np.uint8), connectivity=4)
    small = np.bincount(comp.ravel(), minlength=n) <= max_hole_fraction * labels.size
    small[0] = False  # component 0: the labelled pixels
    small[np.concatenate([comp[0], comp[-1], comp[:, 0], comp[:, -1]])] = False  # on the window's edge: open
    if not small.any():
        return NONE
    w = lab.shape[1]
    flat_comp, flat_lab, flat_z = comp.ravel(), lab.ravel(), z.ravel()
    idx = np.flatnonzero(small[flat_comp])  # pixels of the candidate holes (none on the window's edge)
    if len(idx) == 0:
        return NONE
    hole = np.tile(flat_comp[idx], 4)
    around = np.concatenate([idx + 1, idx - 1, idx + w, idx - w])
    neighbour, nz = flat_lab[around].astype(np.int64), flat_z[around]
    bordering = neighbour > 0
    hole, neighbour, nz = hole[bordering], neighbour[bordering], nz[bordering]
    keys = np.unique(hole.astype(np.int64) << 16 | neighbour)
    label_count = np.bincount(keys >> 16, minlength=n)
    only = np.zeros(n, np.int64)
    only[keys >> 16] = keys & 0xFFFF
    farthest = np.zeros(n)
    np.maximum.at(farthest, hole, nz.astype(np.float64))  # float64 like farthest: numpy's fast path, no casting
    c, zc = flat_comp[idx], flat_z[idx]
    measured = (zc > 0) & (zc >= min_depth) & (zc <= max_depth)
    fill = (label_count[c] == 1) & measured & (zc <= farthest[c] + max_behind)
    r, q = np.divmod(idx[fill], w)
    return r + rows[0], q + cols[0], only[c[fill]]


def fill_object_holes(stats: ObjectPixels, depth: np.ndarray, camera: CameraModel, min_depth: float,
                      max_depth: float, **rule) -> ObjectPixels:
    """`stats` (geomdet.proposals.objects.object_pixels) with the pinhole pixels (hole_pixels; `rule`: its limits) added to
    their objects: label image, pixel counts, centroids, 3D boxes and colour-image extents (metres, depth
    frame; pixels)."""
    return add_pixels(stats, *hole_pixels(stats.labels, depth, min_depth, max_depth, **rule), depth, camera)


def add_pixels(stats: ObjectPixels, r: np.ndarray, q: np.ndarray, k: np.ndarray, depth: np.ndarray,
               camera: CameraModel) -> ObjectPixels:
    """`stats` with the pixels at rows r, columns q added to objects k (labels, 1-based) and measured with them
    (`fill_object_holes`' second half; the device path finds the hole pixels on the device)."""
    if len(r) == 0:
        return stats
    labels = stats.labels.copy()
    labels[r, q] = k.astype(labels.dtype)
    k = k - 1
    points = camera.depth.deproject(np.stack([q, r], axis=1), depth[r, q].astype(np.float64))
    n = len(stats.counts)
    added = np.bincount(k, minlength=n)
    sums = np.stack([np.bincount(k, points[:, a], minlength=n) for a in range(3)], axis=1)
    counts = stats.counts + added
    centroids = (stats.centroids * stats.counts[:, None] + sums) / np.maximum(counts, 1)[:, None]
    box_min, box_max, extent = stats.box_min.copy(), stats.box_max.copy(), stats.image_extent.copy()
    _at_by_column(np.minimum, box_min, k, points)
    _at_by_column(np.maximum, box_max, k, points)
    cam = camera.depth_to_color_points(points)
    front = cam[:, 2] > 0
    uv = camera.color.project(cam[front])
    kf = k[front]
    for a, (fn, col) in enumerate(((np.fmin, 0), (np.fmin, 1), (np.fmax, 0), (np.fmax, 1))):
        fn.at(extent[:, a], kf, uv[:, col])
    return ObjectPixels(labels=labels, counts=counts, centroids=centroids, box_min=box_min, box_max=box_max,
                        image_extent=extent)


def _at_by_column(ufunc, out: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:
    """``ufunc.at(out, index, values)`` for (K, C) `out` and (N, C) `values`, one column at a time: numpy's fast
    path (1-D, contiguous, no casting) instead of its generic one, 5-7x faster, the same values."""
    for a in range(out.shape[1]):
        column = np.ascontiguousarray(out[:, a])
        ufunc.at(column, index, np.ascontiguousarray(values[:, a]))
        out[:, a] = column
