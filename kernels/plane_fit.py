"""The RANSAC winner's least-squares refinement on the device, in one launch of one thread block: its inliers,
their sums, a float64 3x3 eigensolve and the next inliers, repeated until the inliers stop changing (as
geomdet.proposals.plane.refine_plane does on the host), so that the host waits once per plane.

Every thread of the block strides over the points; the sums are reduced across the block by tiles (a fixed
order for a given block size: the result does not depend on thread timing) and every thread then solves the
same 3x3 system, so that all threads agree on the plane and on when to stop.
"""
import warp as wp

wp.set_module_options({"enable_backward": False, "optimization_level": 3})

BLOCK = 256  # threads of the refinement's one block on a GPU (Warp runs a tile block on one thread on the CPU)
JACOBI_SWEEPS = wp.constant(10)  # cyclic Jacobi sweeps of the 3x3 eigensolve: converged to float64 after ~5

sums10 = wp.types.vector(length=10, dtype=wp.float64)  # count, sum of (p - ref), upper triangle of its moments


@wp.func
def rotate(a: wp.mat33d, v: wp.mat33d, p: int, q: int):
    """One Jacobi rotation annihilating a[p, q] (p < q) of a symmetric matrix; returns (a', v')."""
    apq = a[p, q]
    if apq == wp.float64(0.0):
        return a, v
    theta = (a[q, q] - a[p, p]) / (wp.float64(2.0) * apq)
    t = wp.float64(1.0) / (wp.abs(theta) + wp.sqrt(theta * theta + wp.float64(1.0)))
    if theta < wp.float64(0.0):
        t = -t
    c = wp.float64(1.0) / wp.sqrt(t * t + wp.float64(1.0))
    s = t * c
    j = wp.identity(n=3, dtype=wp.float64)
    j[p, p] = c
    j[q, q] = c
    j[p, q] = s
    j[q, p] = -s
    return wp.transpose(j) * a * j, v * j


@wp.func
def smallest_eigenvector(a: wp.mat33d):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 float64 matrix (cyclic Jacobi)."""
    v = wp.identity(n=3, dtype=wp.float64)
    for _sweep in range(JACOBI_SWEEPS):
        a, v = rotate(a, v, 0, 1)
        a, v = rotate(a, v, 0, 2)
        a, v = rotate(a, v, 1, 2)
    k = int(0)
    if a[1, 1] < a[k, k]:
        k = 1
    if a[2, 2] < a[k, k]:
        k = 2
    n = wp.vec3d(v[0, k], v[1, k], v[2, k])
    return n / wp.length(n)


@wp.func
def point_sums(p: wp.vec3, ref: wp.vec3d):
    """A point's contribution to the sums: 1, p - ref and the upper triangle of (p - ref)(p - ref)^T."""
    x = wp.float64(p[0]) - ref[0]
    y = wp.float64(p[1]) - ref[1]
    z = wp.float64(p[2]) - ref[2]
    return sums10(wp.float64(1.0), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z)


@wp.func
def is_inlier(p: wp.vec3, normal: wp.vec3d, d: wp.float64, threshold: float):
    """|n.p + d| <= threshold in float32, as the host tests it (normal and offset rounded to float32)."""
    n = wp.vec3(float(normal[0]), float(normal[1]), float(normal[2]))
    return wp.abs(p[0] * n[0] + p[1] * n[1] + p[2] * n[2] + float(d)) <= threshold


@wp.func
def mark_inliers(points: wp.array(dtype=wp.vec3), active: wp.array(dtype=wp.int32),
                 inliers: wp.array(dtype=wp.int32), previous: wp.array(dtype=wp.int32), lane: int, lanes: int,
                 normal: wp.vec3d, d: wp.float64, threshold: float, ref: wp.vec3d):
    """This lane's points: inliers (active points within threshold of the plane) written, their earlier flags
    kept in previous, and the lane's sums over them and its count of changed flags (the returned pair)."""
    acc = sums10()
    changed = int(0)
    i = lane
    while i < points.shape[0]:
        now = int(0)
        if active[i] != 0 and is_inlier(points[i], normal, d, threshold):
            now = 1
            acc = acc + point_sums(points[i], ref)
        was = inliers[i]
        if now != was:
            changed += 1
        previous[i] = was
        inliers[i] = now
        i += lanes
    return acc, changed


@wp.func
def lstsq_plane(s: sums10, ref: wp.vec3d):
    """The least-squares plane (unit normal, offset; metres) of the points whose sums are s."""
    m = s[0]
    mx = s[1] / m
    my = s[2] / m
    mz = s[3] / m
    cov = wp.mat33d(s[4] - m * mx * mx, s[5] - m * mx * my, s[6] - m * mx * mz,
                    s[5] - m * mx * my, s[7] - m * my * my, s[8] - m * my * mz,
                    s[6] - m * mx * mz, s[8] - m * my * mz, s[9] - m * mz * mz)
    n = smallest_eigenvector(cov)
    c = ref + wp.vec3d(mx, my, mz)
    return n, -wp.dot(n, c)


@wp.kernel
def refine_plane(points: wp.array(dtype=wp.vec3), active: wp.array(dtype=wp.int32),
                 planes: wp.array(dtype=wp.vec4), scores: wp.array(dtype=wp.int32), num_hypotheses: int,
                 threshold: float, iterations: int, ref: wp.vec3d, inliers: wp.array(dtype=wp.int32),
                 previous: wp.array(dtype=wp.int32), result: wp.array(dtype=wp.float64)):
    """The best hypothesis (highest score, the first of equals; none below 3: result[4] = 0) refined by least
    squares on its inliers among the active points until they stop changing, at most `iterations` times.
    inliers: the final inlier flags (any values on entry); previous: the flags the last plane was fitted to
    (after at least one step); result: normal (3), offset, 1 if a plane was found, the inlier count, the
    refinements run, 1 if the inliers stopped changing, and the hypothesis (4). ref (metres): a point near the
    data (the sums are taken relative to it)."""
    _block, lane = wp.tid()
    lanes = wp.block_dim()
    best = int(-1)
    top = int(2)
    h = int(0)
    while h < num_hypotheses:  # while loops: Warp's CPU code runs them faster than run-time-bound for loops
        if scores[h] > top:
            best = h
            top = scores[h]
        h += 1
    if best < 0:
        if lane == 0:
            result[4] = wp.float64(0.0)
        return
    q = planes[best]
    normal = wp.vec3d(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2]))
    d = wp.float64(q[3])
    acc, changed = mark_inliers(points, active, inliers, previous, lane, lanes, normal, d, threshold, ref)
    total = wp.tile_extract(wp.tile_sum(wp.tile(acc, preserve_type=True)), 0)
    runs = int(0)
    converged = int(0)
    while runs < iterations:
        if total[0] < wp.float64(3.0):
            break
        normal, d = lstsq_plane(total, ref)
        runs += 1
        acc, changed = mark_inliers(points, active, inliers, previous, lane, lanes, normal, d, threshold, ref)
        total = wp.tile_extract(wp.tile_sum(wp.tile(acc, preserve_type=True)), 0)
        if wp.tile_extract(wp.tile_sum(wp.tile(changed)), 0) == 0:
            converged = 1
            break
    if lane == 0:
        result[0] = normal[0]
        result[1] = normal[1]
        result[2] = normal[2]
        result[3] = d
        result[4] = wp.float64(1.0)
        result[5] = total[0]
        result[6] = wp.float64(runs)
        result[7] = wp.float64(converged)
        for k in range(4):
            result[8 + k] = wp.float64(q[k])
