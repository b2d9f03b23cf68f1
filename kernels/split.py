"""Splitting touching objects: voxel normals and concave creases, on the dense grid of kept voxels.

Objects that touch or stand on each other meet in a concave crease (a valley seen from the camera), while
each object alone is mostly convex. A voxel lies in a crease when its neighbours' centroid is nearer the
camera than its own tangent plane: ((mean of neighbours) - centroid) . normal > threshold.
"""
import warp as wp

from .components import dense_at

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.kernel
def crease_voxels(grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32),
                  origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), reach: int, min_neighbours: int,
                  threshold: float, crease: wp.array(dtype=wp.int32)):
    """Crease flag of each kept voxel, judged against its normal (toward the camera, from the covariance of
    kept neighbours within `reach` cells)."""
    i = wp.tid()
    crease[i] = 0
    if keep[i] == 0:
        return
    g = grid[i] - origin
    c = centroids[i]
    n = int(0)
    s = wp.vec3(0.0, 0.0, 0.0)
    cov = wp.mat33(0.0)
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            for dz in range(-reach, reach + 1):
                j = dense_at(dense, g + wp.vec3i(dx, dy, dz))
                if j >= 0 and j != i and keep[j] != 0:
                    d = centroids[j] - c
                    s += d
                    cov += wp.outer(d, d)
                    n += 1
    if n < min_neighbours:
        return
    mean = s / float(n)
    cov = cov / float(n) - wp.outer(mean, mean)
    q, e = wp.eig3(cov)
    k = int(0)
    if e[1] < e[k]:
        k = 1
    if e[2] < e[k]:
        k = 2
    normal = wp.vec3(q[0, k], q[1, k], q[2, k])
    if wp.dot(normal, c) > 0.0:
        normal = -normal
    if wp.dot(mean, normal) > threshold:
        crease[i] = 1


@wp.kernel
def dilate(grid: wp.array(dtype=wp.vec3i), keep: wp.array(dtype=wp.int32), mask_in: wp.array(dtype=wp.int32),
           origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), mask_out: wp.array(dtype=wp.int32)):
    """mask_out[i] = 1 where kept voxel i or one of its 26 neighbours is set in mask_in (closes gaps in a
    crease)."""
    i = wp.tid()
    mask_out[i] = mask_in[i]
    if mask_in[i] != 0 or keep[i] == 0:
        return
    g = grid[i] - origin
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                j = dense_at(dense, g + wp.vec3i(dx, dy, dz))
                if j >= 0 and mask_in[j] != 0:
                    mask_out[i] = 1
