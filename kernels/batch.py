"""The paper's Algorithm 1 over a batch of frames, one launch per step for the whole batch.

Voxel keys carry the frame in their top bits (16-bit cell fields, 15-bit frame), so one hash table, one sort
and one union-find serve every frame; sorted by key, each frame's voxels are contiguous. Per-frame sums run
in fixed point (as in geomdet.kernels.voxel), so results do not depend on the order threads add in.
"""
import warp as wp

from .components import find_root, union
from .ransac import PLANES_PER_THREAD, near, score_block, smallest_axis, triplet_plane
from .voxel import (EMPTY, FIXED_POINT, cell, deproject_pixel, find_slot, fixed_point, flush_voxel, insert_key,
                    voxel_centroid)

wp.set_module_options({"enable_backward": False, "optimization_level": 3})

CELL_OFFSET = wp.constant(wp.int64(1 << 15))  # cell coordinates are packed as 16-bit fields, offset to be >= 0
CELL_MASK = wp.constant(wp.int64((1 << 16) - 1))
MOMENT_POINT = wp.constant(1.0e11)  # fixed-point units per square metre for the planes' second moments
NUM_MOMENTS = wp.constant(10)  # inlier count, 3 first moments, 6 second moments


@wp.func
def pack_frame_key(frame: int, ix: int, iy: int, iz: int):
    """Frame index and grid coordinate -> 63-bit hash key (frame in bits 48-62)."""
    return (wp.int64(frame) << wp.int64(48)) | ((wp.int64(ix) + CELL_OFFSET) << wp.int64(32)) | (
        (wp.int64(iy) + CELL_OFFSET) << wp.int64(16)) | (wp.int64(iz) + CELL_OFFSET)


@wp.func
def key_frame(key: wp.int64):
    """Frame index of a batch key."""
    return int(key >> wp.int64(48))


@wp.func
def key_cell(key: wp.int64):
    """Grid coordinate of a batch key."""
    return wp.vec3i(int(((key >> wp.int64(32)) & CELL_MASK) - CELL_OFFSET),
                    int(((key >> wp.int64(16)) & CELL_MASK) - CELL_OFFSET), int((key & CELL_MASK) - CELL_OFFSET))


@wp.func
def inside(p: wp.vec3, lo: wp.vec3, hi: wp.vec3):
    """Whether p lies in the box [lo, hi]."""
    return p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2] and p[0] <= hi[0] and p[1] <= hi[1] and p[2] <= hi[2]


@wp.kernel
def hash_frames(depth: wp.array3d(dtype=float), inv_fx: float, inv_fy: float, cx: float, cy: float,
                inv_leaf: float, min_depth: float, max_depth: float, stride: int, run: int, lo: wp.vec3,
                hi: wp.vec3, first: int, keys: wp.array(dtype=wp.int64), sums: wp.array2d(dtype=wp.int64),
                counts: wp.array(dtype=wp.int32), n_keys: wp.array(dtype=wp.int32)):
    """Insert every valid pixel on the stride grid of every frame (depth: (B, H, W) metres, frames first,
    first + 1, ... of the batch) whose point lies in the pass-through box [lo, hi] into its voxel: key,
    fixed-point coordinate sums and pixel count. Each thread walks a run of `run` pixels along a row and adds
    to the table when the voxel changes."""
    t = wp.tid()
    height = depth.shape[1]
    width = depth.shape[2]
    runs_per_row = (width + run - 1) / run
    row = t / runs_per_row
    f = row / height
    v = row - f * height
    if (v % stride) != 0:
        return
    u0 = (t - row * runs_per_row) * run
    u1 = wp.min(u0 + run, width)
    cur_key = EMPTY
    cur_slot = int(-1)
    total = wp.vec3d(0.0, 0.0, 0.0)
    n = int(0)
    u = (u0 + stride - 1) / stride * stride
    while u < u1:  # while loops: Warp's CPU code runs them faster than run-time-bound for loops
        z = depth[f, v, u]
        if z >= min_depth and z <= max_depth:
            p = deproject_pixel(u, v, z, inv_fx, inv_fy, cx, cy)
            if inside(p, lo, hi):
                key = pack_frame_key(first + f, cell(p[0] * inv_leaf), cell(p[1] * inv_leaf),
                                     cell(p[2] * inv_leaf))
                if key != cur_key:
                    if n > 0:
                        flush_voxel(sums, counts, cur_slot, total[0], total[1], total[2], n)
                    cur_key = key
                    cur_slot = insert_key(keys, key, n_keys)
                    total = wp.vec3d(0.0, 0.0, 0.0)
                    n = 0
                if cur_slot >= 0:
                    total += wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
                    n += 1
        u += stride
    if n > 0:
        flush_voxel(sums, counts, cur_slot, total[0], total[1], total[2], n)


