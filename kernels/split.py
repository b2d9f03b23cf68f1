"""Splitting touching objects: voxel normals and concave creases, on the dense grid of kept voxels.

Objects that touch or stand on each other meet in a concave crease (a valley seen from the camera), while
each object alone is mostly convex. A voxel lies in a crease when its neighbours' centroid is nearer the
camera than its own tangent plane: ((mean of neighbours) - centroid) . normal > threshold. Beyond a reference
depth the threshold grows with the square of the depth, as a structured-light sensor's depth steps and noise do
(a far flat face is a staircase of disparity steps, each a faint crease).
"""
import warp as wp

from .components import window_hi, window_lo
from .ransac import smallest_axis

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.kernel
def crease_voxels(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3),
                  keep: wp.array(dtype=wp.int32), origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), reach: int,
                  min_neighbours: int, threshold_at_reference: float, reference_depth: float,
                  crease: wp.array(dtype=wp.int32)):
    """Crease flag of each kept voxel listed in index (crease starts at 0), judged against its normal (toward
    the camera, from the covariance of kept neighbours within `reach` cells). The threshold (metres) is
    threshold_at_reference up to reference_depth (metres; 0: everywhere), times (depth / reference_depth)^2
    beyond."""
    i = index[wp.tid()]
    g = grid[i] - origin
    c = centroids[i]
    threshold = threshold_at_reference
    if reference_depth > 0.0 and c[2] > reference_depth:
        threshold = threshold_at_reference * (c[2] / reference_depth) * (c[2] / reference_depth)
    n = int(0)
    s = wp.vec3(0.0, 0.0, 0.0)
    diagonal = wp.vec3(0.0, 0.0, 0.0)  # the covariance's six distinct sums (it is symmetric)
    off = wp.vec3(0.0, 0.0, 0.0)  # xy, xz, yz
    lo = window_lo(g, reach)
    hi = window_hi(dense, g, reach)
    x = lo[0]
    while x <= hi[0]:  # while loops: Warp's CPU code runs them much faster than run-time-bound for loops
        y = lo[1]
        while y <= hi[1]:
            z = lo[2]
            while z <= hi[2]:
                j = dense[x, y, z]
                if j >= 0 and j != i and keep[j] != 0:
                    d = centroids[j] - c
                    s += d
                    diagonal += wp.cw_mul(d, d)
                    off += wp.cw_mul(wp.vec3(d[0], d[0], d[1]), wp.vec3(d[1], d[2], d[2]))
                    n += 1
                z += 1
            y += 1
        x += 1
    cov = wp.mat33(diagonal[0], off[0], off[1], off[0], diagonal[1], off[2], off[1], off[2], diagonal[2])
    if n < min_neighbours:
        return
    mean = s / float(n)
    if threshold >= 0.0 and wp.dot(mean, mean) < 0.81 * threshold * threshold:
        return  # |mean . normal| <= |mean| < threshold for the unit normal: no crease, skip the eigensolve
    cov = cov / float(n) - wp.outer(mean, mean)
    normal = smallest_axis(cov)
    if wp.dot(normal, c) > 0.0:
        normal = -normal
    if wp.dot(mean, normal) > threshold:
        crease[i] = 1


@wp.func
def any_neighbour_set(mask: wp.array(dtype=wp.int32), g: wp.vec3i, dense: wp.array3d(dtype=wp.int32)):
    """Whether a voxel in one of the 26 cells around dense-grid cell g is set in mask."""
    lo = window_lo(g, 1)
    hi = window_hi(dense, g, 1)
    x = lo[0]
    while x <= hi[0]:
        y = lo[1]
        while y <= hi[1]:
            z = lo[2]
            while z <= hi[2]:
                j = dense[x, y, z]
                if j >= 0 and mask[j] != 0:
                    return True
                z += 1
            y += 1
        x += 1
    return False


@wp.kernel
def dilate(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), mask_in: wp.array(dtype=wp.int32),
           origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), mask_out: wp.array(dtype=wp.int32)):
    """mask_out[i] = 1 where kept voxel i (listed in index; mask_out starts at 0) or one of its 26 neighbours
    is set in mask_in (closes gaps in a crease)."""
    i = index[wp.tid()]
    mask_out[i] = mask_in[i]
    if mask_in[i] != 0:
        return
    if any_neighbour_set(mask_in, grid[i] - origin, dense):
        mask_out[i] = 1


