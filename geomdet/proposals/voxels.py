"""Stage 1: deproject the depth image and voxel-hash downsample it (Warp kernels in geomdet.kernels.voxel)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..camera import Intrinsics
from ..config import VoxelConfig
from ..kernels import voxel as kv
from ..warp_arrays import to_warp


@dataclass
class VoxelCloud:
    """The downsampled cloud: one entry per occupied voxel, in the order of each voxel's first pixel in raster
    order (v * W + u): the same on every device and path, whatever the hash table's size or history, so that
    the stages that sample voxels by index (RANSAC) give the same answer everywhere.

    centroids: (N, 3) float32 metres, depth-camera frame; counts: (N,) pixels per voxel; grid: (N, 3) int32 cell
    coordinates (floor(p * (1 / leaf))); pixel_slot: (H, W) hash slot of each pixel (-1 if invalid) and slot_voxel
    the voxel of each slot. The ``wp_*`` fields are the same data on the Warp device for later kernels.
    Hash table, slot and pixel buffers belong to the `VoxelHasher`: a cloud is valid until its next call.
    """

    centroids: np.ndarray
    counts: np.ndarray
    grid: np.ndarray
    leaf: float
    slot_voxel: np.ndarray
    pixel_slot: np.ndarray
    wp_centroids: wp.array
    wp_grid: wp.array
    wp_keys: wp.array
    wp_slot_voxel: wp.array
    wp_pixel_slot: wp.array

    def __len__(self) -> int:
        return len(self.centroids)

    @property
    def pixel_voxel(self) -> np.ndarray:
        """(H, W) int32 voxel index of each pixel, -1 where the pixel is invalid or out of range."""
        return np.where(self.pixel_slot >= 0, self.slot_voxel[self.pixel_slot], -1).astype(np.int32)


def deproject(depth: np.ndarray, intrinsics: Intrinsics, device: str = "cpu") -> np.ndarray:
    """(H, W) depth in metres -> (H, W, 3) points in the depth-camera frame; invalid pixels give (0, 0, 0)."""
    d = wp.array(np.ascontiguousarray(depth, dtype=np.float32), dtype=float, device=device)
    points = wp.empty(d.shape, dtype=wp.vec3, device=device)
    i = intrinsics
    wp.launch(kv.deproject, dim=d.shape, inputs=[d, 1.0 / i.fx, 1.0 / i.fy, i.cx, i.cy], outputs=[points], device=device)
    return points.numpy()


def raster_bits(pixels: int) -> int:
    """Bits of a raster index (v * W + u) in a frame of `pixels` pixels: the radix sort's key width."""
    return max(1, int(pixels - 1).bit_length())


class VoxelTable:
    """A voxel hash table on a device: per slot the key, fixed-point point sums and pixel count, plus the slot ->
    voxel map and compaction scratch; with `ordered`, also per slot its insertion rank and first pixel (raster
    index) for the canonical voxel order (the insert callable resets the first pixels where it records them).
    Capacities are powers of two; buffers change only with the capacity."""

    def __init__(self, device: str, capacity: int, smallest: int = 1 << 10, largest: int | None = None,
                 ordered: bool = False):
        self.device = device
        self.capacity = 0
        self._smallest, self._largest, self._ordered = smallest, largest, ordered
        self.reserve(capacity)

    def reserve(self, capacity: int) -> None:
        """Make room for at least `capacity` slots (at least `smallest`; ValueError beyond `largest`)."""
        capacity = max(self._smallest, 1 << int(np.ceil(np.log2(max(capacity, 1)))))
        if self._largest is not None and capacity > self._largest:
            raise ValueError(f"the frames need a hash table of {capacity} slots, at most {self._largest}: "
                             "pass fewer frames")
        if capacity <= self.capacity:
            return
        dev = self.device
        self.capacity = capacity
        self.keys = wp.empty(capacity, dtype=wp.int64, device=dev)
        self.sums = wp.empty((capacity, 3), dtype=wp.int64, device=dev)
        self.counts = wp.empty(capacity, dtype=wp.int32, device=dev)
        self.slot_voxel = wp.empty(capacity, dtype=wp.int32, device=dev)
        self.n_keys = wp.empty(2, dtype=wp.int32, device=dev)
        self._occupied = wp.empty(capacity, dtype=wp.int32, device=dev)
        self._offsets = wp.empty(capacity, dtype=wp.int32, device=dev)
        if self._ordered:
            self.slot_rank = wp.empty(capacity, dtype=wp.int32, device=dev)
            self.first_pixel = wp.empty(capacity, dtype=wp.int32, device=dev)

    def fill(self, insert) -> int:
        """Empty the table and call insert() (a launch adding points to keys, sums, counts and n_keys) until
        everything fits at half load, growing the table; the number of voxels."""
        while True:
            self.keys.fill_(-1)
            self.sums.zero_()
            self.counts.zero_()
            self.n_keys.zero_()
            insert()
            n, overflow = (int(x) for x in self.n_keys.numpy())
            if overflow == 0 and 2 * n <= self.capacity:
                return n
            grow = max(4 * n, 2 * self.capacity)  # room for the next frames too, unless that is over the limit
            self.reserve(grow if self._largest is None or 2 * n > self._largest else min(grow, self._largest))

    def _scan_occupied(self) -> None:
        """Each slot's position among the occupied slots (self._offsets), for the compactions below."""
        wp.launch(kv.mark_occupied, dim=self.capacity, inputs=[self.keys], outputs=[self._occupied],
                  device=self.device)
        wp.utils.array_scan(self._occupied, self._offsets, inclusive=False)

    def by_key(self, n: int) -> tuple[wp.array, wp.array, wp.array]:
        """The n occupied slots compacted in slot order, the keys sorted, and for each sorted key its position
        in the compacted list (arrays of 2n, the radix sort's scratch)."""
        dev = self.device
        m = max(2 * n, 2)
        keys = wp.empty(m, dtype=wp.int64, device=dev)
        slots = wp.empty(m, dtype=wp.int32, device=dev)
        order = wp.empty(m, dtype=wp.int32, device=dev)
        self._scan_occupied()
        wp.launch(kv.gather_voxels, dim=self.capacity, inputs=[self.keys, self._offsets], outputs=[keys, slots],
                  device=dev)
        wp.launch(kv.iota, dim=m, outputs=[order], device=dev)
        if n > 1:
            wp.utils.radix_sort_pairs(keys, order, n)
        return slots, keys, order

    def by_first_pixel(self, n: int, pixels: int) -> tuple[wp.array, wp.array]:
        """The n occupied slots compacted in slot order and, for the voxels in first-pixel order, each one's
        position in that list (the canonical order where threads race for slots; `ordered` tables, frames
        of `pixels` pixels)."""
        dev = self.device
        m = max(2 * n, 2)
        first = wp.empty(m, dtype=wp.int32, device=dev)
        slots = wp.empty(m, dtype=wp.int32, device=dev)
        order = wp.empty(m, dtype=wp.int32, device=dev)
        self._scan_occupied()
        wp.launch(kv.gather_first_pixels, dim=self.capacity, inputs=[self.keys, self.first_pixel, self._offsets],
                  outputs=[first, slots], device=dev)
        wp.launch(kv.iota, dim=m, outputs=[order], device=dev)
        if n > 1:
            wp.utils.radix_sort_pairs(first, order, n, end_bit=raster_bits(pixels))
        return slots, order