@wp.kernel
def finish_frame_voxels(order: wp.array(dtype=wp.int32), voxel_slot: wp.array(dtype=wp.int32),
                        sorted_keys: wp.array(dtype=wp.int64), sums: wp.array2d(dtype=wp.int64),
                        counts: wp.array(dtype=wp.int32), n: int, slot_voxel: wp.array(dtype=wp.int32),
                        centroids: wp.array(dtype=wp.vec3), grid: wp.array(dtype=wp.vec3i),
                        frame: wp.array(dtype=wp.int32), slot: wp.array(dtype=wp.int32),
                        frame_start: wp.array(dtype=wp.int32), frame_end: wp.array(dtype=wp.int32)):
    """Voxel i (sorted by key, so by frame) gets its centroid (metres), grid cell, frame and table slot; each
    frame gets its voxel range [frame_start, frame_end) (both start at 0 for a frame without voxels)."""
    i = wp.tid()
    s = voxel_slot[order[i]]
    key = sorted_keys[i]
    f = key_frame(key)
    centroids[i] = voxel_centroid(sums, counts, s)
    grid[i] = key_cell(key)
    frame[i] = f
    slot[i] = s
    slot_voxel[s] = i
    if i == 0 or key_frame(sorted_keys[i - 1]) != f:
        frame_start[f] = i
    if i == n - 1 or key_frame(sorted_keys[i + 1]) != f:
        frame_end[f] = i + 1


@wp.kernel
def sample_frames(centroids: wp.array(dtype=wp.vec3), frame_start: wp.array(dtype=wp.int32),
                  frame_end: wp.array(dtype=wp.int32), seed: int, samples: wp.array2d(dtype=wp.vec3),
                  sample_count: wp.array(dtype=wp.int32)):
    """samples[f]: the RANSAC scoring set of frame f, all its voxels if they fit, else random ones (with
    replacement); sample_count[f] how many."""
    f, s = wp.tid()
    n = frame_end[f] - frame_start[f]
    m = wp.min(n, samples.shape[1])
    if s == 0:
        sample_count[f] = m
    if s >= m:
        return
    if n <= samples.shape[1]:
        samples[f, s] = centroids[frame_start[f] + s]
    else:
        state = wp.rand_init(seed, s)  # the same stream for every frame: a frame's result ignores its batch
        samples[f, s] = centroids[frame_start[f] + wp.randi(state, 0, n)]


@wp.kernel
def frame_hypotheses(samples: wp.array2d(dtype=wp.vec3), sample_count: wp.array(dtype=wp.int32), seed: int,
                     min_edge: float, planes: wp.array2d(dtype=wp.vec4)):
    """planes[f, h] = plane through three random points of frame f's samples (zero if degenerate or fewer than
    three; planes starts zeroed)."""
    f, h = wp.tid()
    m = sample_count[f]
    if m >= 3:
        # streams after the samples' (sample_frames draws from streams 0..S-1)
        planes[f, h] = triplet_plane(samples[f], m, wp.rand_init(seed, samples.shape[1] + h), min_edge)


@wp.kernel
def score_frame_planes(planes: wp.array2d(dtype=wp.vec4), samples: wp.array2d(dtype=wp.vec3),
                       sample_count: wp.array(dtype=wp.int32), threshold: float, scores: wp.array2d(dtype=wp.int32)):
    """scores[f, h] = frame f's samples within threshold (metres) of plane h (-1 if degenerate), in blocks of
    PLANES_PER_THREAD hypotheses per thread."""
    f, t = wp.tid()
    score_block(planes[f], t * PLANES_PER_THREAD, samples[f], sample_count[f], threshold, scores[f])


