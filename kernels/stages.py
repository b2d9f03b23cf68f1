"""The stages after the voxels, on the device buffers of the single-frame path (geomdet.device_stages): the
height band over the support plane, the table's reach, the base candidates, connected components looked up in
the voxel hash table, and per-cluster records (counts, centroid and moment sums, grid boxes, heights, footprint
shares) gathered with atomics, so that the host receives one compact record per cluster.

Sums are fixed point (as the voxel sums), so that records do not depend on the order threads add in.
"""
import warp as wp

from .components import find_root, link_voxel
from .voxel import fixed_point

wp.set_module_options({"enable_backward": False, "optimization_level": 3})

MOMENT_POINT = wp.constant(1.0e9)  # fixed-point units per metre (per square metre) for the first (second) moments


@wp.func
def to_double(p: wp.vec3):
    """A float32 point as float64 (differences of such points are then exact)."""
    return wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))


@wp.func
def on_grid(p: wp.vec3, e1: wp.vec3d, e2: wp.vec3d, origin: wp.vec2d, cell: wp.float64,
            grid: wp.array2d(dtype=wp.uint8)):
    """Whether point p's foot falls on a footprint grid (in-plane axes e1, e2, origin and cell in metres), as
    geomdet.proposals.plane.Footprint.contains decides it (float64 arithmetic)."""
    q = to_double(p)
    i = int(wp.floor((wp.dot(e1, q) - origin[0]) / cell))
    j = int(wp.floor((wp.dot(e2, q) - origin[1]) / cell))
    if i < 0 or j < 0 or i >= grid.shape[0] or j >= grid.shape[1]:
        return False
    return grid[i, j] != wp.uint8(0)


@wp.kernel
def band_voxels(centroids: wp.array(dtype=wp.vec3), in_workspace: wp.array(dtype=wp.int32),
                inliers: wp.array(dtype=wp.int32), normal: wp.vec3, d: float, floor: float, top: float,
                base_floor: float, use_reach: int, e1: wp.vec3d, e2: wp.vec3d, origin: wp.vec2d, cell: wp.float64,
                reach: wp.array2d(dtype=wp.uint8), heights: wp.array(dtype=float), keep: wp.array(dtype=wp.int32),
                base: wp.array(dtype=wp.int32)):
    """Per voxel: height (metres) above the plane n.p + d = 0; keep = in the workspace, not an inlier, height in
    (floor, top] and (with use_reach) over the reach footprint; base = in the workspace, not kept, height in
    (base_floor, floor] (no base where base_floor >= floor)."""
    i = wp.tid()
    p = centroids[i]
    h = p[0] * normal[0] + p[1] * normal[1] + p[2] * normal[2] + d
    heights[i] = h
    k = in_workspace[i] != 0 and inliers[i] == 0 and h > floor and h <= top
    if k and use_reach != 0:
        k = on_grid(p, e1, e2, origin, cell, reach)
    keep[i] = wp.where(k, 1, 0)
    base[i] = wp.where(in_workspace[i] != 0 and not k and h > base_floor and h <= floor, 1, 0)


@wp.kernel
def link_kept(grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32),
              keys: wp.array(dtype=wp.int64), slot_voxel: wp.array(dtype=wp.int32),
              offsets: wp.array(dtype=wp.vec3i), tolerance: float, parent: wp.array(dtype=wp.int32)):
    """Union each kept voxel with its kept neighbours within `offsets` (a half neighbourhood) and `tolerance`
    metres, found in the voxel hash table; launched over every voxel (parent starts as the identity)."""
    i = wp.tid()
    if keep[i] != 0:
        link_voxel(i, grid, centroids, keep, keys, slot_voxel, offsets, tolerance, parent)


@wp.kernel
def label_components(keep: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32),
                     root: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32)):
    """root[i] = the component label (smallest member index) of a kept voxel, -1 otherwise; size[label] counts
    the members (size starts zeroed)."""
    i = wp.tid()
    if keep[i] == 0:
        root[i] = -1
        return
    r = find_root(parent, i)
    root[i] = r
    wp.atomic_add(size, r, 1)


