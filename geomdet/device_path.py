"""The device-resident front of the single-frame pipeline: one upload of the depth image into fixed-size device
buffers sized from the frame, voxel hashing, compaction and ordering without a host round trip, the whole
launch sequence captured once as a graph (Warp's capture API; CUDA graphs on a GPU) and replayed every frame,
and one wait for the voxel count before the compact voxel records come back.

`FrameVoxels` is a drop-in for `geomdet.proposals.voxels.VoxelHasher` (same call, same `VoxelCloud`: the same
voxels in the same first-pixel order on every device); `Pipeline(device="cuda:N")` uses it. The stages after the
voxels (support plane, band, clusters, filters, split, merge, bases, objects, masks) are still
`geomdet.pipeline`'s: their kernels run on the device, their glue on the host over the compact per-voxel
arrays.
"""
from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import warp as wp

from .camera import Intrinsics
from .config import VoxelConfig
from .kernels import frame as kf
from .kernels import voxel as kv
from .proposals.voxels import VoxelCloud, VoxelHasher, raster_bits

RUN_CUDA = 16  # pixels per thread along a row on a GPU (VoxelHasher's choice)
CAPTURE_WAIT_S = 60.0  # longest wait for the devices (a capture waits for the frames in flight, they for it)


class DeviceWork:
    """The process's device work, shared by pipelines in several threads and exclusive for a graph capture:
    Warp's current stream and its capture state belong to a device (a process-wide state on the CPU), not to
    a thread, so another thread's launches during a capture would be recorded into the graph. Re-entrant for
    a thread that already shares it; a waiting capture goes before new frames."""

    def __init__(self):
        self._cond = threading.Condition()
        self._users = 0
        self._capturing = False
        self._waiting = 0
        self._local = threading.local()

    def held(self) -> int:
        """How deeply this thread shares the devices now (0: not)."""
        return getattr(self._local, "depth", 0)

    def _wait(self, busy, what: str) -> None:
        deadline = time.monotonic() + CAPTURE_WAIT_S
        while busy():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{what}: the device stayed busy for {CAPTURE_WAIT_S:.0f} s")
            self._cond.wait(left)

    @contextlib.contextmanager
    def shared(self):
        """Device work of one frame: waits while a capture runs or waits (TimeoutError after CAPTURE_WAIT_S)."""
        if not self.held():
            with self._cond:
                self._wait(lambda: self._capturing or self._waiting, "a frame waited for a graph capture")
                self._users += 1
        self._local.depth = getattr(self._local, "depth", 0) + 1
        try:
            yield
        finally:
            self._local.depth -= 1
            if self._local.depth == 0:
                with self._cond:
                    self._users -= 1
                    self._cond.notify_all()

    @contextlib.contextmanager
    def exclusive(self):
        """A graph capture: waits for the frames in flight and holds new ones back (TimeoutError after
        CAPTURE_WAIT_S). Not from a thread that shares the devices (it would wait for itself)."""
        if self.held():
            raise RuntimeError("a graph capture cannot start inside a frame's shared device work")
        with self._cond:
            self._waiting += 1
            try:
                self._wait(lambda: self._capturing or self._users, "a graph capture waited for the frames")
            finally:
                self._waiting -= 1
            self._capturing = True
        try:
            yield
        finally:
            with self._cond:
                self._capturing = False
                self._cond.notify_all()


