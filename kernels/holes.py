"""The pinholes of the objects' masks on the device (geomdet.proposals.masks.hole_pixels' rule): 4-connected
components of the unlabelled pixels inside the labelled pixels' bounding window by lock-free union-find (roots
hook onto the smaller pixel index, so the components do not depend on thread order), per component its size,
whether it touches the window's edge, its bordering labels and their farthest depth, and the pixels that fill
it, listed in row-major order by a scan.
"""
import warp as wp

from .components import find_root, union

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.kernel
def label_window(labels: wp.array2d(dtype=wp.uint16), window: wp.array(dtype=wp.int32)):
    """window = [row min, row max, column min, column max] of the labelled pixels (starts at [H, -1, W, -1])."""
    v, u = wp.tid()
    if labels[v, u] != wp.uint16(0):
        wp.atomic_min(window, 0, v)
        wp.atomic_max(window, 1, v)
        wp.atomic_min(window, 2, u)
        wp.atomic_max(window, 3, u)


@wp.func
def in_window(window: wp.array(dtype=wp.int32), v: int, u: int):
    return v >= window[0] and v <= window[1] and u >= window[2] and u <= window[3]


@wp.kernel
def start_holes(labels: wp.array2d(dtype=wp.uint16), window: wp.array(dtype=wp.int32),
                parent: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32), edge: wp.array(dtype=wp.int32),
                label_min: wp.array(dtype=wp.int32), label_max: wp.array(dtype=wp.int32),
                farthest: wp.array(dtype=float)):
    """Per pixel: parent = itself for an unlabelled pixel in the window, -1 otherwise; the per-root records
    zeroed (label_min at 65536: no bordering label)."""
    v, u = wp.tid()
    i = v * labels.shape[1] + u
    parent[i] = wp.where(in_window(window, v, u) and labels[v, u] == wp.uint16(0), i, -1)
    size[i] = 0
    edge[i] = 0
    label_min[i] = 65536
    label_max[i] = 0
    farthest[i] = 0.0


@wp.kernel
def link_holes(labels: wp.array2d(dtype=wp.uint16), parent: wp.array(dtype=wp.int32)):
    """Union each candidate pixel with its right and lower neighbours that are candidates (4-connectivity)."""
    v, u = wp.tid()
    w = labels.shape[1]
    i = v * w + u
    if parent[i] < 0:
        return
    if u + 1 < w and parent[i + 1] >= 0:
        union(parent, i, i + 1)
    if v + 1 < labels.shape[0] and parent[i + w] >= 0:
        union(parent, i, i + w)


@wp.func
def border(labels: wp.array2d(dtype=wp.uint16), depth: wp.array2d(dtype=float), v: int, u: int, r: int,
           label_min: wp.array(dtype=wp.int32), label_max: wp.array(dtype=wp.int32),
           farthest: wp.array(dtype=float)):
    """Record pixel (v, u)'s label, if any, and its depth as bordering root r's component."""
    k = int(labels[v, u])
    if k > 0:
        wp.atomic_min(label_min, r, k)
        wp.atomic_max(label_max, r, k)
        wp.atomic_max(farthest, r, depth[v, u])


@wp.kernel
def measure_holes(labels: wp.array2d(dtype=wp.uint16), depth: wp.array2d(dtype=float),
                  window: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.int32),
                  edge: wp.array(dtype=wp.int32), label_min: wp.array(dtype=wp.int32),
                  label_max: wp.array(dtype=wp.int32), farthest: wp.array(dtype=float)):
    """Per component (at its root): pixel count, whether it touches the window's edge, the smallest and largest
    label of its 4-neighbours and their farthest depth (metres; at least 0). Neighbours are looked at only off
    the window's edge, where a component is open anyway."""
    v, u = wp.tid()
    w = labels.shape[1]
    i = v * w + u
    if parent[i] < 0:
        return
    r = find_root(parent, i)
    wp.atomic_add(size, r, 1)
    if v == window[0] or v == window[1] or u == window[2] or u == window[3]:
        edge[r] = 1
        return
    border(labels, depth, v, u + 1, r, label_min, label_max, farthest)
    border(labels, depth, v, u - 1, r, label_min, label_max, farthest)
    border(labels, depth, v + 1, u, r, label_min, label_max, farthest)
    border(labels, depth, v - 1, u, r, label_min, label_max, farthest)


@wp.kernel
def mark_fill(labels: wp.array2d(dtype=wp.uint16), depth: wp.array2d(dtype=float), parent: wp.array(dtype=wp.int32),
              size: wp.array(dtype=wp.int32), edge: wp.array(dtype=wp.int32), label_min: wp.array(dtype=wp.int32),
              label_max: wp.array(dtype=wp.int32), farthest: wp.array(dtype=float), max_size: wp.float64,
              min_depth: float, max_depth: float, max_behind: wp.float64, fill: wp.array(dtype=wp.int32)):
    """fill = 1 for a pixel that joins its hole's object: its component has at most max_size pixels, is off the
    window's edge and borders exactly one label; the pixel has depth in min_depth..max_depth (and > 0) no more
    than max_behind metres behind the farthest bordering object pixel (float64, as the host compares)."""
    v, u = wp.tid()
    i = v * labels.shape[1] + u
    fill[i] = 0
    if parent[i] < 0:
        return
    r = find_root(parent, i)
    if edge[r] != 0 or wp.float64(size[r]) > max_size or label_max[r] == 0 or label_min[r] != label_max[r]:
        return
    z = depth[v, u]
    if z > 0.0 and z >= min_depth and z <= max_depth and wp.float64(z) <= wp.float64(farthest[r]) + max_behind:
        fill[i] = 1


@wp.kernel
def list_fill(fill: wp.array(dtype=wp.int32), offset: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32),
              label_min: wp.array(dtype=wp.int32), width: int, out: wp.array2d(dtype=wp.int32)):
    """out[offset[i]] = (row, column, label) of each filling pixel i, in row-major order (offset: exclusive
    scan of fill); out[-1, 0] = their count."""
    i = wp.tid()
    if fill[i] != 0:
        k = offset[i]
        out[k, 0] = i // width
        out[k, 1] = i % width
        out[k, 2] = label_min[find_root(parent, i)]
    if i == fill.shape[0] - 1:
        out[out.shape[0] - 1, 0] = offset[i] + fill[i]