@wp.kernel
def mark_clusters(root: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32), min_voxels: int,
                  max_voxels: int, flag: wp.array(dtype=wp.int32)):
    """flag[i] = 1 where voxel i labels a component of min_voxels..max_voxels members (a cluster)."""
    i = wp.tid()
    s = size[i]
    flag[i] = wp.where(root[i] == i and s >= min_voxels and s <= max_voxels, 1, 0)


@wp.kernel
def count_clusters(flag: wp.array(dtype=wp.int32), offset: wp.array(dtype=wp.int32), n: int,
                   total: wp.array(dtype=wp.int32)):
    """total[0] = the number of clusters (an exclusive scan's last offset plus its last flag)."""
    total[0] = offset[n - 1] + flag[n - 1]


@wp.kernel
def cluster_records(root: wp.array(dtype=wp.int32), flag: wp.array(dtype=wp.int32),
                    offset: wp.array(dtype=wp.int32), centroids: wp.array(dtype=wp.vec3),
                    grid: wp.array(dtype=wp.vec3i), normal: wp.vec3d, d: wp.float64, use_region: int, e1: wp.vec3d,
                    e2: wp.vec3d, on_origin: wp.vec2d, on_cell: wp.float64, on_table: wp.array2d(dtype=wp.uint8),
                    in_origin: wp.vec2d, in_cell: wp.float64, inner: wp.array2d(dtype=wp.uint8),
                    cluster: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
                    counts: wp.array(dtype=wp.int32), sums: wp.array2d(dtype=wp.int64),
                    moments: wp.array2d(dtype=wp.int64), grid_min: wp.array2d(dtype=wp.int32),
                    grid_max: wp.array2d(dtype=wp.int32), top: wp.array(dtype=wp.float64),
                    n_on_table: wp.array(dtype=wp.int32), n_inner: wp.array(dtype=wp.int32)):
    """Per voxel of a cluster k (cluster[i] = k, -1 for the others): add its centroid (fixed point, metres) and
    its first and second moments about the cluster's first voxel (fixed point, rounded: metres, square metres)
    to k's sums, widen k's grid box and top height (metres above the plane n.p + d = 0, in float64 as the host
    measures it), count it on the on-table and inner
    footprints (use_region); first[k] = the cluster's smallest voxel index. The accumulators start at zero
    (boxes and top at their identities)."""
    i = wp.tid()
    r = root[i]
    if r < 0 or flag[r] == 0:
        cluster[i] = -1
        return
    k = offset[r]
    cluster[i] = k
    if i == r:
        first[k] = i
    p = centroids[i]
    q = to_double(p) - to_double(centroids[r])
    wp.atomic_add(counts, k, 1)
    for a in range(3):
        wp.atomic_add(sums, k, a, fixed_point(wp.float64(p[a])))
    for a in range(3):
        wp.atomic_add(moments, k, a, wp.int64(wp.round(q[a] * wp.float64(MOMENT_POINT))))
    m = 3
    for a in range(3):
        for b in range(a, 3):
            wp.atomic_add(moments, k, m, wp.int64(wp.round(q[a] * q[b] * wp.float64(MOMENT_POINT))))
            m += 1
    g = grid[i]
    for a in range(3):
        wp.atomic_min(grid_min, k, a, g[a])
        wp.atomic_max(grid_max, k, a, g[a])
    wp.atomic_max(top, k, wp.dot(normal, to_double(p)) + d)
    if use_region != 0:
        if on_grid(p, e1, e2, on_origin, on_cell, on_table):
            wp.atomic_add(n_on_table, k, 1)
        if on_grid(p, e1, e2, in_origin, in_cell, inner):
            wp.atomic_add(n_inner, k, 1)