class DeviceVoxelCloud(VoxelCloud):
    """A `VoxelCloud` whose pixel -> slot and slot -> voxel maps stay on the device until the host asks for
    them (only the occlusion merge does; it gets the pixel -> voxel map), with the frame's depth image on the
    device; valid until the `FrameVoxels` call after the one that made it."""

    def __init__(self, centroids: np.ndarray, counts: np.ndarray, grid: np.ndarray, leaf: float,
                 wp_centroids: wp.array, wp_grid: wp.array, wp_keys: wp.array, wp_slot_voxel: wp.array,
                 wp_pixel_slot: wp.array, wp_depth: wp.array):
        self.centroids, self.counts, self.grid, self.leaf = centroids, counts, grid, leaf
        self.wp_depth = wp_depth  # the frame's depth image (metres) on the device, for the object pixels
        self.wp_centroids, self.wp_grid, self.wp_keys = wp_centroids, wp_grid, wp_keys
        self.wp_slot_voxel, self.wp_pixel_slot = wp_slot_voxel, wp_pixel_slot
        self._host: dict[str, np.ndarray] = {}

    @property
    def slot_voxel(self) -> np.ndarray:
        """On the host the slots are renumbered as the voxels (see pixel_slot): the identity."""
        return np.arange(len(self.centroids), dtype=np.int32)

    @property
    def pixel_slot(self) -> np.ndarray:
        """(H, W) voxel index of each pixel (-1 none), mapped on the device: the host sees the hash slots
        renumbered as the voxels (slot_voxel the identity), so that it receives one image-sized map instead of
        the map and the twice-the-pixels slot table."""
        if "pixel_slot" not in self._host:
            wp_pixel_voxel = wp.empty(self.wp_pixel_slot.shape, dtype=wp.int32, device=self.wp_pixel_slot.device)
            wp.launch(kf.pixel_voxels, dim=self.wp_pixel_slot.shape, inputs=[self.wp_pixel_slot, self.wp_slot_voxel],
                      outputs=[wp_pixel_voxel], device=self.wp_pixel_slot.device)
            self._host["pixel_slot"] = wp_pixel_voxel.numpy()
        return self._host["pixel_slot"]


