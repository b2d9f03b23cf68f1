"""The support plane stage on the device buffers of the single-frame path: each plane's RANSAC hypotheses scored
and its winner refined to convergence on the device (kernels geomdet.kernels.ransac and .plane_fit: inlier
tests, float64 sums and a float64 eigensolve per step, in one launch), the host waiting once per plane for the
inliers (`DevicePlanes.fitter`, a plane fitter for geomdet.proposals.plane.support_plane); the support rule's
patches, footprints and choice are that module's own host functions on those inliers.

The same planes and inliers as `geomdet.proposals.plane.support_plane`, to the bit: the same random sample and
hypotheses, the same float32 inlier test and stopping rule on the device, and the final plane computed on the
host from the converged inliers by the host's own least squares (one pass over the inliers, and one inlier test
confirming the fixed point; the host goes on refining in the rare case where it does not hold).
"""
from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable

import numpy as np
import warp as wp

from .config import PlaneConfig
from .kernels import plane_fit as kp
from .kernels import ransac as kr
from .proposals.plane import PlaneFit, PlaneFitter, best_hypothesis, fit_plane_lstsq, refine_plane, toward_camera
from .rows import select, take
from .warp_arrays import to_warp

RESULT_SIZE = 12  # refine_plane's result: normal, offset, found, inlier count, refinements, converged, hypothesis
CPU_TILES = threading.Lock()
"""Held by a tiled launch on Warp's CPU device: there a tile kernel's "shared memory" hangs off one process-wide
pointer (warp/native/tile.h: not thread-local), so two threads' tiled launches at once corrupt each other
(a segfault in about 1 of 4 runs of two pipelines in threads). A GPU gives each block its own."""