@wp.kernel
def cluster_axes(moments: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32), e1: wp.vec3d, e2: wp.vec3d,
                 axis: wp.array(dtype=wp.vec2d)):
    """Per cluster: the major principal axis (unit, in-plane coordinates along e1, e2) of its voxels' feet on the
    plane, from its moment sums (the covariance of the feet is B C B^T for in-plane axes B)."""
    k = wp.tid()
    s = wp.float64(wp.max(counts[k], 1)) * wp.float64(MOMENT_POINT)
    mx = wp.float64(moments[k, 0]) / s
    my = wp.float64(moments[k, 1]) / s
    mz = wp.float64(moments[k, 2]) / s
    c = wp.mat33d(wp.float64(moments[k, 3]) / s - mx * mx, wp.float64(moments[k, 4]) / s - mx * my,
                  wp.float64(moments[k, 5]) / s - mx * mz, wp.float64(moments[k, 4]) / s - mx * my,
                  wp.float64(moments[k, 6]) / s - my * my, wp.float64(moments[k, 7]) / s - my * mz,
                  wp.float64(moments[k, 5]) / s - mx * mz, wp.float64(moments[k, 7]) / s - my * mz,
                  wp.float64(moments[k, 8]) / s - mz * mz)
    c1 = c * e1
    c2 = c * e2
    a = wp.dot(e1, c1)
    b = wp.dot(e1, c2)
    d = wp.dot(e2, c2)
    t = wp.float64(0.5) * wp.atan2(wp.float64(2.0) * b, a - d)
    axis[k] = wp.vec2d(wp.cos(t), wp.sin(t))


@wp.kernel
def cluster_spans(cluster: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
                  centroids: wp.array(dtype=wp.vec3), e1: wp.vec3d, e2: wp.vec3d, axis: wp.array(dtype=wp.vec2d),
                  lo: wp.array2d(dtype=wp.float64), hi: wp.array2d(dtype=wp.float64)):
    """Per voxel of a cluster: widen the cluster's range (metres) of feet along its major and minor axes (lo
    and hi start at +inf / -inf)."""
    i = wp.tid()
    k = cluster[i]
    if k < 0:
        return
    q = to_double(centroids[i]) - to_double(centroids[first[k]])
    u = wp.dot(e1, q)
    v = wp.dot(e2, q)
    ax = axis[k]
    s = ax[0] * u + ax[1] * v
    t = ax[0] * v - ax[1] * u
    wp.atomic_min(lo, k, 0, s)
    wp.atomic_max(hi, k, 0, s)
    wp.atomic_min(lo, k, 1, t)
    wp.atomic_max(hi, k, 1, t)


@wp.kernel
def paint_boxes(boxes: wp.array2d(dtype=wp.int32), region: wp.array2d(dtype=wp.uint8)):
    """region[v, u] = 1 inside each box [u0, u1) x [v0, v1) (pixels); launched over (boxes, image rows)."""
    k, v = wp.tid()
    if v < boxes[k, 2] or v >= boxes[k, 3]:
        return
    u = boxes[k, 0]
    while u < boxes[k, 1]:  # while loops: Warp's CPU code runs them faster than run-time-bound for loops
        region[v, u] = wp.uint8(1)
        u += 1


BIG_CELL = wp.constant(1 << 30)  # grid-box identities (cells): beyond any packed grid coordinate
RECORD_COLUMNS = 27  # pack_records' columns


@wp.kernel
def reset_records(parent: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                  sums: wp.array2d(dtype=wp.int64), moments: wp.array2d(dtype=wp.int64),
                  grid_min: wp.array2d(dtype=wp.int32), grid_max: wp.array2d(dtype=wp.int32),
                  top: wp.array(dtype=wp.float64), n_on_table: wp.array(dtype=wp.int32),
                  n_inner: wp.array(dtype=wp.int32), lo: wp.array2d(dtype=wp.float64),
                  hi: wp.array2d(dtype=wp.float64)):
    """One frame's start for entry i of the reused buffers: parent the identity, sizes and sums zero, boxes,
    top heights and spans at their identities."""
    i = wp.tid()
    parent[i] = i
    size[i] = 0
    counts[i] = 0
    n_on_table[i] = 0
    n_inner[i] = 0
    top[i] = wp.float64(-1.0e30)
    for a in range(3):
        sums[i, a] = wp.int64(0)
        grid_min[i, a] = BIG_CELL
        grid_max[i, a] = -BIG_CELL
    for a in range(9):
        moments[i, a] = wp.int64(0)
    for a in range(2):
        lo[i, a] = wp.float64(1.0e30)
        hi[i, a] = wp.float64(-1.0e30)