@wp.kernel
def best_planes(planes: wp.array2d(dtype=wp.vec4), scores: wp.array2d(dtype=wp.int32), num_hypotheses: int,
                best: wp.array(dtype=wp.vec4)):
    """best[f] = frame f's highest-scoring hypothesis (the first of equals), zero if it has under 3 inliers."""
    f = wp.tid()
    k = int(0)
    top = scores[f, 0]
    h = int(1)
    while h < num_hypotheses:
        if scores[f, h] > top:
            top = scores[f, h]
            k = h
        h += 1
    best[f] = wp.vec4(0.0, 0.0, 0.0, 0.0)
    if top >= 3:
        best[f] = planes[f, k]


@wp.func
def is_plane(q: wp.vec4):
    """Whether q holds a plane (a zero vector stands for none)."""
    return wp.length_sq(wp.vec3(q[0], q[1], q[2])) > 0.0


@wp.kernel
def inlier_moments(centroids: wp.array(dtype=wp.vec3), frame_start: wp.array(dtype=wp.int32),
                   frame_end: wp.array(dtype=wp.int32), best: wp.array(dtype=wp.vec4), threshold: float, lanes: int,
                   moments: wp.array2d(dtype=wp.int64)):
    """moments[f] += count, first and second moments (fixed point, about frame f's first voxel) of frame f's
    voxels within threshold (metres) of plane best[f]; thread (f, r) sums every lanes-th voxel from the r-th."""
    f, r = wp.tid()
    q = best[f]
    if not is_plane(q):
        return
    start = frame_start[f]
    ref = centroids[start]
    n = int(0)
    m1 = wp.vec3d(0.0, 0.0, 0.0)
    m2 = wp.mat33d(0.0)
    i = start + r
    while i < frame_end[f]:
        p = centroids[i]
        if near(q, p, threshold) != 0:
            d = p - ref
            e = wp.vec3d(wp.float64(d[0]), wp.float64(d[1]), wp.float64(d[2]))
            n += 1
            m1 += e
            m2 += wp.outer(e, e)
        i += lanes
    if n == 0:
        return
    wp.atomic_add(moments, f, 0, wp.int64(n))
    for a in range(3):
        wp.atomic_add(moments, f, 1 + a, fixed_point(m1[a]))
    k = int(4)
    for a in range(3):
        for b in range(a, 3):
            wp.atomic_add(moments, f, k, wp.int64(m2[a, b] * wp.float64(MOMENT_POINT)))
            k += 1


@wp.kernel
def refine_planes(centroids: wp.array(dtype=wp.vec3), frame_start: wp.array(dtype=wp.int32),
                  best: wp.array(dtype=wp.vec4), moments: wp.array2d(dtype=wp.int64), planes: wp.array(dtype=wp.vec4)):
    """planes[f] = least-squares plane through best[f]'s inliers (the smallest principal axis of their
    covariance), turned so that the camera (the origin) lies on its positive side."""
    f = wp.tid()
    q = best[f]
    n = moments[f, 0]
    if is_plane(q) and n >= wp.int64(3):
        inv = wp.float64(1.0) / wp.float64(n)
        mean = wp.vec3d(wp.float64(moments[f, 1]), wp.float64(moments[f, 2]), wp.float64(moments[f, 3])) * (
            inv / wp.float64(FIXED_POINT))
        s = inv / wp.float64(MOMENT_POINT)
        cxx = wp.float64(moments[f, 4]) * s - mean[0] * mean[0]
        cxy = wp.float64(moments[f, 5]) * s - mean[0] * mean[1]
        cxz = wp.float64(moments[f, 6]) * s - mean[0] * mean[2]
        cyy = wp.float64(moments[f, 7]) * s - mean[1] * mean[1]
        cyz = wp.float64(moments[f, 8]) * s - mean[1] * mean[2]
        czz = wp.float64(moments[f, 9]) * s - mean[2] * mean[2]
        cov = wp.mat33(float(cxx), float(cxy), float(cxz), float(cxy), float(cyy), float(cyz), float(cxz),
                       float(cyz), float(czz))
        normal = smallest_axis(cov)
        c = centroids[frame_start[f]] + wp.vec3(float(mean[0]), float(mean[1]), float(mean[2]))
        q = wp.vec4(normal[0], normal[1], normal[2], -wp.dot(normal, c))
    if q[3] < 0.0:
        q = -q
    planes[f] = q


