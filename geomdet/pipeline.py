"""The proposal pipeline (the paper's Algorithm 1 and the stages beyond it) and recognition of its proposals:
the composer of the stages in geomdet/proposals/, in order, with their parameters from geomdet.config."""
from __future__ import annotations

import time

import numpy as np
import warp as wp

from .camera import CameraModel
from .config import ProposalConfig
from .device_path import DeviceVoxelCloud, FrameVoxels
from .device_plane import DevicePlanes
from .device_stages import BandStage, ObjectStage, filter_records
from .frame import Frame
from .proposals.bases import base_candidates, bases_and_grid, grow_objects
from .proposals.cluster import cluster_voxels
from .proposals.filters import drop_overhung, filter_objects, table_region, within_reach
from .proposals.height_band import drop_cut_objects, height_band
from .proposals.masks import fill_object_holes
from .proposals.merge import merge_objects
from .proposals.objects import detected_objects, object_pixels
from .proposals.plane import support_plane
from .proposals.split import split_objects
from .proposals.voxels import VoxelHasher, voxelize
from .proposals.workspace import workspace_mask
from .recognition.classifier import classify_objects
from .recognition.glue import glue_recognised
from .result import Detection, Plane
from .warmup import camera_for, warmup_frame

__all__ = ["Pipeline", "ProposalConfig", "preload"]


def preload(device: str = "cpu") -> None:
    """Compile (or load from Warp's cache) and run every kernel once on a tiny synthetic frame, so that the first
    real frame is not slow."""
    from .camera import CameraModel, Intrinsics

    cam = CameraModel(Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5))
    v, u = np.mgrid[0:48, 0:64]
    depth = (1.0 + 0.002 * v).astype(np.float32)
    depth[20:28, 28:36] -= 0.08
    Pipeline(ProposalConfig.from_dict({"min_plane_points": 20, "min_cluster_size": 2}), device=device).detect(
        Frame.from_arrays(depth, None, cam))