@wp.kernel
def pack_records(total: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                 sums: wp.array2d(dtype=wp.int64), moments: wp.array2d(dtype=wp.int64),
                 grid_min: wp.array2d(dtype=wp.int32), grid_max: wp.array2d(dtype=wp.int32),
                 top: wp.array(dtype=wp.float64), n_on_table: wp.array(dtype=wp.int32),
                 n_inner: wp.array(dtype=wp.int32), lo: wp.array2d(dtype=wp.float64),
                 hi: wp.array2d(dtype=wp.float64), packed: wp.array2d(dtype=wp.float64)):
    """The first total[0] cluster records as rows of one float64 table (one download): first voxel, count,
    centroid sums (3), moment sums (9), grid box low and high (3 + 3), top, on-table and inner counts, span
    low and high (2 + 2). The integer sums stay exact (below 2^53)."""
    k = wp.tid()
    if k >= total[0]:
        return
    packed[k, 0] = wp.float64(first[k])
    packed[k, 1] = wp.float64(counts[k])
    for a in range(3):
        packed[k, 2 + a] = wp.float64(sums[k, a])
        packed[k, 14 + a] = wp.float64(grid_min[k, a])
        packed[k, 17 + a] = wp.float64(grid_max[k, a])
    for a in range(9):
        packed[k, 5 + a] = wp.float64(moments[k, a])
    packed[k, 20] = top[k]
    packed[k, 21] = wp.float64(n_on_table[k])
    packed[k, 22] = wp.float64(n_inner[k])
    for a in range(2):
        packed[k, 23 + a] = lo[k, a]
        packed[k, 25 + a] = hi[k, a]


OBJECT_COLUMNS = 14  # pack_objects' columns


@wp.kernel
def reset_objects(counts: wp.array(dtype=wp.int32), sums: wp.array2d(dtype=wp.int64),
                  box3d_min: wp.array(dtype=wp.vec3), box3d_max: wp.array(dtype=wp.vec3),
                  box2d: wp.array2d(dtype=float)):
    """Empty per-object accumulators of geomdet.kernels.objects.object_pixels: no pixels, zero sums, inverted
    3D and image boxes (+-inf), one launch over the objects instead of a fresh array each."""
    k = wp.tid()
    inf = wp.inf
    counts[k] = 0
    for a in range(3):
        sums[k, a] = wp.int64(0)
    box3d_min[k] = wp.vec3(inf, inf, inf)
    box3d_max[k] = wp.vec3(-inf, -inf, -inf)
    box2d[k, 0] = inf
    box2d[k, 1] = inf
    box2d[k, 2] = -inf
    box2d[k, 3] = -inf


@wp.kernel
def pack_objects(counts: wp.array(dtype=wp.int32), sums: wp.array2d(dtype=wp.int64),
                 box3d_min: wp.array(dtype=wp.vec3), box3d_max: wp.array(dtype=wp.vec3),
                 box2d: wp.array2d(dtype=float), packed: wp.array2d(dtype=wp.float64)):
    """Per object one float64 row (one download): pixel count, point sums (3, fixed point: exact below 2^53),
    3D box low and high (3 + 3) and image box (4), the float32 values exact in float64."""
    k = wp.tid()
    packed[k, 0] = wp.float64(counts[k])
    for a in range(3):
        packed[k, 1 + a] = wp.float64(sums[k, a])
        packed[k, 4 + a] = wp.float64(box3d_min[k][a])
        packed[k, 7 + a] = wp.float64(box3d_max[k][a])
    for a in range(4):
        packed[k, 10 + a] = wp.float64(box2d[k, a])