@wp.kernel
def dilate_pair(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), a_in: wp.array(dtype=wp.int32),
                b_in: wp.array(dtype=wp.int32), origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32),
                a_out: wp.array(dtype=wp.int32), b_out: wp.array(dtype=wp.int32)):
    """`dilate` of two masks in one pass over the neighbourhoods (the creases and the voxels behind depth edges):
    a_out and b_out (starting at 0) are a_in and b_in grown by one cell over the voxels listed in index."""
    i = index[wp.tid()]
    a = a_in[i]
    b = b_in[i]
    if a == 0 or b == 0:
        g = grid[i] - origin
        lo = window_lo(g, 1)
        hi = window_hi(dense, g, 1)
        x = lo[0]
        while x <= hi[0]:
            y = lo[1]
            while y <= hi[1]:
                z = lo[2]
                while z <= hi[2]:
                    j = dense[x, y, z]
                    if j >= 0:
                        if a_in[j] != 0:
                            a = 1
                        if b_in[j] != 0:
                            b = 1
                    z += 1
                y += 1
            x += 1
    a_out[i] = a
    b_out[i] = b


@wp.kernel
def erode(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), mask_in: wp.array(dtype=wp.int32),
          keep: wp.array(dtype=wp.int32), origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), reach: int,
          mask_out: wp.array(dtype=wp.int32)):
    """mask_out[i] = 1 where kept voxel i (listed in index; mask_out starts at 0) and every kept voxel within
    `reach` cells of it are set in mask_in: the inside of a crease patch, never a crease line between two
    surfaces (whose sides are not creases)."""
    i = index[wp.tid()]
    if mask_in[i] == 0:
        return
    g = grid[i] - origin
    lo = window_lo(g, reach)
    hi = window_hi(dense, g, reach)
    x = lo[0]
    while x <= hi[0]:
        y = lo[1]
        while y <= hi[1]:
            z = lo[2]
            while z <= hi[2]:
                j = dense[x, y, z]
                if j >= 0 and keep[j] != 0 and mask_in[j] == 0:
                    return
                z += 1
            y += 1
        x += 1
    mask_out[i] = 1


@wp.kernel
def dilate_within(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), mask_in: wp.array(dtype=wp.int32),
                  within: wp.array(dtype=wp.int32), origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32),
                  mask_out: wp.array(dtype=wp.int32)):
    """mask_out[i] = 1 where voxel i (listed in index; mask_out starts at 0) is set in mask_in, or is set in
    `within` and one of its 26 neighbours is set in mask_in (growth that stays inside `within`)."""
    i = index[wp.tid()]
    mask_out[i] = mask_in[i]
    if mask_in[i] != 0 or within[i] == 0:
        return
    if any_neighbour_set(mask_in, grid[i] - origin, dense):
        mask_out[i] = 1


@wp.func
def _mark_edge(slot: wp.array2d(dtype=wp.int32), slot_voxel: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32),
               depth: wp.array2d(dtype=wp.float32), v: int, u: int, i: int, z: float, jump: float,
               far: wp.array(dtype=wp.int32)):
    """Compare kept voxel i's pixel (depth z, metres) with pixel (v, u): whichever of the two (different kept
    voxels) lies more than jump times the other's depth behind it is marked in far."""
    if v >= slot.shape[0] or u >= slot.shape[1]:
        return
    s = slot[v, u]
    if s < 0:
        return
    j = slot_voxel[s]
    if j < 0 or j == i or keep[j] == 0:
        return
    zj = depth[v, u]
    if zj <= 0.0:
        return
    if z > zj + jump * zj:
        far[i] = 1
    elif zj > z + jump * z:
        far[j] = 1


@wp.kernel
def behind_depth_edges(slot: wp.array2d(dtype=wp.int32), slot_voxel: wp.array(dtype=wp.int32),
                       keep: wp.array(dtype=wp.int32), depth: wp.array2d(dtype=wp.float32), stride: int, run: int,
                       jump: float, first_row: int, first_column: int, last_column: int,
                       far: wp.array(dtype=wp.int32)):
    """far[i] = 1 for each kept voxel i holding a pixel of the stride grid that lies behind a 4-neighbour of that
    grid (another kept voxel's) by more than `jump` times the neighbour's depth (far starts at 0). Each thread
    scans `run` grid pixels along a grid row, comparing each with its right and lower neighbours (launched over
    rows x ceil(columns / run)): on the CPU one thread per row costs far less than one per pixel. The launch covers
    grid rows from first_row and grid columns first_column..last_column: a window holding every kept voxel's pixels
    (pixels of no kept voxel mark nothing)."""
    r, part = wp.tid()
    v = (first_row + r) * stride
    start = first_column + part * run
    c = start
    stop = wp.min(start + run, last_column + 1)
    while c < stop:
        u = c * stride
        s = slot[v, u]
        if s >= 0:
            i = slot_voxel[s]
            if i >= 0 and keep[i] != 0:
                z = depth[v, u]
                if z > 0.0:
                    _mark_edge(slot, slot_voxel, keep, depth, v, u + stride, i, z, jump, far)
                    _mark_edge(slot, slot_voxel, keep, depth, v + stride, u, i, z, jump, far)
        c += 1
