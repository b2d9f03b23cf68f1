"""Stage 10: per-object measurements: centroid, 3D box, table-frame extent, image box (paper eq. 1), crop box."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..camera import CameraModel
from ..kernels import objects as ko
from ..result import DetectedObject
from ..rows import column_mean, take
from ..warp_arrays import to_warp
from .cluster import cluster_labels
from .plane import PlaneFit, plane_basis
from .voxels import VoxelCloud


@dataclass
class ObjectPixels:
    """Raw-pixel statistics of K objects: label image (H, W) uint16 (0 = none, k = object k-1), pixel counts,
    centroids and 3D boxes (metres, depth frame), and colour-image boxes [u_min, v_min, u_max, v_max] of the
    projected points (pixel coordinates, NaN if no point projects in front of the colour camera)."""

    labels: np.ndarray
    counts: np.ndarray
    centroids: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    image_extent: np.ndarray


def object_pixels(depth: np.ndarray, camera: CameraModel, voxels: VoxelCloud, clusters: list[np.ndarray],
                  min_depth: float, max_depth: float, device: str = "cpu") -> ObjectPixels:
    """Gather every valid pixel (min_depth..max_depth metres) of each cluster's voxels and measure the objects
    from those raw points."""
    k = len(clusters)
    voxel_object = cluster_labels(clusters, len(voxels))
    h, w = depth.shape
    d = to_warp(np.ascontiguousarray(depth, dtype=np.float32), float, device)
    kk = max(k, 1)
    region = np.zeros((h, w), dtype=np.uint8)
    boxes = _pixel_regions(voxels, clusters, camera, w, h).tolist()
    for bu0, bu1, bv0, bv1 in boxes:
        region[bv0:bv1, bu0:bu1] = 1
    u0, u1 = min((b[0] for b in boxes), default=0), max((b[1] for b in boxes), default=0)
    v0, v1 = min((b[2] for b in boxes), default=0), max((b[3] for b in boxes), default=0)
    labels = to_warp(np.zeros((h, w), np.uint16), wp.uint16, device)
    counts = to_warp(np.zeros(kk, np.int32), wp.int32, device)
    sums = to_warp(np.zeros((kk, 3), np.int64), wp.int64, device)
    bmin = to_warp(np.full((kk, 3), np.inf, np.float32), wp.vec3, device)
    bmax = to_warp(np.full((kk, 3), -np.inf, np.float32), wp.vec3, device)
    box2d = to_warp(np.tile(np.array([np.inf, np.inf, -np.inf, -np.inf], np.float32), (kk, 1)), float, device)
    T = camera.depth_to_color
    di, ci = camera.depth, camera.color
    wp.launch(ko.object_pixels, dim=max(v1 - v0, 0),
              inputs=[d, 1.0 / di.fx, 1.0 / di.fy, di.cx, di.cy, 1.0 / voxels.leaf, float(min_depth),
                      float(max_depth), voxels.wp_keys, voxels.wp_slot_voxel,
                      to_warp(voxel_object, wp.int32, device),
                      wp.mat33(T[:3, :3].astype(np.float32)), wp.vec3(*T[:3, 3].astype(np.float32)),
                      ci.fx, ci.fy, ci.cx, ci.cy, to_warp(region, wp.uint8, device), u0, u1, v0],
              outputs=[labels, counts, sums, bmin, bmax, box2d], device=device)
    n = counts.numpy()[:k]
    cen = sums.numpy()[:k] / (np.maximum(n, 1)[:, None] * 1.0e7)
    ext = box2d.numpy()[:k].astype(np.float64)
    ext[~np.isfinite(ext)] = np.nan
    return ObjectPixels(labels=labels.numpy(), counts=n, centroids=cen,
                        box_min=bmin.numpy()[:k].reshape(-1, 3).astype(np.float64),
                        box_max=bmax.numpy()[:k].reshape(-1, 3).astype(np.float64), image_extent=ext)


def _pixel_regions(voxels: VoxelCloud, clusters: list[np.ndarray], camera: CameraModel, width: int,
                   height: int) -> np.ndarray:
    """(K, 4) depth-image columns [u0, u1) and rows [v0, v1) that hold every pixel of each cluster's voxels: each
    voxel's centroid projection grown by the projected cell diagonal ([0, 0, 0, 0] for an empty cluster)."""
    sizes = np.array([len(c) for c in clusters], dtype=np.int64)
    out = np.zeros((len(clusters), 4), dtype=np.int64)
    full = np.flatnonzero(sizes)
    if len(full) == 0:
        return out
    c = take(voxels.centroids, np.concatenate([clusters[k] for k in full])).astype(np.float64)
    z = np.maximum(c[:, 2], 1e-6)
    di = camera.depth
    u = di.fx * c[:, 0] / z + di.cx
    v = di.fy * c[:, 1] / z + di.cy
    margin = 1.8 * voxels.leaf * max(di.fx, di.fy) / z + 1
    starts = np.r_[0, np.cumsum(sizes[full])[:-1]]
    out[full, 0] = np.clip(np.floor(np.minimum.reduceat(u - margin, starts)), 0, width)
    out[full, 1] = np.clip(np.ceil(np.maximum.reduceat(u + margin, starts)) + 1, 0, width)
    out[full, 2] = np.clip(np.floor(np.minimum.reduceat(v - margin, starts)), 0, height)
    out[full, 3] = np.clip(np.ceil(np.maximum.reduceat(v + margin, starts)) + 1, 0, height)
    return out