class DevicePlanes:
    """RANSAC plus least-squares refinement of planes among points that stay on `device`, with buffers reused
    across frames (grown to a power of two of the point count). `device_ms` adds up the device time of the
    fits' launches (CUDA events; None on the CPU) since the last `reset_timing`. After each `fit`, `refinements`
    holds the number of least-squares steps the device ran and `host_refined` whether the host had to refine
    (the device stopped for too few inliers, or the host's test moved a point on the threshold)."""

    def __init__(self, device: str):
        self.device = device
        self._cuda = wp.get_device(device).is_cuda
        self._capacity = 0
        self.refinements = 0
        self.host_refined = False
        self.device_ms: float | None = None
        self.frame_host_refined = 0
        self._hypotheses: dict[int, tuple[wp.array, wp.array]] = {}

    def _reserve(self, n: int) -> None:
        if n <= self._capacity:
            return
        cap = 1 << int(np.ceil(np.log2(max(n, 2))))
        self._capacity = cap
        self._active = wp.empty(cap, dtype=wp.int32, device=self.device)
        self._inliers = wp.empty(cap, dtype=wp.int32, device=self.device)
        self._previous = wp.empty(cap, dtype=wp.int32, device=self.device)
        self._staging = wp.empty(cap, dtype=wp.int32, device="cpu", pinned=self._cuda)
        self._result = wp.empty(RESULT_SIZE, dtype=wp.float64, device=self.device)

    def fit(self, points: np.ndarray, wp_points: wp.array, active: np.ndarray, cfg: PlaneConfig,
            seed: int) -> PlaneFit | None:
        """The dominant plane among the `active` (N,) rows of (N, 3) float32 points (metres; `wp_points` the same
        points on the device), as geomdet.proposals.plane.segment_plane finds it among those rows: the inlier
        mask over all N points (only active ones set); None when no plane can be formed."""
        n = len(points)
        idx = np.flatnonzero(active)
        if len(idx) < 3:
            return None
        self._reserve(n)
        pts = take(points, idx) if len(idx) < n else points
        rng = np.random.default_rng(seed)
        sample = take(pts, rng.integers(0, len(pts), size=cfg.num_scored)) if len(pts) > cfg.num_scored else pts
        sample = np.ascontiguousarray(sample, dtype=np.float32)
        dev = self.device
        start = end = None
        if self._cuda:
            start, end = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)
            wp.get_stream(dev).record_event(start)
        wp_sample = to_warp(sample, wp.vec3, dev)
        blocks = -(-cfg.num_hypotheses // kr.PLANES_PER_THREAD)
        planes, scores = self._hypothesis_buffers(int(cfg.num_hypotheses))
        wp.launch(kr.score_planes, dim=blocks, inputs=[wp_sample, int(seed), int(cfg.num_hypotheses),
                                                       float(cfg.distance_threshold)], outputs=[planes, scores],
                  device=dev)
        num = int(cfg.num_hypotheses)
        if cfg.num_refined > 1:  # distinct hypotheses counted on every active point (host), the best refined
            planes, scores, num = self._best_of_distinct(pts, sample, planes, scores, cfg)
            if planes is None:
                return None
        np.copyto(self._staging.numpy()[:n], active, casting="unsafe")
        wp.copy(self._active, self._staging, count=n)
        ref = wp.vec3d(*(float(x) for x in sample.astype(np.float64).mean(axis=0)))
        with contextlib.nullcontext() if self._cuda else CPU_TILES:
            wp.launch_tiled(kp.refine_plane, dim=[1], block_dim=kp.BLOCK if self._cuda else 1,
                            inputs=[wp_points, self._active[:n], planes, scores, num, float(cfg.distance_threshold),
                                    int(cfg.refine_iterations) - 1, ref, self._inliers[:n], self._previous[:n],
                                    self._result],
                            device=dev)
        if end is not None:
            wp.get_stream(dev).record_event(end)
        result = self._result.numpy()  # the plane's one wait
        if end is not None:
            self.device_ms = (self.device_ms or 0.0) + wp.get_event_elapsed_time(start, end)
        if result[4] == 0:
            return None
        fitted = self._previous[:n].numpy().astype(bool)  # what the last step fitted (its inliers, when converged)
        self.refinements = int(result[6])
        normal, d, inliers = self._host_plane(pts, idx, fitted, result, cfg)
        self.frame_host_refined += int(self.host_refined)
        normal, d = toward_camera(normal, d)
        return PlaneFit(normal=normal, d=d, inliers=inliers)

    def fitter(self, points: np.ndarray, wp_points: wp.array,
               cfg: PlaneConfig) -> Callable[[np.ndarray], PlaneFitter]:
        """The `PlaneFitter` maker for geomdet.proposals.plane.support_plane on one frame's (N, 3) voxel centroids
        `points` (metres), whose device copy is `wp_points`: `fit` on them, or on the workspace rows it is given
        (uploaded once). Starts the frame's `reset_timing`."""
        self.reset_timing()

        def make(pts: np.ndarray) -> PlaneFitter:
            wp_pts = wp_points if pts is points else to_warp(np.ascontiguousarray(pts, dtype=np.float32), wp.vec3,
                                                             self.device)
            return lambda active, seed: self.fit(pts, wp_pts, active, cfg, seed)
        return make

    def _hypothesis_buffers(self, count: int) -> tuple[wp.array, wp.array]:
        """Planes and scores of `count` hypotheses padded to whole threads, kept for the next fit: the planes
        zeroed once (the padding is never written, so it stays degenerate)."""
        if count not in self._hypotheses:
            size = -(-count // kr.PLANES_PER_THREAD) * kr.PLANES_PER_THREAD
            self._hypotheses[count] = (wp.zeros(size, dtype=wp.vec4, device=self.device),
                                       wp.empty(size, dtype=wp.int32, device=self.device))
        return self._hypotheses[count]

    def reset_timing(self) -> None:
        """Start a new frame's `device_ms` and `frame_host_refined` (the fits the host refined further)."""
        self.device_ms = None
        self.frame_host_refined = 0

    def _host_plane(self, pts: np.ndarray, idx: np.ndarray, fitted: np.ndarray, result: np.ndarray,
                    cfg: PlaneConfig) -> tuple[np.ndarray, float, np.ndarray]:
        """The host's plane from the device's steps: the least squares of the inliers the device's last step
        fitted (fit_plane_lstsq on the same rows: the host path's normal to the bit) and its inlier test over
        the active rows `pts`, which, when the device converged, must confirm the fixed point (else, a point on
        the threshold in float32, and where the device stopped for too few inliers, refine_plane on the host
        goes on from there). Returns the normal, offset and inliers over all rows."""
        n, thr = len(fitted), cfg.distance_threshold
        runs, left = int(result[6]), int(cfg.refine_iterations) - 1 - int(result[6])
        self.host_refined = True
        if runs == 0 or (result[7] == 0 and left > 0):  # no step, or stopped for too few inliers
            normal, d, sub = refine_plane(pts, result[8:11].copy(), float(result[11]), thr,
                                          int(cfg.refine_iterations) - 1)
        else:
            sub = fitted[idx] if len(idx) < n else fitted
            normal, d = fit_plane_lstsq(select(pts, sub))
            new = np.abs(pts @ normal.astype(np.float32) + np.float32(d)) <= thr
            if result[7] == 0 or np.array_equal(new, sub):  # the iteration cap (host: the last test's inliers)
                self.host_refined, sub = False, new
            else:
                normal, d, sub = refine_plane(pts, normal, d, thr, left, inliers=new)
        if len(idx) == n:
            return normal, d, sub
        full = np.zeros(n, dtype=bool)
        full[np.compress(sub, idx)] = True
        return normal, d, full

    def _best_of_distinct(self, pts: np.ndarray, sample: np.ndarray, planes: wp.array, scores: wp.array,
                          cfg: PlaneConfig):
        """segment_plane's choice among its num_refined distinct best hypotheses (counted on every point, on
        the host), as a one-hypothesis table for refine_plane; (None, None, 0) when there is none."""
        s = scores.numpy()[:cfg.num_hypotheses]
        q = planes.numpy()[:cfg.num_hypotheses].astype(np.float64)
        best = best_hypothesis(pts, sample, q, s, cfg.distance_threshold, cfg.num_refined)
        if best is None:
            return None, None, 0
        one = wp.array(q[best:best + 1].astype(np.float32), dtype=wp.vec4, device=self.device)
        return one, wp.array(np.array([max(int(s[best]), 3)], np.int32), device=self.device), 1
