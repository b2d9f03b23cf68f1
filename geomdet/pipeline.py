"""The proposal pipeline (the paper's Algorithm 1) and recognition of its proposals, composed from the stages."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import warp as wp

from .cluster import cluster_voxels, components_to_clusters, dense_grid, grow_objects
from .frame import Frame
from .glue import glue_recognised
from .masks import fill_object_holes
from .objects import grow_boxes, object_pixels, pixel_boxes, table_extent
from .occlusion import merge_occluded
from .plane import find_support
from .result import DetectedObject, Detection, Plane
from .rows import columns, take
from .split import split_clusters
from .voxels import VoxelHasher


BASE_STEPS = 2  # cells an object grows down into its base (geomdet.cluster.grow_objects)


@dataclass(frozen=True)
class ProposalConfig:
    """Parameters of the geometric proposals. Defaults follow the paper and its code (geom_rcnn, PCL-based):
    1 cm voxel leaf, RANSAC plane at 1-2 cm, Euclidean clusters at 2 cm tolerance with at least 50 points,
    crops grown by a 40 % border. Two stages beyond the paper are on by default (``split``,
    ``merge_occluded``); turning both off gives the paper's pipeline."""

    leaf_size: float = 0.01
    """voxel grid leaf (metres); the paper's code downsamples at 1 cm."""
    min_depth: float = 0.2
    """nearest valid depth (metres); closer pixels are treated as invalid."""
    max_depth: float = 4.0
    """farthest valid depth (metres)."""
    pixel_stride: int = 2
    """hash every n-th pixel in u and v (the paper's point fraction alpha; 2 keeps a quarter). A 1 cm voxel spans
    two or more Kinect pixels up to ~2.6 m, so voxels stay filled; objects are still measured from all
    their pixels."""
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """optional pass-through box ((x_min, y_min, z_min), (x_max, y_max, z_max)), metres, depth-camera frame."""
    distance_threshold: float = 0.015
    """RANSAC inlier distance to the plane (metres)."""
    num_hypotheses: int = 256
    """RANSAC plane hypotheses per plane, scored in parallel."""
    num_scored: int = 512
    """random voxels each hypothesis is scored on (the winner is then refined on all voxels)."""
    max_planes: int = 4
    """planes extracted as supporting-plane candidates (see geomdet.plane): e.g. floor, wall, table and a big
    object's face."""
    min_plane_points: int = 300
    """voxels a candidate plane must hold."""
    min_plane_area: float = 0.06
    """a candidate plane's footprint must span this many square metres (a table, not a box face)."""
    min_plane_density: float = 0.15
    """a candidate plane's inliers must fill this fraction of its footprint (leaf-sized cells)."""
    min_height: float = 0.005
    """lowest kept point above the plane (metres); at least distance_threshold in effect."""
    base_height: float = 0.006
    """objects regain their base: voxels from this height (metres) up to the cut (min_height or the RANSAC
    distance) that touch an object join it."""
    max_height: float = 0.5
    """highest kept point above the plane (metres)."""
    cluster_tolerance: float = 0.02
    """Euclidean cluster tolerance between voxel centroids (metres)."""
    min_cluster_size: int = 50
    """smallest object, in voxels (downsampled points, as in the paper's code)."""
    max_cluster_size: int = 25000
    """largest object, in voxels."""
    min_thickness: float = 0.012
    """a cluster thinner than this (metres, +-2 sigma across its flattest axis), parallel to the table (within
    ~30 degrees), lower than fragment_height and mostly at the table's edge is a piece of the table; thin
    and upright with its feet mostly off the visible table, or reaching the top of the height band, it is a
    wall. Either is dropped (the paper reports no false positives)."""
    fragment_height: float = 0.03
    """see min_thickness (metres)."""
    max_fragment_width: float = 0.5
    """a cluster wider than this (metres) and flat (thickness under 5 % of its width) is a wall or board."""
    min_on_table: float = 0.5
    """fraction of a cluster's voxels whose foot must lie on the table: the convex hull of the plane's visible
    inliers grown by table_margin."""
    table_margin: float = 0.1
    """margin (metres) around the visible table; objects at its edge hide the table under and behind them.
    Voxels more than three margins off the visible table are not clustered at all."""
    split: bool = True
    """split clusters of touching or stacked objects at concave creases (beyond the paper, which merges them;
    geomdet.split). On mOSD it lifts the overlap F-measure from 0.86 to 0.91."""
    crease_depth: float = 0.002
    """a voxel whose neighbours sit this far (metres) in front of its tangent plane lies in a crease."""
    max_crease_width: float = 0.2
    """a crease wider than this (metres) is a concave surface (a bowl's inside), not a junction: it does not cut."""
    merge_occluded: bool = True
    """rejoin the two parts of an object that the sensor sees as two, behind an occluder or across a band
    without depth (beyond the paper; geomdet.occlusion): tops at the same height, nearest voxels 2-20 cm
    apart, the gap between them nowhere seen through."""
    glue_recognised: bool = True
    """with a classifier: rejoin two proposals within 2 cm, one named a class and the other unknown or the same
    class (or a fragment under a quarter of its neighbour, whatever its name), when the crop of both is named
    that class and their joint size fits it (beyond the paper; geomdet.glue: the pieces the split cuts from an
    object with concave parts, like a toy airplane)."""
    fill_holes: bool = True
    """fill the pinholes of each object's mask in the label image that are not seen through (beyond the paper;
    geomdet.masks)."""
    border: float = 0.4
    """crop border: the image box grows by this fraction of its size (paper: 40 %)."""
    seed: int = 0
    """RANSAC seed; results are deterministic for a seed."""

    def __post_init__(self):
        positive = ("leaf_size", "max_depth", "distance_threshold", "max_height", "cluster_tolerance")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"ProposalConfig.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("pixel_stride", "num_hypotheses", "num_scored", "max_planes", "min_plane_points",
                     "min_cluster_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ProposalConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.min_depth >= self.max_depth:
            raise ValueError("ProposalConfig.min_depth must be below max_depth")
        if self.border < 0:
            raise ValueError(f"ProposalConfig.border must be >= 0, got {self.border}")
        if self.workspace is not None:
            lo, hi = np.asarray(self.workspace, dtype=float)
            if lo.shape != (3,) or not np.all(lo < hi):
                raise ValueError("ProposalConfig.workspace must be ((x_min, y_min, z_min), (x_max, y_max, z_max)) "
                                 "with min < max")

    @property
    def cut_height(self) -> float:
        """Height above the plane (metres) up to which voxels are dropped with the table: min_height, but never
        below the RANSAC inlier distance."""
        return max(self.min_height, self.distance_threshold)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ProposalConfig":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown proposal parameter(s): {', '.join(sorted(unknown))}")
        d = dict(d)
        if d.get("workspace") is not None:
            d["workspace"] = tuple(tuple(float(x) for x in c) for c in d["workspace"])
        return cls(**d)