def pixel_boxes(extents: np.ndarray, width: int, height: int) -> np.ndarray:
    """(K, 4) projected extents [u_min, v_min, u_max, v_max] (pixel centres) -> (K, 4) int [u0, v0, u1, v1]
    (u1, v1 exclusive), clamped to the image; all zero where an extent is not finite."""
    e = np.asarray(extents, dtype=np.float64).reshape(-1, 4)
    finite = np.all(np.isfinite(e), axis=1)
    boxes = np.floor(np.where(finite[:, None], e, 0.0) + 0.5).astype(np.int64) + [0, 0, 1, 1]
    boxes = np.clip(boxes, 0, [width, height, width, height])
    boxes[~finite] = 0
    return boxes


def grow_boxes(boxes: np.ndarray, border: float, width: int, height: int) -> np.ndarray:
    """Grow (K, 4) [u0, v0, u1, v1] pixel boxes by `border` of their size (half on each side; paper: 40 %) and
    clamp them to the image."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    du = 0.5 * border * (b[:, 2] - b[:, 0])
    dv = 0.5 * border * (b[:, 3] - b[:, 1])
    return np.stack([np.maximum(0, np.floor(b[:, 0] - du)), np.maximum(0, np.floor(b[:, 1] - dv)),
                     np.minimum(width, np.ceil(b[:, 2] + du)), np.minimum(height, np.ceil(b[:, 3] + dv))],
                    axis=1).astype(np.int64)


def table_extent(points: np.ndarray, plane: PlaneFit) -> tuple[np.ndarray, float, float]:
    """(width, depth, height) in metres of (N, 3) points in the table frame: width >= depth along the principal
    axes of the points' feet on the plane, height = the highest point above the plane. Also the cluster's
    thickness (metres, +-2 sigma along its least principal axis) and |cos| of the angle between that axis and
    the table normal: a thin cluster parallel to the table is a fragment of it, not an object."""
    mean = column_mean(points)
    q = (points - mean).T
    h = plane.normal @ q + (plane.normal @ mean + plane.d)
    vals, axes = np.linalg.eigh(q @ q.T / max(q.shape[1], 1))
    thickness = 4.0 * float(np.sqrt(max(vals[0], 0.0)))
    alignment = float(abs(axes[:, 0] @ plane.normal))
    uv = plane_basis(plane.normal) @ q
    _, vecs = np.linalg.eigh(uv @ uv.T)
    uv = vecs[:, ::-1].T @ uv
    span = uv.max(axis=1) - uv.min(axis=1)
    return np.array([span[0], span[1], max(float(h.max()), 0.0)]), thickness, alignment


def detected_objects(stats: ObjectPixels, extents: list[np.ndarray], n_voxels: list[int], camera: CameraModel,
                     border: float) -> list[DetectedObject]:
    """The stage's result: per object its tight colour-image box (from its pixels' projections), the crop (the
    box grown by `border` of its size), centroid, 3D box, table-frame extent (metres) and sizes."""
    cw, ch = camera.color.width, camera.color.height
    boxes = pixel_boxes(stats.image_extent, cw, ch)
    crops = grow_boxes(boxes, border, cw, ch).tolist()
    return [DetectedObject(box=box, crop=crops[k], position=stats.centroids[k].tolist(),
                           box_min=stats.box_min[k].tolist(), box_max=stats.box_max[k].tolist(),
                           extent=extents[k].tolist(), n_points=int(stats.counts[k]), n_voxels=n)
            for k, (box, n) in enumerate(zip(boxes.tolist(), n_voxels))]
