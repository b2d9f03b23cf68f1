"""Batched proposals: the paper's Algorithm 1 for many frames at once (kernels in geomdet.kernels.batch).

For throughput (recorded datasets, several cameras, the GPU): each step is one launch for the whole batch; the
host waits on the device for two counts (voxels, objects) and then copies the results back. It runs the
paper's stages only: voxel downsample of the points in the pass-through box, the dominant RANSAC plane refined
by least squares, its inliers and whatever is outside the height band dropped, Euclidean clusters of min..max
voxels, each with its centroid, 3D box and the image box of that 3D box projected into the colour image (paper
eq. 1). It is not `ProposalConfig.paper()` run through `Pipeline`, which measures objects from their pixels.
None of `Pipeline`'s rules beyond the paper (the support among several planes, table-fragment and wall
filters, crease split, occlusion merge, regrown bases, per-pixel measurements): where the table is the dominant
plane it proposes what the paper's pipeline does; where the floor or a wall holds more points, that is taken
for the table.
"""
from __future__ import annotations

import time

import numpy as np
import warp as wp

from .camera import CameraModel
from .config import ProposalConfig
from .frame import Frame
from .kernels import batch as kb
from .kernels.ransac import PLANES_PER_THREAD
from .proposals.cluster import cell_reach, half_neighbourhood
from .proposals.objects import grow_boxes, pixel_boxes
from .proposals.voxels import VoxelTable
from .result import BatchDetection, Plane, ProposedObject
from .warp_arrays import to_warp

LANES = 64  # threads per frame for the per-frame sums; the same on every device, so that sums agree exactly
MAX_FRAMES = 1 << 15  # frames per batch (the key's frame field)
MAX_CELL = (1 << 15) - 1  # largest |grid coordinate| a key holds
MAX_SLOTS = 1 << 24  # hash table capacity the first-probe hash spreads over
UPLOAD_CHUNK = 16  # frames per host -> device copy when a batch comes from host frames on a GPU