@wp.func
def table_axes(normal: wp.vec3):
    """Two in-plane unit axes for a unit normal (as geomdet.plane.plane_basis)."""
    e1 = wp.vec3(-normal[2], 0.0, normal[0])
    if wp.abs(normal[0]) < 0.9:
        e1 = wp.vec3(0.0, normal[2], -normal[1])
    e1 = wp.normalize(e1)
    return e1, wp.cross(normal, e1)


@wp.kernel
def above_planes(centroids: wp.array(dtype=wp.vec3), frame_start: wp.array(dtype=wp.int32),
                 frame_end: wp.array(dtype=wp.int32), planes: wp.array(dtype=wp.vec4), threshold: float,
                 low: float, high: float, lanes: int, keep: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32),
                 inliers: wp.array(dtype=wp.int32), inlier_lo: wp.array(dtype=wp.vec2),
                 inlier_hi: wp.array(dtype=wp.vec2)):
    """keep[i] = 1 for the voxels of frame f that are no inlier of planes[f] and stand low..high metres above
    it, with parent[i] = i to start the union-find; inliers[f] counts the plane's inliers and inlier_lo/hi
    bound them along the table axes (metres). Thread (f, r) takes every lanes-th voxel of frame f from the r-th
    (keep starts at 0, the bounds at +-1e30)."""
    f, r = wp.tid()
    q = planes[f]
    normal = wp.vec3(q[0], q[1], q[2])
    plane = is_plane(q)
    e1, e2 = table_axes(normal)
    count = int(0)
    lo = wp.vec2(1.0e30, 1.0e30)
    hi = wp.vec2(-1.0e30, -1.0e30)
    i = frame_start[f] + r
    while i < frame_end[f]:
        parent[i] = i
        if plane:
            p = centroids[i]
            h = wp.dot(normal, p) + q[3]
            if wp.abs(h) <= threshold:
                count += 1
                t = wp.vec2(wp.dot(e1, p), wp.dot(e2, p))
                lo = wp.min(lo, t)
                hi = wp.max(hi, t)
            elif h > low and h <= high:
                keep[i] = 1
        i += lanes
    if count > 0:
        wp.atomic_add(inliers, f, count)
        wp.atomic_min(inlier_lo, f, lo)
        wp.atomic_max(inlier_hi, f, hi)


@wp.kernel
def accept_planes(inliers: wp.array(dtype=wp.int32), inlier_lo: wp.array(dtype=wp.vec2),
                  inlier_hi: wp.array(dtype=wp.vec2), min_points: int, min_density: float, leaf: float,
                  accepted: wp.array(dtype=wp.int32)):
    """accepted[f] = 1 where frame f's plane is a surface: at least min_points inliers, filling at least
    min_density of their box along the table axes in leaf-sized cells."""
    f = wp.tid()
    span = inlier_hi[f] - inlier_lo[f] + wp.vec2(leaf, leaf)
    n = inliers[f]
    accepted[f] = wp.where(n >= min_points and float(n) * leaf * leaf >= min_density * span[0] * span[1], 1, 0)


@wp.kernel
def link_frame_voxels(grid: wp.array(dtype=wp.vec3i), frame: wp.array(dtype=wp.int32),
                      centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32),
                      keys: wp.array(dtype=wp.int64), slot_voxel: wp.array(dtype=wp.int32),
                      offsets: wp.array(dtype=wp.vec3i), tolerance: float, parent: wp.array(dtype=wp.int32)):
    """Union each kept voxel with the kept voxels of its frame in the half neighbourhood `offsets` whose
    centroids lie within tolerance (metres)."""
    i = wp.tid()
    if keep[i] == 0:
        return
    g = grid[i]
    c = centroids[i]
    k = int(0)
    while k < offsets.shape[0]:
        o = offsets[k]
        s = find_slot(keys, pack_frame_key(frame[i], g[0] + o[0], g[1] + o[1], g[2] + o[2]))
        if s >= 0:
            j = slot_voxel[s]
            if keep[j] != 0 and wp.length(centroids[j] - c) <= tolerance:
                union(parent, i, j)
        k += 1


