"""Connected components over occupied voxels: lock-free union-find on the voxel hash.

Two kept voxels are connected when their grid cells are within `reach` cells of each other and their
centroids within the cluster tolerance. Roots always hook onto the smaller index, so every component
ends labelled by its smallest voxel index, whatever order threads run in.
"""
import warp as wp

from .voxel import find_slot, pack_key

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.func
def find_root(parent: wp.array(dtype=wp.int32), x: int):
    """Root of x's tree, halving the path on the way (any ancestor is a valid parent, so racing threads agree)."""
    r = x
    p = parent[r]
    while p != r:
        g = parent[p]
        parent[r] = g
        r = p
        p = g
    return r


@wp.func
def union(parent: wp.array(dtype=wp.int32), a: int, b: int):
    """Merge the trees of a and b, hooking the larger root under the smaller; a lost race re-reads both roots."""
    for _attempt in range(parent.shape[0]):
        ra = find_root(parent, a)
        rb = find_root(parent, b)
        if ra == rb:
            break
        hi = wp.max(ra, rb)
        lo = wp.min(ra, rb)
        if wp.atomic_cas(parent, hi, hi, lo) == hi:
            break


@wp.kernel
def init_parents(keep: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32)):
    """Every voxel starts as its own component (dropped voxels stay singletons and are ignored)."""
    i = wp.tid()
    parent[i] = i


@wp.kernel
def link_neighbours(grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32),
                    keys: wp.array(dtype=wp.int64), slot_voxel: wp.array(dtype=wp.int32),
                    offsets: wp.array(dtype=wp.vec3i), tolerance: float, parent: wp.array(dtype=wp.int32)):
    """Union each kept voxel with its kept neighbours (half neighbourhood: every pair is visited once)."""
    i = wp.tid()
    if keep[i] == 0:
        return
    g = grid[i]
    c = centroids[i]
    for k in range(offsets.shape[0]):
        o = offsets[k]
        slot = find_slot(keys, pack_key(g[0] + o[0], g[1] + o[1], g[2] + o[2]))
        if slot >= 0:
            j = slot_voxel[slot]
            if keep[j] != 0 and wp.length(centroids[j] - c) <= tolerance:
                union(parent, i, j)


@wp.kernel
def flatten_roots(parent: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32), root: wp.array(dtype=wp.int32)):
    """root[i] = component label of kept voxel i (its smallest member's index); -1 for dropped voxels."""
    i = wp.tid()
    root[i] = wp.where(keep[i] != 0, find_root(parent, i), -1)


@wp.kernel
def scatter_dense(grid: wp.array(dtype=wp.vec3i), keep: wp.array(dtype=wp.int32), origin: wp.vec3i,
                  dense: wp.array3d(dtype=wp.int32)):
    """dense[cell - origin] = index of the kept voxel in that cell (dense starts at -1)."""
    i = wp.tid()
    if keep[i] != 0:
        g = grid[i] - origin
        dense[g[0], g[1], g[2]] = i


@wp.func
def dense_at(dense: wp.array3d(dtype=wp.int32), n: wp.vec3i):
    """Voxel index in dense cell n, -1 outside the grid or empty."""
    if n[0] < 0 or n[1] < 0 or n[2] < 0 or n[0] >= dense.shape[0] or n[1] >= dense.shape[1] or n[2] >= dense.shape[2]:
        return -1
    return dense[n[0], n[1], n[2]]


@wp.kernel
def link_neighbours_dense(grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3),
                          keep: wp.array(dtype=wp.int32), origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32),
                          offsets: wp.array(dtype=wp.vec3i), tolerance: float, parent: wp.array(dtype=wp.int32)):
    """link_neighbours on a dense grid (over the kept voxels' bounding box) instead of the hash table."""
    i = wp.tid()
    if keep[i] == 0:
        return
    g = grid[i] - origin
    c = centroids[i]
    for k in range(offsets.shape[0]):
        j = dense_at(dense, g + offsets[k])
        if j >= 0 and keep[j] != 0 and wp.length(centroids[j] - c) <= tolerance:
            union(parent, i, j)


@wp.kernel
def grow_labels(grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3), cluster: wp.array(dtype=wp.int32),
                origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), reach: int, label_in: wp.array(dtype=wp.int32),
                label_out: wp.array(dtype=wp.int32)):
    """One step of growing piece labels into unlabelled (-1) voxels of the same cluster: each takes the label of
    its nearest labelled neighbour within `reach` cells."""
    i = wp.tid()
    label_out[i] = label_in[i]
    if cluster[i] < 0 or label_in[i] >= 0:
        return
    g = grid[i] - origin
    c = centroids[i]
    best = float(1.0e30)
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            for dz in range(-reach, reach + 1):
                j = dense_at(dense, g + wp.vec3i(dx, dy, dz))
                if j >= 0 and label_in[j] >= 0 and cluster[j] == cluster[i]:
                    d = wp.length(centroids[j] - c)
                    if d < best:
                        best = d
                        label_out[i] = label_in[j]
