"""RANSAC plane fitting: hypotheses from random point triplets, all scored in parallel."""
import warp as wp


@wp.kernel
def plane_hypotheses(points: wp.array(dtype=wp.vec3), seed: int, min_edge: float, planes: wp.array(dtype=wp.vec4)):
    """planes[h] = plane through three random points (unit normal n, offset d: n.p + d = 0); zero if degenerate."""
    h = wp.tid()
    state = wp.rand_init(seed, h)
    n = points.shape[0]
    a = points[wp.randi(state, 0, n)]
    b = points[wp.randi(state, 0, n)]
    c = points[wp.randi(state, 0, n)]
    normal = wp.cross(b - a, c - a)
    length = wp.length(normal)
    if length < min_edge * min_edge or wp.length(b - a) < min_edge or wp.length(c - a) < min_edge:
        planes[h] = wp.vec4(0.0, 0.0, 0.0, 0.0)
        return
    normal = normal / length
    planes[h] = wp.vec4(normal[0], normal[1], normal[2], -wp.dot(normal, a))


PLANES_PER_THREAD = wp.constant(4)  # score_planes scores this many consecutive hypotheses per thread


@wp.func
def near(q: wp.vec4, p: wp.vec3, threshold: float):
    """1 if point p lies within threshold (metres) of plane q, else 0."""
    return wp.where(wp.abs(wp.dot(wp.vec3(q[0], q[1], q[2]), p) + q[3]) <= threshold, 1, 0)


@wp.func
def score(q: wp.vec4, count: int):
    """A plane's score: its inlier count, -1 for a degenerate (zero) hypothesis."""
    return wp.where(wp.length_sq(wp.vec3(q[0], q[1], q[2])) == 0.0, -1, count)


@wp.kernel
def score_planes(planes: wp.array(dtype=wp.vec4), points: wp.array(dtype=wp.vec3), threshold: float,
                 scores: wp.array(dtype=wp.int32)):
    """scores[h] = number of points within threshold (metres) of plane h; -1 for a degenerate hypothesis. Each
    thread scores PLANES_PER_THREAD consecutive hypotheses (planes is padded with zeros to a multiple), loading
    each point once for all of them."""
    h = wp.tid() * PLANES_PER_THREAD
    q0 = planes[h]
    q1 = planes[h + 1]
    q2 = planes[h + 2]
    q3 = planes[h + 3]
    c0 = int(0)
    c1 = int(0)
    c2 = int(0)
    c3 = int(0)
    for i in range(points.shape[0]):
        p = points[i]
        c0 += near(q0, p, threshold)
        c1 += near(q1, p, threshold)
        c2 += near(q2, p, threshold)
        c3 += near(q3, p, threshold)
    scores[h] = score(q0, c0)
    scores[h + 1] = score(q1, c1)
    scores[h + 2] = score(q2, c2)
    scores[h + 3] = score(q3, c3)


wp.set_module_options({"enable_backward": False, "optimization_level": 3})