class VoxelHasher:
    """Voxel-hash downsampling with buffers reused across frames; the table grows when a frame overflows it.
    The voxels come in first-pixel order whatever the table's size: on the CPU, where the insertion's threads
    run in turn, by their insertion rank (no sort); on CUDA, where they race, sorted by first pixel."""

    def __init__(self, device: str = "cpu", capacity: int = 1 << 15):
        self.device = device
        cuda = wp.get_device(device).is_cuda
        self._run = 16 if cuda else 1 << 30  # pixels per thread along a row
        self._sort = cuda
        self._shape = None
        self._table = VoxelTable(device, capacity, ordered=True)

    def __call__(self, depth: np.ndarray, intrinsics: Intrinsics, leaf: float,
                 min_depth: float = VoxelConfig.min_depth, max_depth: float = VoxelConfig.max_depth,
                 stride: int = 1) -> VoxelCloud:
        """Downsample a (H, W) metres depth image to one centroid per occupied leaf-sized voxel (metres)."""
        dev = self.device
        d = to_warp(np.ascontiguousarray(depth, dtype=np.float32), float, dev)
        pixel_slot = self._pixel_slots(d.shape, stride)
        i = intrinsics
        table = self._table
        run = min(self._run, d.shape[1])

        def insert() -> None:
            if self._sort:
                table.first_pixel.fill_(kv.NO_PIXEL)
            wp.launch(kv.hash_pixels, dim=d.shape[0] * -(-d.shape[1] // run),
                      inputs=[d, 1.0 / i.fx, 1.0 / i.fy, i.cx, i.cy, 1.0 / float(leaf), float(min_depth),
                              float(max_depth), int(stride), run, table.keys, table.sums, table.counts, table.n_keys,
                              pixel_slot, table.slot_rank, table.first_pixel, int(self._sort)], device=dev)

        n = table.fill(insert)
        centroids = wp.empty(n, dtype=wp.vec3, device=dev)
        counts = wp.empty(n, dtype=wp.int32, device=dev)
        grid = wp.empty(n, dtype=wp.vec3i, device=dev)
        if self._sort:
            slots, order = table.by_first_pixel(n, d.shape[0] * d.shape[1])
            table.slot_voxel.fill_(-1)
            if n:
                wp.launch(kv.finish_voxels, dim=n, inputs=[order, slots, table.keys, table.sums, table.counts],
                          outputs=[table.slot_voxel, centroids, counts, grid], device=dev)
        else:
            wp.launch(kv.finish_voxels_ranked, dim=table.capacity,
                      inputs=[table.keys, table.slot_rank, table.sums, table.counts],
                      outputs=[table.slot_voxel, centroids, counts, grid], device=dev)
        return VoxelCloud(centroids=centroids.numpy().reshape(-1, 3), counts=counts.numpy(),
                          grid=grid.numpy().reshape(-1, 3), leaf=float(leaf), slot_voxel=table.slot_voxel.numpy(),
                          pixel_slot=pixel_slot.numpy(), wp_centroids=centroids, wp_grid=grid, wp_keys=table.keys,
                          wp_slot_voxel=table.slot_voxel, wp_pixel_slot=pixel_slot)

    def _pixel_slots(self, shape: tuple, stride: int) -> wp.array:
        """The (H, W) pixel -> slot buffer, reused across frames of one shape and stride: hash_pixels rewrites the
        pixels on the stride grid, the others stay -1 from the first fill."""
        if self._shape != (shape, stride):
            self._shape = (shape, stride)
            self._pixel_slot = wp.empty(shape, dtype=wp.int32, device=self.device)
            if stride > 1:
                self._pixel_slot.fill_(-1)
        return self._pixel_slot


def voxelize(hasher: VoxelHasher, depth: np.ndarray, intrinsics: Intrinsics, cfg: VoxelConfig) -> VoxelCloud:
    """The stage: a (H, W) depth image (metres) downsampled to one centroid per occupied voxel."""
    return hasher(depth, intrinsics, cfg.leaf_size, cfg.min_depth, cfg.max_depth, cfg.pixel_stride)