class Pipeline:
    """Geometric proposals (and, with a classifier, recognition) for RGB-D frames.

    classifier: an object with ``classify(color, crops, extents) -> [(label, score, known)]`` (crops: colour-image
    boxes; extents: table-frame sizes in metres) and an optional ``border`` attribute (e.g.
    geomdet.recognition.Classifier); without one every object is labelled ``object``.

    On a GPU a geomdet Classifier runs there too where JAX has that GPU (geomdet.device_recognition).

    voxels: the voxel stage, a callable like geomdet.proposals.voxels.VoxelHasher (default: on a GPU
    geomdet.device_path.FrameVoxels, which keeps the frame on the device and replays its launches from a graph;
    on the CPU a VoxelHasher).

    opencv_threads: the thread count set on OpenCV (process-wide) at construction, None to leave it. The
    pipeline's OpenCV calls work on grids of a few thousand cells, where a thread pool costs more than it gives:
    one thread saves ~0.2 ms a frame on a 2-core CPU.
    """

    def __init__(self, config: ProposalConfig | None = None, device: str = "cpu", classifier=None,
                 opencv_threads: int | None = 1, voxels=None):
        wp.init()
        if opencv_threads is not None:
            import cv2

            cv2.setNumThreads(int(opencv_threads))
        self.config = config or ProposalConfig()
        self.device = str(wp.get_device(device))
        if classifier is not None and wp.get_device(self.device).is_cuda:  # crops and CNN on the same GPU
            from .device_recognition import on_gpu

            classifier = on_gpu(classifier, wp.get_device(self.device).ordinal)
        self.classifier = classifier
        if voxels is None:
            voxels = FrameVoxels(self.device) if wp.get_device(self.device).is_cuda else VoxelHasher(self.device)
        self._hasher = voxels
        self._cluster_device_ms: float | None = None
        self._band = BandStage(self.device)  # used where the voxel stage keeps the voxels on the device
        self._planes = DevicePlanes(self.device)  # likewise
        self._objects = ObjectStage(self.device)

    @property
    def voxel_device_ms(self) -> float | None:
        """Device time (ms) of the last frame's voxel stage where the stage measures it (FrameVoxels on a GPU)."""
        return getattr(self._hasher, "device_ms", None)

    @property
    def device_ms(self) -> dict[str, float | None]:
        """Device time (ms, CUDA events) of the last frame's device-resident stages: the voxels, the planes'
        RANSAC and refinement (geomdet.device_plane) and the band / clusters / records (geomdet.device_stages);
        None where not measured (the CPU, a frame that ended early)."""
        return {"voxels": self.voxel_device_ms, "plane": self._planes.device_ms, "cluster": self._cluster_device_ms}

    def warmup(self, image_shape: tuple[int, int] = (480, 640), camera: CameraModel | None = None) -> None:
        """Pay every first-time cost before the first real frame: the kernels loaded, a classifier on the GPU
        compiled for its batch shapes, then one full detect (this pipeline's stages, graph capture and
        classifier) on a synthetic tabletop frame (geomdet.warmup) of ``camera``'s sizes, or without one of a
        registered camera of ``image_shape`` (rows, columns; pixels). On a GPU these take seconds that no
        frame should wait."""
        camera = camera if camera is not None else camera_for(image_shape)
        preload(self.device)
        if hasattr(self.classifier, "warmup"):
            self.classifier.warmup((camera.color.height, camera.color.width))
        self.detect(warmup_frame(camera))

    def detect(self, frame: Frame) -> Detection:
        """Find the objects standing on the supporting plane of one frame."""
        work = getattr(self._hasher, "work", None)
        if work is None:
            return self._detect(frame)
        v = self.config.voxels  # a device-resident voxel stage captures its graph before the frame's work
        self._hasher.prepare(frame.depth.shape, frame.camera.depth, v.leaf_size, v.min_depth, v.max_depth,
                             v.pixel_stride)
        with work.shared():
            return self._detect(frame)

    def _detect(self, frame: Frame) -> Detection:
        """The stages of `detect`, in order."""
        cfg, device, timer = self.config, self.device, StageTimer()
        if frame.color is not None and hasattr(self.classifier, "prefetch"):  # the upload overlaps the proposals
            self.classifier.prefetch(frame.color)
        self._cluster_device_ms = self._planes.device_ms = None
        leaf, floor, top = cfg.voxels.leaf_size, cfg.cut_height, cfg.band.max_height

        voxels = voxelize(self._hasher, frame.depth, frame.camera.depth, cfg.voxels)
        timer.lap("voxels")
        if len(voxels) < 3:
            return timer.empty(frame, None, "no valid depth in range")
        points = voxels.centroids
        in_ws = workspace_mask(points, cfg.workspace)
        fitter = (self._planes.fitter(points, voxels.wp_centroids, cfg.plane)  # on the voxels the device holds
                  if isinstance(voxels, DeviceVoxelCloud) else None)
        support = support_plane(points, voxels.counts, in_ws, floor, top, leaf, cfg.plane, cfg.support, device, fitter)
        timer.lap("plane")
        if support is None:
            return timer.empty(frame, None, "no supporting plane found")
        fit = support.fit
        plane = Plane(tuple(float(x) for x in fit.normal), float(fit.d), int(fit.inliers.sum()))
        if not support.qualified:
            return timer.empty(frame, plane, "nothing stands on the plane")
        region = table_region(support.footprint, cfg.filters) if cfg.filters.enabled else None
        if isinstance(voxels, DeviceVoxelCloud):  # band, reach, components, records and bases on the device
            band = self._band(voxels, in_ws, fit, region, floor, top, cfg.bases, cfg.cluster)
            heights, root, base, self._cluster_device_ms = band.heights, band.root, band.base, band.device_ms
            objects, extents = filter_records(band, fit, region, cfg.filters, top, leaf)
        else:
            heights = fit.height(points)
            keep = height_band(heights, in_ws, fit.inliers, floor, top)
            if region is not None:
                keep = within_reach(points, keep, region)
            root = cluster_voxels(voxels, keep, cfg.cluster.tolerance, device, cfg.cluster.max_dense_cells)
            objects, extents = filter_objects(points, root, fit, region, cfg.cluster, cfg.filters, top, leaf)
            base = base_candidates(heights, in_ws, keep, floor, cfg.bases)
        timer.lap("cluster")
        base, grid = bases_and_grid(voxels, objects, base, cfg.bases, cfg.cluster.max_dense_cells, device)
        if grid is None and objects:
            timer.warnings.append("objects span too large a box for the dense grid: not split, bases not regrown")
        if cfg.split.enabled and objects:
            objects, extents, pieces = split_objects(voxels, objects, extents, root, grid, cfg.cluster.tolerance,
                                                     cfg.split, cfg.cluster.max_dense_cells, device,
                                                     frame.depth, cfg.voxels.pixel_stride, frame.camera.depth,
                                                     frame.color, frame.camera)
            more, more_extents = filter_objects(points, pieces, fit, region, cfg.cluster, cfg.filters, top, leaf)
            objects, extents = objects + more, extents + more_extents
            timer.lap("split")
        if cfg.band.drop_cut:
            objects, extents = drop_cut_objects(objects, extents, top, leaf)
        if cfg.merge.enabled and len(objects) > 1:
            objects, extents = merge_objects(voxels, objects, extents, fit, frame.depth, frame.camera.depth,
                                             cfg.voxels.pixel_stride, cfg.cluster.tolerance, floor, cfg.merge)
            timer.lap("merge")
        if region is not None and cfg.filters.max_overhang > 0 and objects:
            objects, extents = drop_overhung(points, heights, in_ws & ~fit.inliers & (heights > floor), objects,
                                             extents, fit, leaf, cfg.filters)
        if not objects:
            timer.lap("objects")
            return timer.empty(frame, plane)
        if base is not None:
            objects = grow_objects(voxels, objects, base, cfg.bases.steps, device, grid)
        if isinstance(voxels, DeviceVoxelCloud):  # the depth image is already on the device; holes found there
            stats = self._objects(voxels, frame.camera, objects, cfg.voxels.min_depth, cfg.voxels.max_depth,
                                  cfg.masks, frame.depth)
        else:
            stats = object_pixels(frame.depth, frame.camera, voxels, objects, cfg.voxels.min_depth,
                                  cfg.voxels.max_depth, device)
            if cfg.masks.fill_holes:
                stats = fill_object_holes(stats, frame.depth, frame.camera, cfg.voxels.min_depth,
                                          cfg.voxels.max_depth, max_hole_fraction=cfg.masks.max_hole_fraction,
                                          max_behind=cfg.masks.max_behind)
        border = cfg.crops.border if self.classifier is None else getattr(self.classifier, "border", cfg.crops.border)
        found = detected_objects(stats, extents, [len(c) for c in objects], frame.camera, border)
        timer.lap("objects")
        if self.classifier is not None and frame.color is not None:
            classify_objects(self.classifier, frame.color, found)
            timer.lap("classify")
        labels = stats.labels
        if cfg.glue.enabled and self.classifier is not None and frame.color is not None:
            glued = glue_recognised(Detection(found, plane, timer.timing, labels, timer.warnings), frame,
                                    self.classifier, border, cfg.glue.max_gap, cfg.glue.max_fragment,
                                    cfg.glue.confident, cfg.glue.inside)
            found, labels = glued.objects, glued.labels
            timer.lap("glue")
        return timer.result(found, plane, labels)


class StageTimer:
    """Per-stage wall times (ms) of one frame and its warnings, and the Detection they go into."""

    def __init__(self):
        self.start = self.last = time.perf_counter()
        self.timing: dict[str, float] = {}
        self.warnings: list[str] = []

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timing[stage] = (now - self.last) * 1e3
        self.last = now

    def result(self, objects: list, plane: Plane | None, labels: np.ndarray) -> Detection:
        self.timing["total"] = (time.perf_counter() - self.start) * 1e3
        return Detection(objects, plane, self.timing, labels, self.warnings)

    def empty(self, frame: Frame, plane: Plane | None, warning: str | None = None) -> Detection:
        """No objects (with a warning saying why, if given)."""
        if warning is not None:
            self.warnings.append(warning)
        return self.result([], plane, np.zeros(frame.depth.shape, np.uint16))