class BatchProposals:
    """The paper's proposals for batches of frames of one camera; buffers are reused across calls.

    config: the sub-configs of the paper's stages apply (voxels, workspace, plane, band, cluster, crops; of
    support only min_plane_points and min_plane_density, which accept the dominant plane); the others are
    `Pipeline`'s. Results are `BatchDetection`s of `ProposedObject`s, measured from voxels (geomdet.result).
    """

    def __init__(self, config: ProposalConfig | None = None, device: str = "cpu"):
        wp.init()
        self.config = config or ProposalConfig()
        self.device = str(wp.get_device(device))
        self._cuda = wp.get_device(self.device).is_cuda
        self._staging = None  # pinned host buffer the frames of a CUDA batch are stacked into
        self._run = 16 if self._cuda else 1 << 30  # pixels per thread along a row
        self._table = VoxelTable(self.device, 1 << 15, smallest=1 << 15, largest=MAX_SLOTS)

    def __call__(self, frames: list[Frame]) -> list[BatchDetection]:
        """Proposals for each frame (all of one camera and size), in order."""
        if not frames:
            return []
        camera = frames[0].camera
        for k, f in enumerate(frames):
            if f.camera is not camera and f.camera != camera:
                raise ValueError(f"frame {k} has another camera than frame 0: a batch is of one camera")
        depths = [f.depth for f in frames]
        if not self._cuda:
            return self.propose_depth(np.stack(depths), camera)
        for k, d in enumerate(depths):
            if d.shape != depths[0].shape or not np.issubdtype(d.dtype, np.floating):
                raise ValueError(f"frame {k}: depth must be float metres of frame 0's size {depths[0].shape}, got "
                                 f"{d.dtype} {d.shape}")
        shape = (len(depths),) + depths[0].shape
        if self._staging is None or self._staging.shape != shape:
            self._staging = wp.empty(shape, dtype=float, device="cpu", pinned=True)  # page-locked: async copies
            self._frames = wp.empty(shape, dtype=float, device=self.device)
            self._copies = wp.Stream(self.device)
        return self._propose(self._checked(self._frames, camera), camera, depths)

    def propose_depth(self, depth, camera: CameraModel) -> list[BatchDetection]:
        """Proposals for a (B, H, W) stack of depth images in metres (numpy, or a Warp array: no copy when it
        is on the batch's device), 0 = invalid."""
        d = self._depth_stack(depth, camera)
        b = d.shape[0]
        if b > 1 and not self._cuda:  # one thread: a frame at a time keeps the hash table in cache
            return [det for k in range(b) for det in self.propose_depth(d[k:k + 1], camera)]
        return self._propose(d, camera)

    def _propose(self, d: wp.array, camera: CameraModel, host: list | None = None) -> list[BatchDetection]:
        """Proposals for the depth stack d on the device; with `host` (the frames' depth images) d is filled from
        them chunk by chunk, each chunk's upload overlapping the hashing of the one before."""
        t_start = time.perf_counter()
        b = d.shape[0]
        voxels = self._voxels(self._hash(d, camera, host), b)
        planes, inliers = self._planes(voxels, b)
        objects = self._objects(voxels, planes, b)
        sizes = voxels["end"].numpy() - voxels["start"].numpy()
        planes = np.where(voxels["accepted"].numpy()[:, None] != 0, planes.numpy(), 0.0)
        return self._detections(objects, planes, inliers.numpy(), sizes, camera,
                                (time.perf_counter() - t_start) * 1e3 / b)

    def downsample(self, depth, camera: CameraModel) -> list[dict]:
        """The voxel stage alone: per frame of a (B, H, W) depth stack (metres), its voxels in (x, y, z) cell
        order: ``centroids`` (N, 3) metres, ``counts`` (N,) pixels, ``grid`` (N, 3) cells."""
        d = self._depth_stack(depth, camera)
        v = self._voxels(self._hash(d, camera), d.shape[0])
        if v["n"] == 0:
            return [{"centroids": np.zeros((0, 3), np.float32), "counts": np.zeros(0, np.int32),
                     "grid": np.zeros((0, 3), np.int32)} for _ in range(d.shape[0])]
        c, g = v["centroids"].numpy(), v["grid"].numpy()
        counts = self._table.counts.numpy()[v["slot"].numpy()]
        return [{"centroids": c[a:e], "counts": counts[a:e], "grid": g[a:e]}
                for a, e in zip(v["start"].numpy().tolist(), v["end"].numpy().tolist())]

    def _depth_stack(self, depth, camera: CameraModel) -> wp.array:
        """The depth stack on the device, checked against the camera and the key's limits."""
        if not isinstance(depth, wp.array) and not np.issubdtype(np.asarray(depth).dtype, np.floating):
            raise ValueError(f"depth must be float metres, got {np.asarray(depth).dtype}: scale raw sensor units by "
                             "the camera's depth_scale (or pass Frames)")
        d = depth if isinstance(depth, wp.array) else to_warp(np.ascontiguousarray(depth, dtype=np.float32), float,
                                                              self.device)
        if d.ndim != 3 or d.dtype != wp.float32:
            raise ValueError(f"depth must be a (B, H, W) float32 stack, got {d.ndim} dimensions of {d.dtype}")
        if str(d.device) != self.device:
            d = wp.clone(d, device=self.device)
        return self._checked(d, camera)

    def _checked(self, d: wp.array, camera: CameraModel) -> wp.array:
        """d, checked against the camera and the key's limits."""
        cfg = self.config
        b, h, w = d.shape
        if (h, w) != camera.depth.shape:
            raise ValueError(f"depth images are {w}x{h} but the camera says {camera.depth.width}x"
                             f"{camera.depth.height}")
        if not 1 <= b <= MAX_FRAMES:
            raise ValueError(f"a batch holds 1 to {MAX_FRAMES} frames, got {b}")
        i = camera.depth
        reach = cfg.voxels.max_depth / cfg.voxels.leaf_size * (1.0 + max(w, h) / min(i.fx, i.fy))
        if reach >= MAX_CELL:
            raise ValueError(f"max_depth / leaf_size spans {reach:.0f} cells; batch keys hold {MAX_CELL}")
        return d

    def _hash(self, d: wp.array, camera: CameraModel, host: list | None = None) -> int:
        """Fill the hash table with the batch's voxels; their number. With `host` depth images, the first pass
        uploads them into d in chunks of UPLOAD_CHUNK frames on a copy stream, hashing each chunk once it is
        there while the host stacks the next (a pass after the table grew hashes d whole)."""
        cfg, dev, i = self.config, self.device, camera.depth
        b, h, w = d.shape
        lo, hi = (np.asarray(cfg.workspace.box, dtype=np.float32) if cfg.workspace.box is not None
                  else np.float32([[-1e30] * 3, [1e30] * 3]))
        table = self._table
        table.reserve(2 * b * 8192)
        run = min(self._run, w)

        def launch(frames: wp.array, first: int) -> None:
            wp.launch(kb.hash_frames, dim=frames.shape[0] * h * -(-w // run),
                      inputs=[frames, 1.0 / i.fx, 1.0 / i.fy, i.cx, i.cy, 1.0 / cfg.voxels.leaf_size,
                              cfg.voxels.min_depth, cfg.voxels.max_depth, cfg.voxels.pixel_stride, run,
                              wp.vec3(*lo), wp.vec3(*hi), first],
                      outputs=[table.keys, table.sums, table.counts, table.n_keys], device=dev)

        pending = [host]

        def insert() -> None:
            frames = pending.pop() if pending else None
            if frames is None:
                launch(d, 0)
                return
            staging, compute = self._staging.numpy(), wp.get_stream(dev)
            for k0 in range(0, b, UPLOAD_CHUNK):
                k1 = min(k0 + UPLOAD_CHUNK, b)
                np.stack(frames[k0:k1], out=staging[k0:k1])
                with wp.ScopedStream(self._copies):
                    wp.copy(d[k0:k1], self._staging[k0:k1])
                compute.wait_event(self._copies.record_event())
                launch(d[k0:k1], k0)

        return table.fill(insert)

    def _voxels(self, n: int, b: int) -> dict:
        """The batch's voxels sorted by key (so by frame): centroids, cells, frames, slots, per-frame ranges."""
        dev, table = self.device, self._table
        slots, keys, order = table.by_key(n)
        v = {"n": n, "centroids": wp.empty(n, dtype=wp.vec3, device=dev),
             "grid": wp.empty(n, dtype=wp.vec3i, device=dev), "frame": wp.empty(n, dtype=wp.int32, device=dev),
             "slot": wp.empty(n, dtype=wp.int32, device=dev),
             "start": wp.zeros(b, dtype=wp.int32, device=dev), "end": wp.zeros(b, dtype=wp.int32, device=dev)}
        table.slot_voxel.fill_(-1)
        if n:
            wp.launch(kb.finish_frame_voxels, dim=n, inputs=[order, slots, keys, table.sums, table.counts, n],
                      outputs=[table.slot_voxel, v["centroids"], v["grid"], v["frame"], v["slot"], v["start"],
                               v["end"]], device=dev)
        return v

    def _planes(self, v: dict, b: int) -> tuple[wp.array, wp.array]:
        """Each frame's dominant plane (zero where none) and its inlier count."""
        cfg, dev = self.config, self.device
        s, nh = cfg.plane.num_scored, cfg.plane.num_hypotheses
        seed, threshold = cfg.plane.seed, cfg.plane.distance_threshold
        padded = -(-nh // PLANES_PER_THREAD) * PLANES_PER_THREAD
        samples = wp.empty((b, s), dtype=wp.vec3, device=dev)
        count = wp.empty(b, dtype=wp.int32, device=dev)
        hypotheses = wp.zeros((b, padded), dtype=wp.vec4, device=dev)
        scores = wp.empty((b, padded), dtype=wp.int32, device=dev)
        best = wp.empty(b, dtype=wp.vec4, device=dev)
        moments = wp.zeros((b, int(kb.NUM_MOMENTS)), dtype=wp.int64, device=dev)
        planes = wp.empty(b, dtype=wp.vec4, device=dev)
        inliers = wp.zeros(b, dtype=wp.int32, device=dev)
        c, start, end = v["centroids"], v["start"], v["end"]
        wp.launch(kb.sample_frames, dim=(b, s), inputs=[c, start, end, seed], outputs=[samples, count], device=dev)
        wp.launch(kb.frame_hypotheses, dim=(b, nh), inputs=[samples, count, seed, threshold],
                  outputs=[hypotheses], device=dev)
        wp.launch(kb.score_frame_planes, dim=(b, padded // PLANES_PER_THREAD),
                  inputs=[hypotheses, samples, count, threshold], outputs=[scores], device=dev)
        wp.launch(kb.best_planes, dim=b, inputs=[hypotheses, scores, nh], outputs=[best], device=dev)
        wp.launch(kb.inlier_moments, dim=(b, LANES), inputs=[c, start, end, best, threshold, LANES],
                  outputs=[moments], device=dev)
        wp.launch(kb.refine_planes, dim=b, inputs=[c, start, best, moments], outputs=[planes], device=dev)
        v["keep"] = wp.zeros(max(v["n"], 1), dtype=wp.int32, device=dev)
        v["parent"] = wp.empty(max(v["n"], 1), dtype=wp.int32, device=dev)
        lo = wp.full(b, wp.vec2(1e30, 1e30), dtype=wp.vec2, device=dev)
        hi = wp.full(b, wp.vec2(-1e30, -1e30), dtype=wp.vec2, device=dev)
        wp.launch(kb.above_planes, dim=(b, LANES),
                  inputs=[c, start, end, planes, threshold, cfg.cut_height, cfg.band.max_height, LANES],
                  outputs=[v["keep"], v["parent"], inliers, lo, hi], device=dev)
        v["accepted"] = wp.empty(b, dtype=wp.int32, device=dev)
        wp.launch(kb.accept_planes, dim=b, inputs=[inliers, lo, hi, cfg.support.min_plane_points,
                                                   cfg.support.min_plane_density, cfg.voxels.leaf_size],
                  outputs=[v["accepted"]], device=dev)
        return planes, inliers

    def _objects(self, v: dict, planes: wp.array, b: int) -> dict:
        """Clusters of kept voxels within the tolerance, of min..max voxels: per object its frame, sizes,
        centroid, camera-frame box and table-frame spans (numpy)."""
        cfg, dev, n = self.config, self.device, v["n"]
        if n == 0:
            return {"frame": np.zeros(0, np.int32)}  # every frame empty
        offsets = to_warp(half_neighbourhood(cell_reach(cfg.cluster.tolerance, cfg.voxels.leaf_size)), wp.vec3i, dev)
        wp.launch(kb.link_frame_voxels, dim=n,
                  inputs=[v["grid"], v["frame"], v["centroids"], v["keep"], self._table.keys, self._table.slot_voxel,
                          offsets, cfg.cluster.tolerance], outputs=[v["parent"]], device=dev)
        root = wp.empty(n, dtype=wp.int32, device=dev)
        size = wp.zeros(n, dtype=wp.int32, device=dev)
        pixels = wp.zeros(n, dtype=wp.int32, device=dev)
        point_sum = wp.zeros((n, 3), dtype=wp.int64, device=dev)
        boxes = [wp.full(n, wp.vec3(1e30, 1e30, 1e30), dtype=wp.vec3, device=dev),
                 wp.full(n, wp.vec3(-1e30, -1e30, -1e30), dtype=wp.vec3, device=dev),
                 wp.full(n, wp.vec3(1e30, 1e30, 1e30), dtype=wp.vec3, device=dev),
                 wp.full(n, wp.vec3(-1e30, -1e30, -1e30), dtype=wp.vec3, device=dev)]
        wp.launch(kb.cluster_stats, dim=n,
                  inputs=[v["keep"], v["parent"], v["frame"], v["slot"], v["centroids"], self._table.sums,
                          self._table.counts, planes], outputs=[root, size, pixels, point_sum, *boxes], device=dev)
        marks = wp.empty(n, dtype=wp.int32, device=dev)
        index = wp.empty(n, dtype=wp.int32, device=dev)
        wp.launch(kb.mark_objects, dim=n, inputs=[root, size, v["frame"], v["accepted"], cfg.cluster.min_voxels,
                                                  cfg.cluster.max_voxels],
                  outputs=[marks], device=dev)
        wp.utils.array_scan(marks, index, inclusive=False)
        last = np.concatenate([index[n - 1:].numpy(), marks[n - 1:].numpy()])
        k = int(last.sum())
        out = {"frame": wp.empty(k, dtype=wp.int32, device=dev), "root": wp.empty(k, dtype=wp.int32, device=dev),
               "size": wp.empty(k, dtype=wp.int32, device=dev), "pixels": wp.empty(k, dtype=wp.int32, device=dev),
               "centroid": wp.empty(k, dtype=wp.vec3, device=dev), "lo": wp.empty(k, dtype=wp.vec3, device=dev),
               "hi": wp.empty(k, dtype=wp.vec3, device=dev), "table": wp.empty(k, dtype=wp.vec3, device=dev)}
        if k:
            wp.launch(kb.gather_objects, dim=n, inputs=[marks, index, v["frame"], size, pixels, point_sum, *boxes],
                      outputs=list(out.values()), device=dev)
        return {name: a.numpy() for name, a in out.items()}

    def _detections(self, o: dict, planes: np.ndarray, inliers: np.ndarray, voxels: np.ndarray, camera: CameraModel,
                    ms_per_frame: float) -> list[BatchDetection]:
        """Per frame: its objects (largest first), plane and warnings; timing is the batch's time per frame."""
        cfg = self.config
        cw, ch = camera.color.width, camera.color.height
        per_frame = [[] for _ in range(len(planes))]
        if len(o["frame"]):
            order = np.lexsort((o["root"], -o["size"], o["frame"]))
            o = {name: a[order] for name, a in o.items()}
            boxes = pixel_boxes(project_boxes(o["lo"], o["hi"], camera), cw, ch)
            spans = o["table"].astype(np.float64)
            extents = np.stack([spans[:, :2].max(axis=1), spans[:, :2].min(axis=1), np.maximum(spans[:, 2], 0.0)], 1)
            columns = zip(o["frame"].tolist(), boxes.tolist(), grow_boxes(boxes, cfg.crops.border, cw, ch).tolist(),
                          o["centroid"].astype(np.float64).tolist(), o["lo"].astype(np.float64).tolist(),
                          o["hi"].astype(np.float64).tolist(), extents.tolist(), o["pixels"].tolist(),
                          o["size"].tolist())
            for f, box, crop, position, lo, hi, extent, n_points, n_voxels in columns:
                per_frame[f].append(ProposedObject(box=box, crop=crop, position=position, box_min=lo, box_max=hi,
                                                    extent=extent, n_points=n_points, n_voxels=n_voxels))
        out = []
        for objects, q, n_inliers, n_voxels in zip(per_frame, planes.tolist(), inliers.tolist(), voxels.tolist()):
            plane = Plane(tuple(q[:3]), q[3], n_inliers) if any(q[:3]) else None
            warnings = (["no valid depth in range"] if n_voxels < 3 else ["no supporting plane found"] if plane is None
                        else [] if objects else ["nothing stands on the plane"])
            out.append(BatchDetection(objects, plane, {"total": ms_per_frame}, warnings))
        return out


def project_boxes(lo: np.ndarray, hi: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(K, 4) [u_min, v_min, u_max, v_max] colour-image extents (pixels) of K axis-aligned 3D boxes (metres,
    depth frame): their 8 corners through depth->colour and the colour intrinsics (paper eq. 1); NaN where a
    corner lies behind the colour camera."""
    corners = np.stack([np.where(np.array(bits, bool), hi, lo) for bits in np.ndindex(2, 2, 2)], axis=1)
    q = camera.depth_to_color_points(corners.reshape(-1, 3))
    front = np.all((q[:, 2] > 0).reshape(-1, 8), axis=1)
    q[q[:, 2] <= 0, 2] = 1.0
    uv = camera.color.project(q).reshape(-1, 8, 2)
    out = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    out[~front] = np.nan
    return out
