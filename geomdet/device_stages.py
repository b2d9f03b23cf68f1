"""The stages after the support plane on the device buffers of the single-frame path: height band, the table's
reach, base candidates, connected components (looked up in the frame's voxel hash table, which stays on the
device) and per-cluster records gathered with atomics (kernels in geomdet.kernels.stages), so that the host
receives the component label per voxel and one compact record per cluster in one wait.

`band_clusters` takes the `DeviceVoxelCloud` of `geomdet.device_path.FrameVoxels`; `Pipeline` uses it whenever
its voxel stage gives one (on a GPU by default). Its labels and clusters equal the host stages'
(height_band, within_reach, cluster_voxels, base_candidates, components_to_clusters): the same arithmetic in
float32 / float64, and component labels that do not depend on thread order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .camera import CameraModel
from .config import BaseConfig, ClusterConfig, FilterConfig, MaskConfig
from .device_path import DeviceVoxelCloud
from .kernels import holes as kh
from .kernels import objects as ko
from .kernels import stages as ks
from .kernels import voxel as kv
from .proposals.cluster import cell_reach, cluster_labels, half_neighbourhood
from .proposals.filters import TableRegion, object_verdict
from .proposals.masks import add_pixels
from .proposals.objects import ObjectPixels, _pixel_regions
from .proposals.plane import Footprint, PlaneFit, plane_basis
from .warp_arrays import mask_to_warp, to_warp


@dataclass(frozen=True)
class ClusterRecords:
    """Compact records of K clusters (components of min_voxels..max_voxels voxels), in order of their smallest
    voxel index `first`: voxel counts, mean centroids and covariances (metres, m^2), the spans of their feet on
    the plane along their major and minor axes (metres), grid boxes (cells, inclusive), top heights above the
    plane (metres) and voxels on the on-table / inner footprints (zero without a table region)."""

    first: np.ndarray
    counts: np.ndarray
    centroids: np.ndarray
    covariances: np.ndarray
    spans: np.ndarray
    grid_min: np.ndarray
    grid_max: np.ndarray
    top: np.ndarray
    on_table: np.ndarray
    inner: np.ndarray

    def largest_first(self) -> np.ndarray:
        """Record order by size, ties by smallest voxel index (geomdet.proposals.cluster's cluster order)."""
        return np.lexsort((self.first, -self.counts.astype(np.int64)))


@dataclass(frozen=True)
class BandClusters:
    """What the device stages give the host: per voxel its height above the plane (metres, float32), its
    component label (smallest member index, -1 for voxels not kept) and base-candidate mask (None with bases
    off), the cluster of each voxel (record index, -1 none), the clusters' records and the device time of the
    launches (ms, CUDA events; None on the CPU)."""

    heights: np.ndarray
    root: np.ndarray
    base: np.ndarray | None
    cluster: np.ndarray
    records: ClusterRecords
    device_ms: float | None = None

    @property
    def keep(self) -> np.ndarray:
        """The voxels clustered: in the band, over the reach (height_band + within_reach)."""
        return self.root >= 0

    def clusters(self) -> list[np.ndarray]:
        """Voxel index arrays of the clusters, largest first (components_to_clusters' list)."""
        order = np.argsort(self.cluster, kind="stable")
        starts = np.searchsorted(self.cluster[order], np.arange(len(self.records.counts) + 1))
        groups = [order[starts[k]:starts[k + 1]] for k in range(len(self.records.counts))]
        return [groups[k] for k in self.records.largest_first()]


def footprint_args(fp: Footprint | None) -> list:
    """A footprint grid's kernel arguments: in-plane axes, origin, cell (metres) and the grid (uint8)."""
    if fp is None:
        return [wp.vec3d(0.0, 0.0, 0.0), wp.vec3d(0.0, 0.0, 0.0), wp.vec2d(0.0, 0.0), 1.0]
    e1, e2 = (wp.vec3d(*(float(x) for x in row)) for row in fp.basis)
    return [e1, e2, wp.vec2d(*(float(x) for x in fp.origin)), float(fp.cell)]


class BandStage:
    """The device stages after the support plane (`__call__`), with buffers on `device` reused across frames
    (grown to a power of two of the voxel count) and reset by one launch per frame; the host receives the
    cluster count (the one wait), one packed table of the cluster records and four per-voxel arrays."""

    def __init__(self, device: str):
        self.device = device
        self._cuda = wp.get_device(device).is_cuda
        self._capacity = 0
        self._offsets: dict[int, wp.array] = {}

    def _reserve(self, n: int) -> None:
        if n <= self._capacity:
            return
        cap = 1 << int(np.ceil(np.log2(max(n, 2))))
        dev, self._capacity = self.device, cap
        i32 = lambda *shape: wp.empty(shape, dtype=wp.int32, device=dev)
        self.heights = wp.empty(cap, dtype=float, device=dev)
        for name in ("keep", "base", "parent", "root", "size", "flag", "offset", "cluster", "first", "counts",
                     "on_table", "inner"):
            setattr(self, name, i32(cap))
        self.grid_min, self.grid_max = i32(cap, 3), i32(cap, 3)
        self.sums = wp.empty((cap, 3), dtype=wp.int64, device=dev)
        self.moments = wp.empty((cap, 9), dtype=wp.int64, device=dev)
        self.top = wp.empty(cap, dtype=wp.float64, device=dev)
        self.lo = wp.empty((cap, 2), dtype=wp.float64, device=dev)
        self.hi = wp.empty((cap, 2), dtype=wp.float64, device=dev)
        self.axis = wp.empty(cap, dtype=wp.vec2d, device=dev)
        self.packed = wp.empty((cap, ks.RECORD_COLUMNS), dtype=wp.float64, device=dev)
        self.total = i32(1)
        self.no_grid = wp.zeros((1, 1), dtype=wp.uint8, device=dev)

    def _neighbourhood(self, reach: int) -> wp.array:
        if reach not in self._offsets:
            self._offsets[reach] = to_warp(half_neighbourhood(reach), wp.vec3i, self.device)
        return self._offsets[reach]

    def __call__(self, voxels: DeviceVoxelCloud, in_workspace: np.ndarray, fit: PlaneFit, region: TableRegion | None,
                 floor: float, top: float, bases: BaseConfig, cluster: ClusterConfig) -> BandClusters:
        """Band, reach, base candidates, components and cluster records of one frame's device voxels over the
        support plane `fit` (inliers over all voxels); floor / top: the band (cut_height, band max_height,
        metres). Uploads the workspace and inlier masks and the footprint grids."""
        device, n = self.device, len(voxels)
        self._reserve(n)
        events = None
        if self._cuda:
            events = [wp.Event(device, enable_timing=True) for _ in range(2)]
            wp.get_stream(device).record_event(events[0])
        grids = {name: (to_warp(np.ascontiguousarray(getattr(region, name).grid, dtype=np.uint8), wp.uint8, device)
                        if region is not None else self.no_grid) for name in ("reach", "on_table", "inner")}
        basis = footprint_args(region.reach if region is not None else None)
        with_bases = bases.enabled and bases.min_height < floor
        base_floor = bases.min_height if with_bases else float(floor)
        normal = wp.vec3(*(float(x) for x in fit.normal.astype(np.float32)))
        wp.launch(ks.reset_records, dim=n, outputs=[self.parent, self.size, self.counts, self.sums, self.moments,
                                                    self.grid_min, self.grid_max, self.top, self.on_table,
                                                    self.inner, self.lo, self.hi], device=device)
        wp.launch(ks.band_voxels, dim=n,
                  inputs=[voxels.wp_centroids, mask_to_warp(in_workspace, device), mask_to_warp(fit.inliers, device),
                          normal, float(np.float32(fit.d)), float(floor), float(top), float(base_floor),
                          int(region is not None), *basis, grids["reach"]],
                  outputs=[self.heights, self.keep, self.base], device=device)
        wp.launch(ks.link_kept, dim=n,
                  inputs=[voxels.wp_grid, voxels.wp_centroids, self.keep, voxels.wp_keys, voxels.wp_slot_voxel,
                          self._neighbourhood(cell_reach(cluster.tolerance, voxels.leaf)), float(cluster.tolerance)],
                  outputs=[self.parent], device=device)
        wp.launch(ks.label_components, dim=n, inputs=[self.keep, self.parent], outputs=[self.root, self.size],
                  device=device)
        max_voxels = cluster.max_voxels if cluster.max_voxels is not None else n
        wp.launch(ks.mark_clusters, dim=n, inputs=[self.root, self.size, int(cluster.min_voxels), int(max_voxels)],
                  outputs=[self.flag], device=device)
        wp.utils.array_scan(self.flag[:n], self.offset[:n], inclusive=False)
        wp.launch(ks.count_clusters, dim=1, inputs=[self.flag, self.offset, n], outputs=[self.total], device=device)
        on_table, inner = (footprint_args(getattr(region, x) if region is not None else None)[2:]
                           for x in ("on_table", "inner"))
        wp.launch(ks.cluster_records, dim=n,
                  inputs=[self.root, self.flag, self.offset, voxels.wp_centroids, voxels.wp_grid,
                          wp.vec3d(*(float(x) for x in fit.normal)), float(fit.d), int(region is not None),
                          *basis[:2], *on_table, grids["on_table"], *inner, grids["inner"]],
                  outputs=[self.cluster, self.first, self.counts, self.sums, self.moments, self.grid_min,
                           self.grid_max, self.top, self.on_table, self.inner], device=device)
        e1, e2 = (wp.vec3d(*(float(x) for x in row)) for row in plane_basis(fit.normal))
        wp.launch(ks.cluster_axes, dim=n, inputs=[self.moments, self.counts, e1, e2], outputs=[self.axis],
                  device=device)
        wp.launch(ks.cluster_spans, dim=n, inputs=[self.cluster, self.first, voxels.wp_centroids, e1, e2, self.axis],
                  outputs=[self.lo, self.hi], device=device)
        wp.launch(ks.pack_records, dim=n,
                  inputs=[self.total, self.first, self.counts, self.sums, self.moments, self.grid_min, self.grid_max,
                          self.top, self.on_table, self.inner, self.lo, self.hi], outputs=[self.packed],
                  device=device)
        if events is not None:
            wp.get_stream(device).record_event(events[1])
        k = int(self.total.numpy()[0])  # the one wait
        device_ms = wp.get_event_elapsed_time(*events) if events is not None else None
        host = lambda a: np.array(a[:n].numpy())  # copies: the buffers are reused
        packed = np.array(self.packed[:k].numpy()) if k else np.zeros((0, ks.RECORD_COLUMNS))
        counts = packed[:, 1].astype(np.int32)
        scale = np.maximum(counts, 1).astype(np.float64)[:, None]
        m = packed[:, 5:14] / (scale * ks.MOMENT_POINT)  # about the first voxel's centroid: E[q], E[q q^T]
        cov = np.empty((k, 3, 3))
        for idx, (a, b) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
            cov[:, a, b] = cov[:, b, a] = m[:, 3 + idx] - m[:, a] * m[:, b]
        records = ClusterRecords(first=packed[:, 0].astype(np.int32), counts=counts,
                                 centroids=packed[:, 2:5] / (scale * kv.FIXED_POINT), covariances=cov,
                                 spans=packed[:, 25:27] - packed[:, 23:25], grid_min=packed[:, 14:17].astype(np.int32),
                                 grid_max=packed[:, 17:20].astype(np.int32), top=packed[:, 20],
                                 on_table=packed[:, 21].astype(np.int32), inner=packed[:, 22].astype(np.int32))
        return BandClusters(heights=host(self.heights), root=host(self.root),
                            base=host(self.base).astype(bool) if with_bases else None, cluster=host(self.cluster),
                            records=records, device_ms=device_ms)


def band_clusters(voxels: DeviceVoxelCloud, in_workspace: np.ndarray, fit: PlaneFit, region: TableRegion | None,
                  floor: float, top: float, bases: BaseConfig, cluster: ClusterConfig,
                  device: str) -> BandClusters:
    """`BandStage` for one frame (fresh buffers): band, reach, base candidates, components and cluster records
    over the support plane `fit`."""
    return BandStage(device)(voxels, in_workspace, fit, region, floor, top, bases, cluster)


def record_extent(records: ClusterRecords, k: int, fit: PlaneFit) -> tuple[np.ndarray, float, float]:
    """geomdet.proposals.objects.table_extent of cluster k from its record: (width, depth, height) in metres,
    thickness (metres, +-2 sigma along its least principal axis) and |cos| of that axis to the table normal."""
    vals, axes = np.linalg.eigh(records.covariances[k])
    thickness = 4.0 * float(np.sqrt(max(vals[0], 0.0)))
    alignment = float(abs(axes[:, 0] @ fit.normal))
    return np.array([records.spans[k, 0], records.spans[k, 1], max(float(records.top[k]), 0.0)]), thickness, alignment


def filter_records(band: BandClusters, fit: PlaneFit, region: TableRegion | None, cfg: FilterConfig,
                   max_height: float, leaf: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """geomdet.proposals.filters.filter_objects on the device stages' cluster records: the clusters that are
    objects (all of them without a table region), largest first, and their table-frame extents (metres)."""
    r = band.records
    clusters = band.clusters()
    objects, extents = [], []
    for c, k in zip(clusters, r.largest_first()):
        extent, thickness, alignment = record_extent(r, k, fit)
        if region is not None:
            if r.on_table[k] / r.counts[k] < cfg.min_on_table:
                continue
            if not object_verdict(extent, thickness, alignment, lambda: r.inner[k] / r.counts[k], cfg, max_height,
                                  leaf):
                continue
        objects.append(c)
        extents.append(extent)
    return objects, extents


class DeviceHoles:
    """geomdet.proposals.masks.hole_pixels on a label image and depth image on `device` (kernels
    geomdet.kernels.holes), with per-pixel buffers reused across frames of one shape: the same pixels, in the
    same row-major order, with the same labels; the host receives their count and then the list."""

    def __init__(self, device: str):
        self.device = device
        self._shape = None

    def _reserve(self, shape: tuple) -> None:
        if shape == self._shape:
            return
        n, dev = shape[0] * shape[1], self.device
        self._shape = shape
        for name in ("parent", "size", "edge", "label_min", "label_max", "fill", "offset"):
            setattr(self, name, wp.empty(n, dtype=wp.int32, device=dev))
        self.farthest = wp.empty(n, dtype=float, device=dev)
        self.window = wp.empty(4, dtype=wp.int32, device=dev)
        self.out = wp.empty((n + 1, 3), dtype=wp.int32, device=dev)
        self.scan_temp = wp.empty(max(wp.utils.array_scan_temp_storage_size(n, wp.int32, dev), 1), dtype=wp.uint8,
                                  device=dev)

    def __call__(self, labels: wp.array, depth: wp.array, min_depth: float, max_depth: float,
                 max_hole_fraction: float, max_behind: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows, columns and labels (1-based) of the pixels that fill the pinholes of a (H, W) uint16 label image
        (0 = none), `depth` the frame's (H, W) metres on the device."""
        h, w = labels.shape
        self._reserve((h, w))
        dev = self.device
        self.window.assign(np.array([h, -1, w, -1], np.int32))
        wp.launch(kh.label_window, dim=(h, w), inputs=[labels], outputs=[self.window], device=dev)
        records = [self.parent, self.size, self.edge, self.label_min, self.label_max, self.farthest]
        wp.launch(kh.start_holes, dim=(h, w), inputs=[labels, self.window], outputs=records, device=dev)
        wp.launch(kh.link_holes, dim=(h, w), inputs=[labels, self.parent], device=dev)
        wp.launch(kh.measure_holes, dim=(h, w), inputs=[labels, depth, self.window] + records, device=dev)
        wp.launch(kh.mark_fill, dim=(h, w),
                  inputs=[labels, depth] + records + [float(max_hole_fraction) * h * w, float(min_depth),
                                                      float(max_depth), float(max_behind)],
                  outputs=[self.fill], device=dev)
        wp.utils.array_scan(self.fill, self.offset, inclusive=False, temp_storage=self.scan_temp)
        wp.launch(kh.list_fill, dim=h * w, inputs=[self.fill, self.offset, self.parent, self.label_min, w],
                  outputs=[self.out], device=dev)
        n = int(self.out[h * w:].numpy()[0, 0])  # the wait
        listed = self.out[:n].numpy().astype(np.int64)
        return listed[:, 0], listed[:, 1], listed[:, 2]


class ObjectStage:
    """geomdet.proposals.objects.object_pixels (and, with fill_holes, fill_object_holes) on the frame's depth
    image already on the device, with buffers kept across frames: the pixel regions painted there from the
    clusters' boxes, the label image and the per-object accumulators reset there by launches (no array made
    per frame), the records packed into one table (one download) beside the label image. Uploads the voxel ->
    object map and the boxes."""

    def __init__(self, device: str):
        self.device = device
        self.holes = DeviceHoles(device)
        self._shape = None
        self._capacity = 0

    def _reserve(self, shape: tuple, k: int) -> None:
        dev = self.device
        if shape != self._shape:
            self._shape = shape
            self.region = wp.empty(shape, dtype=wp.uint8, device=dev)
            self.labels = wp.empty(shape, dtype=wp.uint16, device=dev)
        if k > self._capacity:
            cap = 1 << int(np.ceil(np.log2(max(k, 8))))
            self._capacity = cap
            self.counts = wp.empty(cap, dtype=wp.int32, device=dev)
            self.sums = wp.empty((cap, 3), dtype=wp.int64, device=dev)
            self.bmin = wp.empty(cap, dtype=wp.vec3, device=dev)
            self.bmax = wp.empty(cap, dtype=wp.vec3, device=dev)
            self.box2d = wp.empty((cap, 4), dtype=float, device=dev)
            self.packed = wp.empty((cap, ks.OBJECT_COLUMNS), dtype=wp.float64, device=dev)

    def __call__(self, voxels: DeviceVoxelCloud, camera: CameraModel, clusters: list[np.ndarray], min_depth: float,
                 max_depth: float, masks: MaskConfig | None = None, depth: np.ndarray | None = None) -> ObjectPixels:
        """The raw-pixel statistics of the clusters' objects; with `masks` (fill_holes on) their pinholes found on
        the device (DeviceHoles) and measured with their objects on the host (masks.add_pixels; `depth`: the
        frame's depth image, metres)."""
        k, device = len(clusters), self.device
        h, w = voxels.wp_depth.shape
        self._reserve((h, w), max(k, 1))
        boxes = _pixel_regions(voxels, clusters, camera, w, h)
        self.region.zero_()
        self.labels.zero_()
        if k:
            wp.launch(ks.paint_boxes, dim=(k, h), inputs=[to_warp(boxes.astype(np.int32), wp.int32, device)],
                      outputs=[self.region], device=device)
            wp.launch(ks.reset_objects, dim=k, outputs=[self.counts, self.sums, self.bmin, self.bmax, self.box2d],
                      device=device)
        u0, u1 = (int(boxes[:, 0].min()), int(boxes[:, 1].max())) if k else (0, 0)
        v0, v1 = (int(boxes[:, 2].min()), int(boxes[:, 3].max())) if k else (0, 0)
        t = camera.depth_to_color
        di, ci = camera.depth, camera.color
        if v1 > v0:
            wp.launch(ko.object_pixels, dim=v1 - v0,
                      inputs=[voxels.wp_depth, 1.0 / di.fx, 1.0 / di.fy, di.cx, di.cy, 1.0 / voxels.leaf,
                              float(min_depth), float(max_depth), voxels.wp_keys, voxels.wp_slot_voxel,
                              to_warp(cluster_labels(clusters, len(voxels)), wp.int32, device),
                              wp.mat33(t[:3, :3].astype(np.float32)), wp.vec3(*t[:3, 3].astype(np.float32)),
                              ci.fx, ci.fy, ci.cx, ci.cy, self.region, u0, u1, v0],
                      outputs=[self.labels, self.counts, self.sums, self.bmin, self.bmax, self.box2d],
                      device=device)
        fill = masks is not None and masks.fill_holes and k > 0
        if fill:
            hole = self.holes(self.labels, voxels.wp_depth, min_depth, max_depth, masks.max_hole_fraction,
                              masks.max_behind)
        if k:
            wp.launch(ks.pack_objects, dim=k, inputs=[self.counts, self.sums, self.bmin, self.bmax, self.box2d],
                      outputs=[self.packed], device=device)
            packed = np.array(self.packed[:k].numpy())  # copies: the buffers are reused
        else:
            packed = np.zeros((0, ks.OBJECT_COLUMNS))
        n = packed[:, 0].astype(np.int32)
        ext = packed[:, 10:14].copy()
        ext[~np.isfinite(ext)] = np.nan
        stats = ObjectPixels(labels=np.array(self.labels.numpy()), counts=n,
                             centroids=packed[:, 1:4].astype(np.int64) / (np.maximum(n, 1)[:, None] * kv.FIXED_POINT),
                             box_min=packed[:, 4:7].copy(), box_max=packed[:, 7:10].copy(), image_extent=ext)
        return add_pixels(stats, *hole, depth, camera) if fill else stats

