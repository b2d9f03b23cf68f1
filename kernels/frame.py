"""Kernels of the device-resident single-frame path (geomdet.device_path): the voxel stage's finish over a
fixed-size buffer, whose live length (the voxel count) is read on the device, so that the launch sequence of a
frame has the same shape every frame and can be captured once as a graph."""
import warp as wp

from .voxel import finish_voxel


@wp.kernel
def finish_voxels_bounded(order: wp.array(dtype=wp.int32), voxel_slot: wp.array(dtype=wp.int32),
                          keys: wp.array(dtype=wp.int64), sums: wp.array2d(dtype=wp.int64),
                          counts: wp.array(dtype=wp.int32), n_keys: wp.array(dtype=wp.int32),
                          slot_voxel: wp.array(dtype=wp.int32), centroids: wp.array(dtype=wp.vec3),
                          voxel_count: wp.array(dtype=wp.int32), voxel_grid: wp.array(dtype=wp.vec3i)):
    """geomdet.kernels.voxel.finish_voxels for the first n_keys[0] of a fixed-size, sorted list: voxel i
    gets its centroid (metres), pixel count and grid cell, and its slot maps back to i."""
    i = wp.tid()
    if i < n_keys[0]:
        finish_voxel(i, order, voxel_slot, keys, sums, counts, slot_voxel, centroids, voxel_count, voxel_grid)


@wp.kernel
def pixel_voxels(pixel_slot: wp.array2d(dtype=wp.int32), slot_voxel: wp.array(dtype=wp.int32),
                 pixel_voxel: wp.array2d(dtype=wp.int32)):
    """pixel_voxel[v, u] = the voxel of pixel (v, u)'s slot, -1 where the pixel was not hashed."""
    v, u = wp.tid()
    s = pixel_slot[v, u]
    pixel_voxel[v, u] = wp.where(s >= 0, slot_voxel[s], -1)


wp.set_module_options({"enable_backward": False, "optimization_level": 3})