@wp.kernel
def cluster_stats(keep: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32), frame: wp.array(dtype=wp.int32),
                  slot: wp.array(dtype=wp.int32), centroids: wp.array(dtype=wp.vec3), sums: wp.array2d(dtype=wp.int64),
                  counts: wp.array(dtype=wp.int32), planes: wp.array(dtype=wp.vec4), root: wp.array(dtype=wp.int32),
                  size: wp.array(dtype=wp.int32), pixels: wp.array(dtype=wp.int32),
                  point_sum: wp.array2d(dtype=wp.int64), box_lo: wp.array(dtype=wp.vec3),
                  box_hi: wp.array(dtype=wp.vec3), table_lo: wp.array(dtype=wp.vec3),
                  table_hi: wp.array(dtype=wp.vec3)):
    """Per component (indexed by its root, the smallest voxel index): voxel and pixel counts, the pixels' point
    sum (fixed point), the box of its voxel centroids in the camera frame and in the table frame (in-plane
    axes, height; metres). root[i] = component of kept voxel i, -1 for the others."""
    i = wp.tid()
    if keep[i] == 0:
        root[i] = -1
        return
    r = find_root(parent, i)
    root[i] = r
    s = slot[i]
    p = centroids[i]
    q = planes[frame[i]]
    normal = wp.vec3(q[0], q[1], q[2])
    e1, e2 = table_axes(normal)
    t = wp.vec3(wp.dot(e1, p), wp.dot(e2, p), wp.dot(normal, p) + q[3])
    wp.atomic_add(size, r, 1)
    wp.atomic_add(pixels, r, counts[s])
    for a in range(3):
        wp.atomic_add(point_sum, r, a, sums[s, a])
    wp.atomic_min(box_lo, r, p)
    wp.atomic_max(box_hi, r, p)
    wp.atomic_min(table_lo, r, t)
    wp.atomic_max(table_hi, r, t)


@wp.kernel
def mark_objects(root: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32), frame: wp.array(dtype=wp.int32),
                 accepted: wp.array(dtype=wp.int32), min_size: int, max_size: int, marks: wp.array(dtype=wp.int32)):
    """marks[i] = 1 where voxel i is the root of a component of min_size..max_size voxels on an accepted plane."""
    i = wp.tid()
    marks[i] = wp.where(root[i] == i and size[i] >= min_size and size[i] <= max_size and accepted[frame[i]] != 0,
                        1, 0)


@wp.kernel
def gather_objects(marks: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
                   frame: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32), pixels: wp.array(dtype=wp.int32),
                   point_sum: wp.array2d(dtype=wp.int64), box_lo: wp.array(dtype=wp.vec3),
                   box_hi: wp.array(dtype=wp.vec3), table_lo: wp.array(dtype=wp.vec3),
                   table_hi: wp.array(dtype=wp.vec3), out_frame: wp.array(dtype=wp.int32),
                   out_root: wp.array(dtype=wp.int32), out_size: wp.array(dtype=wp.int32),
                   out_pixels: wp.array(dtype=wp.int32), out_centroid: wp.array(dtype=wp.vec3),
                   out_lo: wp.array(dtype=wp.vec3), out_hi: wp.array(dtype=wp.vec3),
                   out_table: wp.array(dtype=wp.vec3)):
    """Compact the marked components into object k = offsets[root]: frame, root voxel, sizes, centroid of its
    pixels' points (metres), camera-frame box, table-frame spans (in-plane axes) and height above the plane."""
    i = wp.tid()
    if marks[i] == 0:
        return
    k = offsets[i]
    out_frame[k] = frame[i]
    out_root[k] = i
    out_size[k] = size[i]
    out_pixels[k] = pixels[i]
    out_centroid[k] = voxel_centroid(point_sum, pixels, i)  # the mean of the pixels' points, as a voxel's
    out_lo[k] = box_lo[i]
    out_hi[k] = box_hi[i]
    span = table_hi[i] - table_lo[i]
    out_table[k] = wp.vec3(span[0], span[1], table_hi[i][2])
