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


@wp.kernel
def score_planes(planes: wp.array(dtype=wp.vec4), points: wp.array(dtype=wp.vec3), threshold: float,
                 scores: wp.array(dtype=wp.int32)):
    """scores[h] = number of points within threshold (metres) of plane h; -1 for a degenerate hypothesis."""
    h = wp.tid()
    q = planes[h]
    normal = wp.vec3(q[0], q[1], q[2])
    if wp.length_sq(normal) == 0.0:
        scores[h] = -1
        return
    count = int(0)
    for i in range(points.shape[0]):
        if wp.abs(wp.dot(normal, points[i]) + q[3]) <= threshold:
            count += 1
    scores[h] = count


wp.set_module_options({"enable_backward": False, "optimization_level": 3})
