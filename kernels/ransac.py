"""RANSAC plane fitting: hypotheses from random point triplets, all scored in parallel."""
import warp as wp


@wp.func
def triplet_plane(points: wp.array(dtype=wp.vec3), n: int, state: wp.uint32, min_edge: float):
    """Plane through three random points of points[:n] (unit normal n, offset d: n.p + d = 0); zero if
    degenerate (edges or area below min_edge)."""
    a = points[wp.randi(state, 0, n)]
    b = points[wp.randi(state, 0, n)]
    c = points[wp.randi(state, 0, n)]
    normal = wp.cross(b - a, c - a)
    length = wp.length(normal)
    if length < min_edge * min_edge or wp.length(b - a) < min_edge or wp.length(c - a) < min_edge:
        return wp.vec4(0.0, 0.0, 0.0, 0.0)
    normal = normal / length
    return wp.vec4(normal[0], normal[1], normal[2], -wp.dot(normal, a))


@wp.func
def smallest_axis(cov: wp.mat33):
    """Unit eigenvector of the smallest eigenvalue of a covariance: the normal of the least-squares plane."""
    q, e = wp.eig3(cov)
    k = int(0)
    if e[1] < e[k]:
        k = 1
    if e[2] < e[k]:
        k = 2
    return wp.vec3(q[0, k], q[1, k], q[2, k])


PLANES_PER_THREAD = wp.constant(4)  # score_planes scores this many consecutive hypotheses per thread


@wp.func
def near(q: wp.vec4, p: wp.vec3, threshold: float):
    """1 if point p lies within threshold (metres) of plane q, else 0."""
    return wp.where(wp.abs(wp.dot(wp.vec3(q[0], q[1], q[2]), p) + q[3]) <= threshold, 1, 0)


@wp.func
def score(q: wp.vec4, count: int):
    """A plane's score: its inlier count, -1 for a degenerate (zero) hypothesis."""
    return wp.where(wp.length_sq(wp.vec3(q[0], q[1], q[2])) == 0.0, -1, count)


@wp.func
def score_block(planes: wp.array(dtype=wp.vec4), h: int, points: wp.array(dtype=wp.vec3), n: int, threshold: float,
                scores: wp.array(dtype=wp.int32)):
    """scores[h + k] for the PLANES_PER_THREAD hypotheses from h on, against points[:n], loading each point once
    for all of them."""
    q0 = planes[h]
    q1 = planes[h + 1]
    q2 = planes[h + 2]
    q3 = planes[h + 3]
    c0 = int(0)
    c1 = int(0)
    c2 = int(0)
    c3 = int(0)
    i = int(0)
    while i < n:  # while loops: Warp's CPU code runs them faster than run-time-bound for loops
        p = points[i]
        c0 += near(q0, p, threshold)
        c1 += near(q1, p, threshold)
        c2 += near(q2, p, threshold)
        c3 += near(q3, p, threshold)
        i += 1
    scores[h] = score(q0, c0)
    scores[h + 1] = score(q1, c1)
    scores[h + 2] = score(q2, c2)
    scores[h + 3] = score(q3, c3)


@wp.kernel
def score_planes(points: wp.array(dtype=wp.vec3), seed: int, num_hypotheses: int, threshold: float,
                 planes: wp.array(dtype=wp.vec4), scores: wp.array(dtype=wp.int32)):
    """planes[h] = the plane through three random points (zero if degenerate) for h < num_hypotheses, and
    scores[h] = the points within threshold (metres) of it (-1 if degenerate). Each thread draws and scores
    PLANES_PER_THREAD consecutive hypotheses (planes starts zeroed, padded to a multiple)."""
    h = wp.tid() * PLANES_PER_THREAD
    n = points.shape[0]
    for k in range(PLANES_PER_THREAD):
        if h + k < num_hypotheses:
            planes[h + k] = triplet_plane(points, n, wp.rand_init(seed, h + k), threshold)
    score_block(planes, h, points, n, threshold, scores)


wp.set_module_options({"enable_backward": False, "optimization_level": 3})