class FrameVoxels:
    """Voxel-hash downsampling of one frame at a time with every buffer on `device`, sized from the frame:
    the hash table holds twice the pixels on the stride grid (it cannot pass half load, so it never grows
    and the host never checks it mid-frame), the voxel lists hold one voxel per such pixel.

    graphs: capture the per-frame launch sequence once per frame shape and parameters and replay it (default:
    on CUDA devices); where capture fails the launches run one by one (`graph_error` says why).
    After each call `device_ms` is the device time of the frame's launches (CUDA events; None on the CPU).

    Every device operation (allocations and frees included) runs inside `work`: a frame's shared, a capture's
    exclusive. Warp's current stream and its capture state belong to a device, not to a thread, so a frame
    uses the device's current stream (never switching it: another thread's frame would follow the switch) and
    only a capture, holding `work` exclusively, makes this instance's own stream current and captures on it;
    a buffer allocated or freed by another thread during a capture would go to the capturing stream or to the
    legacy stream, which may not depend on it (CUDA error 906). `Pipeline.detect` calls `prepare` (which
    captures, if needed, before the frame) and then shares `work` for the frame. A call that needs a new graph
    while its thread shares `work` launches directly, and the next `prepare` captures.
    """

    work = DeviceWork()  # one for the process: Warp's stream and capture state are per device, not per thread

    def __init__(self, device: str = "cuda:0", graphs: bool | None = None):
        wp.init()
        self.device = str(wp.get_device(device))
        self._cuda = wp.get_device(self.device).is_cuda
        self.graphs = self._cuda if graphs is None else bool(graphs)
        self.graph_error: str | None = None
        self.device_ms: float | None = None
        self._layout = None
        self._params = None
        self._graph = None
        self._fallback: VoxelHasher | None = None
        self._stream: wp.Stream | None = None  # the capture's, made inside the exclusive device work

    def __call__(self, depth, intrinsics: Intrinsics, leaf: float, min_depth: float = VoxelConfig.min_depth,
                 max_depth: float = VoxelConfig.max_depth, stride: int = 1) -> VoxelCloud:
        """Downsample a (H, W) metres depth image (numpy, or a float32 Warp array on this device: no upload) to
        one centroid per occupied leaf-sized voxel (metres), in first-pixel order."""
        self.prepare(tuple(depth.shape), intrinsics, leaf, min_depth, max_depth, stride)
        with self.work.shared():
            self._load(depth)
            start = end = None
            if self._cuda:
                stream = wp.get_stream(self.device)
                start, end = wp.Event(self.device, enable_timing=True), wp.Event(self.device, enable_timing=True)
                stream.record_event(start)
            self._replay()
            if end is not None:
                stream.record_event(end)
            n, overflow = (int(x) for x in self._n_keys.numpy())  # the frame's one wait
        self.device_ms = wp.get_event_elapsed_time(start, end) if end is not None else None
        if overflow:  # a probe run past MAX_PROBES: the growing table of the host path takes the frame
            if self._fallback is None:
                self._fallback = VoxelHasher(self.device)
            with self.work.shared():
                return self._fallback(np.asarray(depth.numpy() if isinstance(depth, wp.array) else depth),
                                      intrinsics, leaf, min_depth, max_depth, stride)
        copy = (lambda a: a.numpy()) if self._cuda else (lambda a: np.array(a.numpy()))  # host buffers get reused
        with self.work.shared():
            return DeviceVoxelCloud(
                centroids=copy(self._centroids[:n]).reshape(-1, 3), counts=copy(self._counts[:n]),
                grid=copy(self._grid[:n]).reshape(-1, 3), leaf=float(leaf), wp_centroids=self._centroids[:n],
                wp_grid=self._grid[:n], wp_keys=self._keys, wp_slot_voxel=self._slot_voxel,
                wp_pixel_slot=self._pixel_slot, wp_depth=self._depth)

    def prepare(self, shape: tuple, intrinsics: Intrinsics, leaf: float, min_depth: float = VoxelConfig.min_depth,
                max_depth: float = VoxelConfig.max_depth, stride: int = 1) -> None:
        """Buffers and, with graphs, the captured launch sequence for frames of this (H, W) shape and these
        parameters (the arguments of a call), before a frame shares `work`: a capture waits for the other
        threads' frames in flight. Buffers are made and freed inside the shared device work, never beside
        another thread's capture."""
        with self.work.shared():
            self._configure(tuple(shape), intrinsics, leaf, min_depth, max_depth, stride)
            if not self.graphs or self._graph is not None or self.work.held() > 1:
                return
            self._depth.zero_()  # first-use allocations (the sort scratch) before the capture
            self._launches()
        try:
            with self.work.exclusive(), self._on_stream(), wp.ScopedCapture(device=self.device,
                                                                              stream=self._stream) as capture:
                self._launches()
            self._graph = capture.graph
        except TimeoutError:
            raise
        except Exception as e:  # capture unsupported here (driver, CPU replay of an operation): launch directly
            self.graphs, self.graph_error = False, f"{type(e).__name__}: {e}"

    def _on_stream(self):
        """This instance's stream as the device's current one (on a GPU): only inside `work.exclusive()`, where no
        other thread's device work runs to follow it there."""
        if not self._cuda:
            return contextlib.nullcontext()
        if self._stream is None:
            self._stream = wp.Stream(self.device)
        return wp.ScopedStream(self._stream)

    def _configure(self, shape: tuple, intrinsics: Intrinsics, leaf: float, min_depth: float, max_depth: float,
                   stride: int) -> None:
        """Check the frame's shape and stride; new buffers for a new layout, a new graph for new parameters."""
        if len(shape) != 2:
            raise ValueError(f"depth must be a (H, W) image, got shape {shape}")
        if int(stride) < 1:
            raise ValueError(f"pixel stride must be >= 1, got {stride}")
        if self._layout != (shape, int(stride)):
            self._allocate(shape, int(stride))
        params = (float(leaf), float(min_depth), float(max_depth), intrinsics.fx, intrinsics.fy, intrinsics.cx,
                  intrinsics.cy)
        if params != self._params:
            self._params, self._graph = params, None

    def _allocate(self, shape: tuple, stride: int) -> None:
        """Buffers for frames of this shape and stride (the graph refers to them: it is captured anew)."""
        dev = self.device
        h, w = shape
        points = max(-(-h // stride) * -(-w // stride), 2)  # pixels on the stride grid: at most one voxel each
        capacity = 1 << int(np.ceil(np.log2(2 * points)))
        self._layout, self._graph, self._points, self._capacity = (shape, stride), None, points, capacity
        self._sort_bits = raster_bits(h * w)
        self._depth = wp.empty(shape, dtype=float, device=dev)
        self._staging = wp.empty(shape, dtype=float, device="cpu", pinned=True) if self._cuda else None
        self._keys = wp.empty(capacity, dtype=wp.int64, device=dev)
        self._sums = wp.empty((capacity, 3), dtype=wp.int64, device=dev)
        self._slot_counts = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._slot_voxel = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._n_keys = wp.empty(2, dtype=wp.int32, device=dev)
        self._slot_rank = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._first_pixel = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._occupied = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._offsets = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._scan_temp = wp.empty(max(wp.utils.array_scan_temp_storage_size(capacity, wp.int32, dev), 1),
                                   dtype=wp.uint8, device=dev)
        self._sort_keys = wp.empty(2 * points, dtype=wp.int32, device=dev)  # radix sort scratch: twice the count
        self._sort_order = wp.empty(2 * points, dtype=wp.int32, device=dev)
        self._voxel_slot = wp.empty(points, dtype=wp.int32, device=dev)
        self._centroids = wp.empty(points, dtype=wp.vec3, device=dev)
        self._counts = wp.empty(points, dtype=wp.int32, device=dev)
        self._grid = wp.empty(points, dtype=wp.vec3i, device=dev)
        self._pixel_slot = wp.full(shape, -1, dtype=wp.int32, device=dev)  # off the stride grid: -1 for good

    def _load(self, depth) -> None:
        """Put the frame's depth where the launch sequence reads it."""
        if isinstance(depth, wp.array):
            if depth.dtype != wp.float32 or str(depth.device) != self.device:
                raise ValueError(f"a Warp depth array must be float32 on {self.device}, got {depth.dtype} on "
                                 f"{depth.device}")
            wp.copy(self._depth, depth)
            return
        d = np.asarray(depth)
        if not np.issubdtype(d.dtype, np.floating):
            raise ValueError(f"depth must be float metres, got {d.dtype}")
        np.copyto((self._staging if self._cuda else self._depth).numpy(), d, casting="same_kind")
        if self._cuda:
            wp.copy(self._depth, self._staging)  # page-locked: an asynchronous copy, ordered before the launches

    def _replay(self) -> None:
        """The frame's launch sequence: from the graph `prepare` captured where there is one."""
        if self._graph is None:  # no graphs, a failed capture, or none yet inside a frame's shared work
            self._launches()
            return
        wp.capture_launch(self._graph)  # on the device's current stream, where the frame's other work goes

    def _launches(self) -> None:
        """Hash every valid pixel, then list the voxels in first-pixel order: on the CPU by their insertion rank
        (its threads run in turn), on a GPU compacted and sorted by first pixel; fixed launch dimensions, the
        voxel count staying on the device."""
        dev = self.device
        leaf, min_depth, max_depth, fx, fy, cx, cy = self._params
        (h, w), stride = self._layout
        run = min(RUN_CUDA if self._cuda else 1 << 30, w)
        self._keys.fill_(-1)
        self._sums.zero_()
        self._slot_counts.zero_()
        self._n_keys.zero_()
        if self._cuda:
            self._first_pixel.fill_(kv.NO_PIXEL)
        wp.launch(kv.hash_pixels, dim=h * -(-w // run),
                  inputs=[self._depth, 1.0 / fx, 1.0 / fy, cx, cy, 1.0 / leaf, min_depth, max_depth, stride, run,
                          self._keys, self._sums, self._slot_counts, self._n_keys, self._pixel_slot,
                          self._slot_rank, self._first_pixel, int(self._cuda)], device=dev)
        if not self._cuda:
            wp.launch(kv.finish_voxels_ranked, dim=self._capacity,
                      inputs=[self._keys, self._slot_rank, self._sums, self._slot_counts],
                      outputs=[self._slot_voxel, self._centroids, self._counts, self._grid], device=dev)
            return
        wp.launch(kv.mark_occupied, dim=self._capacity, inputs=[self._keys], outputs=[self._occupied], device=dev)
        wp.utils.array_scan(self._occupied, self._offsets, inclusive=False, temp_storage=self._scan_temp)
        self._sort_keys.fill_((1 << self._sort_bits) - 1)  # pads: at or after every first pixel, kept last (stable)
        wp.launch(kv.gather_first_pixels, dim=self._capacity, inputs=[self._keys, self._first_pixel, self._offsets],
                  outputs=[self._sort_keys, self._voxel_slot], device=dev)
        wp.launch(kv.iota, dim=2 * self._points, outputs=[self._sort_order], device=dev)
        wp.utils.radix_sort_pairs(self._sort_keys, self._sort_order, self._points, end_bit=self._sort_bits)
        self._slot_voxel.fill_(-1)
        wp.launch(kf.finish_voxels_bounded, dim=self._points,
                  inputs=[self._sort_order, self._voxel_slot, self._keys, self._sums, self._slot_counts,
                          self._n_keys],
                  outputs=[self._slot_voxel, self._centroids, self._counts, self._grid], device=dev)