def preload(device: str = "cpu") -> None:
    """Compile (or load from Warp's cache) and run every kernel once on a tiny synthetic frame, so that the first
    real frame is not slow."""
    from .camera import CameraModel, Intrinsics

    cam = CameraModel(Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5))
    v, u = np.mgrid[0:48, 0:64]
    depth = (1.0 + 0.002 * v).astype(np.float32)
    depth[20:28, 28:36] -= 0.08
    Pipeline(ProposalConfig(min_plane_points=20, min_cluster_size=2), device=device).detect(
        Frame.from_arrays(depth, None, cam))


class Pipeline:
    """Geometric proposals (and, with a classifier, recognition) for RGB-D frames.

    classifier: an object with ``classify(color, crops, extents) -> [(label, score, known)]`` (crops: colour-image
    boxes; extents: table-frame sizes in metres) and an optional ``border`` attribute (e.g.
    geomdet.recognition.Classifier); without one every object is labelled ``object``.

    opencv_threads: the thread count set on OpenCV (process-wide) at construction, None to leave it. The
    pipeline's OpenCV calls work on grids of a few thousand cells, where a thread pool costs more than it gives:
    one thread saves ~0.2 ms a frame on a 2-core CPU.
    """

    def __init__(self, config: ProposalConfig | None = None, device: str = "cpu", classifier=None,
                 opencv_threads: int | None = 1):
        wp.init()
        if opencv_threads is not None:
            import cv2

            cv2.setNumThreads(int(opencv_threads))
        self.config = config or ProposalConfig()
        self.device = str(wp.get_device(device))
        self.classifier = classifier
        self._hasher = VoxelHasher(self.device)

    def warmup(self) -> None:
        """Preload the kernels for this pipeline's device."""
        preload(self.device)

    def _objects_among(self, voxels, root: np.ndarray, fit, table, inner) -> tuple[list[np.ndarray], list]:
        """The components of `root` that are objects on the table: big enough, on the table (footprint `table`),
        and not a plane fragment (a piece of the table at its edge, or a wall); with their table-frame extents."""
        cfg = self.config
        objects, extents = [], []
        for c in components_to_clusters(root, cfg.min_cluster_size, cfg.max_cluster_size):
            cp = take(voxels.centroids, c)
            if table.contains(cp).mean() < cfg.min_on_table:
                continue
            extent, thickness, alignment = table_extent(cp, fit)
            thin = thickness < cfg.min_thickness
            at_edge = thin and inner.contains(cp).mean() < 0.5
            table_piece = at_edge and alignment > 0.85 and extent[2] < cfg.fragment_height
            wall = (extent[0] > cfg.max_fragment_width and thickness < 0.05 * extent[0]) or (
                thin and extent[2] > cfg.max_height - cfg.leaf_size) or (at_edge and alignment < 0.3)
            if table_piece or wall:
                continue
            objects.append(c)
            extents.append(extent)
        return objects, extents

    def _bases_and_grid(self, voxels, objects: list[np.ndarray], base: np.ndarray | None):
        """The base voxels the objects can grow into (within BASE_STEPS cells of their box) and one dense grid
        over objects and bases, shared by splitting and base growth (None if too large or nothing there)."""
        mask = np.zeros(len(voxels), dtype=bool)
        if objects:
            mask[np.concatenate(objects)] = True
            if base is not None:
                cells = columns(np.compress(mask, voxels.grid, axis=0))
                candidates = np.flatnonzero(base)
                g = columns(take(voxels.grid, candidates))
                near = np.all((g >= cells.min(axis=1)[:, None] - BASE_STEPS) &
                              (g <= cells.max(axis=1)[:, None] + BASE_STEPS), axis=0)
                base = np.zeros(len(voxels), dtype=bool)
                base[np.compress(near, candidates)] = True
        return base, dense_grid(voxels, mask if base is None else mask | base, device=self.device)

    def _merge_occluded(self, voxels, objects: list[np.ndarray], extents: list, fit, frame: Frame):
        """Objects and extents with the parts of occluded objects rejoined (geomdet.occlusion)."""
        cfg = self.config
        groups = merge_occluded(objects, [e[2] for e in extents], voxels.centroids, frame.depth,
                                voxels.pixel_slot, voxels.slot_voxel, cfg.pixel_stride, frame.camera.depth,
                                fit.normal, fit.d, cfg.cluster_tolerance,
                                table_height=cfg.cut_height)
        if len(groups) == len(objects):
            return objects, extents
        merged = [np.concatenate([objects[k] for k in g]) for g in groups]
        return merged, [table_extent(take(voxels.centroids, m), fit)[0] if len(g) > 1 else extents[g[0]]
                        for m, g in zip(merged, groups)]

    def detect_batch(self, frames: list[Frame]) -> list[Detection]:
        """Detect in several frames, one after the other (for the paper's stages over a whole batch in one launch
        per step, see geomdet.batch)."""
        return [self.detect(f) for f in frames]

    def detect(self, frame: Frame) -> Detection:
        """Find the objects standing on the supporting plane of one frame."""
        cfg = self.config
        t_start = time.perf_counter()
        timing = {}
        warnings: list[str] = []

        def lap(name, t):
            now = time.perf_counter()
            timing[name] = (now - t) * 1e3
            return now

        def empty(plane=None):
            timing["total"] = (time.perf_counter() - t_start) * 1e3
            return Detection([], plane, timing, np.zeros(frame.depth.shape, np.uint16), warnings)

        t = time.perf_counter()
        voxels = self._hasher(frame.depth, frame.camera.depth, cfg.leaf_size, cfg.min_depth, cfg.max_depth,
                              cfg.pixel_stride)
        t = lap("voxels", t)
        if len(voxels) < 3:
            warnings.append("no valid depth in range")
            return empty()
        pts = voxels.centroids
        in_ws = np.ones(len(pts), dtype=bool)
        if cfg.workspace is not None:
            lo, hi = np.asarray(cfg.workspace, dtype=np.float32)
            in_ws = np.all((pts >= lo) & (pts <= hi), axis=1)
        ws_idx = np.flatnonzero(in_ws)
        low = cfg.cut_height
        support, qualified = find_support(
            take(pts, ws_idx), np.take(voxels.counts, ws_idx), low, cfg.max_height, cfg.leaf_size,
            max_planes=cfg.max_planes, min_plane_points=cfg.min_plane_points, min_density=cfg.min_plane_density,
            min_area=cfg.min_plane_area, min_support=cfg.min_cluster_size, seed=cfg.seed,
            distance_threshold=cfg.distance_threshold, num_hypotheses=cfg.num_hypotheses,
            num_scored=cfg.num_scored, device=self.device)
        t = lap("plane", t)
        if support is None:
            warnings.append("no supporting plane found")
            return empty()
        fit = support.fit
        plane = Plane(tuple(float(x) for x in fit.normal), float(fit.d), int(fit.inliers.sum()))
        if not qualified:
            warnings.append("nothing stands on the plane")
            return empty(plane)
        inliers = np.zeros(len(pts), dtype=bool)
        inliers[np.compress(fit.inliers, ws_idx)] = True
        h = fit.height(pts)
        keep = in_ws & ~inliers & (h > low) & (h <= cfg.max_height)
        table = support.footprint.grown(cfg.table_margin)
        near = np.flatnonzero(keep)  # what stands far off the table (walls, shelves) cannot be on it: not clustered
        keep[near] = support.footprint.grown(3 * cfg.table_margin).contains(take(pts, near))
        root = cluster_voxels(voxels, keep, cfg.cluster_tolerance, self.device)
        inner = support.footprint.grown(-cfg.table_margin / 3)
        objects_pts, extents = self._objects_among(voxels, root, fit, table, inner)
        t = lap("cluster", t)
        base = in_ws & ~keep & (h > cfg.base_height) & (h <= low) if cfg.base_height < low else None
        base, grid = self._bases_and_grid(voxels, objects_pts, base)
        if grid is None and objects_pts:
            warnings.append("objects span too large a box for the dense grid: not split, bases not regrown")
        if cfg.split and objects_pts:
            candidates = np.full(len(pts), -1, dtype=np.int32)
            for c in objects_pts:
                if len(c) >= 2 * cfg.min_cluster_size:  # room for two objects
                    candidates[c] = root[c]
            pieces = split_clusters(voxels, candidates, cfg.cluster_tolerance, crease_depth=cfg.crease_depth,
                                    max_crease_width=cfg.max_crease_width, min_piece=cfg.min_cluster_size,
                                    device=self.device, grid=grid)
            kept, kept_extents, cut = [], [], np.full(len(pts), -1, dtype=np.int32)
            for c, e in zip(objects_pts, extents):
                if candidates[c[0]] < 0 or len(np.unique(pieces[c])) == 1:
                    kept.append(c)  # not split: the filters' verdict stands
                    kept_extents.append(e)
                else:
                    cut[c] = pieces[c]
            more, more_extents = self._objects_among(voxels, cut, fit, table, inner)
            objects_pts, extents = kept + more, kept_extents + more_extents
            t = lap("split", t)
        whole = [k for k, e in enumerate(extents) if e[2] <= cfg.max_height - cfg.leaf_size]  # else cut by the band
        objects_pts, extents = [objects_pts[k] for k in whole], [extents[k] for k in whole]  # (a robot arm)
        if cfg.merge_occluded and len(objects_pts) > 1:
            objects_pts, extents = self._merge_occluded(voxels, objects_pts, extents, fit, frame)
            t = lap("merge", t)
        if not objects_pts:
            t = lap("objects", t)
            return empty(plane)
        if base is not None:
            objects_pts = grow_objects(voxels, objects_pts, base, BASE_STEPS, self.device, grid=grid)
        stats = object_pixels(frame.depth, frame.camera, voxels, objects_pts, cfg.min_depth, cfg.max_depth,
                              self.device)
        if cfg.fill_holes:
            stats = fill_object_holes(stats, frame.depth, frame.camera, cfg.min_depth, cfg.max_depth)
        cw, ch = frame.camera.color.width, frame.camera.color.height
        border = getattr(self.classifier, "border", cfg.border) if self.classifier is not None else cfg.border
        boxes = pixel_boxes(stats.image_extent, cw, ch)
        crops = grow_boxes(boxes, border, cw, ch).tolist()
        objects = []
        for k, (c, box) in enumerate(zip(objects_pts, boxes.tolist())):
            objects.append(DetectedObject(box=box, crop=crops[k],
                                          position=stats.centroids[k].tolist(), box_min=stats.box_min[k].tolist(),
                                          box_max=stats.box_max[k].tolist(), extent=extents[k].tolist(),
                                          n_points=int(stats.counts[k]), n_voxels=len(c)))
        t = lap("objects", t)
        if self.classifier is not None and frame.color is not None:
            names = self.classifier.classify(frame.color, [o.crop for o in objects], extents=[o.extent for o in objects])
            for obj, (label, score, known) in zip(objects, names):
                obj.label, obj.score, obj.known = label, float(score), bool(known)
            t = lap("classify", t)
        det = Detection(objects, plane, timing, stats.labels, warnings)
        if cfg.glue_recognised and self.classifier is not None and frame.color is not None:
            det = glue_recognised(det, frame, self.classifier, border)
            t = lap("glue", t)
        timing["total"] = (time.perf_counter() - t_start) * 1e3
        return det
