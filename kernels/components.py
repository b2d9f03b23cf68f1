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
    attempt = int(0)
    while attempt < parent.shape[0]:  # while loops: Warp's CPU code runs them faster than for loops
        ra = find_root(parent, a)
        rb = find_root(parent, b)
        if ra == rb:
            break
        hi = wp.max(ra, rb)
        lo = wp.min(ra, rb)
        if wp.atomic_cas(parent, hi, hi, lo) == hi:
            break
        attempt += 1


@wp.func
def link_voxel(i: int, grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3),
               keep: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64), slot_voxel: wp.array(dtype=wp.int32),
               offsets: wp.array(dtype=wp.vec3i), tolerance: float, parent: wp.array(dtype=wp.int32)):
    """Union voxel i with its kept neighbours within `offsets` (a half neighbourhood: every pair is visited once)
    and `tolerance` metres, found in the voxel hash table."""
    g = grid[i]
    c = centroids[i]
    k = int(0)
    while k < offsets.shape[0]:
        o = offsets[k]
        slot = find_slot(keys, pack_key(g[0] + o[0], g[1] + o[1], g[2] + o[2]))
        if slot >= 0:
            j = slot_voxel[slot]
            if keep[j] != 0 and wp.length(centroids[j] - c) <= tolerance:
                union(parent, i, j)
        k += 1


@wp.kernel
def link_neighbours(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i),
                    centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32),
                    keys: wp.array(dtype=wp.int64), slot_voxel: wp.array(dtype=wp.int32),
                    offsets: wp.array(dtype=wp.vec3i), tolerance: float, parent: wp.array(dtype=wp.int32)):
    """Union each kept voxel (listed in index; parent starts as the identity) with its kept neighbours."""
    link_voxel(index[wp.tid()], grid, centroids, keep, keys, slot_voxel, offsets, tolerance, parent)


@wp.kernel
def flatten_roots(index: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32), root: wp.array(dtype=wp.int32)):
    """root[i] = component label (its smallest member's index) of each kept voxel i listed in index (root starts
    at -1 for the dropped voxels)."""
    i = index[wp.tid()]
    root[i] = find_root(parent, i)


@wp.kernel
def scatter_dense(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), origin: wp.vec3i,
                  dense: wp.array3d(dtype=wp.int32)):
    """dense[cell - origin] = index of the kept voxel in that cell, for the kept voxels listed in index (dense
    starts at -1)."""
    i = index[wp.tid()]
    g = grid[i] - origin
    dense[g[0], g[1], g[2]] = i


@wp.func
def window_lo(g: wp.vec3i, reach: int):
    """Lowest dense cell within `reach` cells of cell g, clamped to the grid."""
    return wp.max(g - wp.vec3i(reach, reach, reach), wp.vec3i(0, 0, 0))


@wp.func
def window_hi(dense: wp.array3d(dtype=wp.int32), g: wp.vec3i, reach: int):
    """Highest dense cell within `reach` cells of cell g, clamped to the grid."""
    return wp.min(g + wp.vec3i(reach, reach, reach),
                  wp.vec3i(dense.shape[0] - 1, dense.shape[1] - 1, dense.shape[2] - 1))


@wp.kernel
def link_neighbours_dense(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i),
                          centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32), origin: wp.vec3i,
                          dense: wp.array3d(dtype=wp.int32), reach: int, tolerance: float,
                          parent: wp.array(dtype=wp.int32)):
    """link_neighbours on a dense grid (over the kept voxels' bounding box) instead of the hash table: the half
    neighbourhood is the cells within `reach` that follow the voxel's own in (x, y, z) order."""
    i = index[wp.tid()]
    g = grid[i] - origin
    c = centroids[i]
    lo = window_lo(g, reach)
    hi = window_hi(dense, g, reach)
    x = g[0]
    while x <= hi[0]:
        y = wp.where(x == g[0], g[1], lo[1])
        while y <= hi[1]:
            z = wp.where(x == g[0] and y == g[1], g[2] + 1, lo[2])
            while z <= hi[2]:
                j = dense[x, y, z]
                if j >= 0 and keep[j] != 0 and wp.length(centroids[j] - c) <= tolerance:
                    union(parent, i, j)
                z += 1
            y += 1
        x += 1


@wp.kernel
def link_all_neighbours_dense(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i),
                              centroids: wp.array(dtype=wp.vec3), keep: wp.array(dtype=wp.int32), origin: wp.vec3i,
                              dense: wp.array3d(dtype=wp.int32), reach: int, tolerance: float,
                              parent: wp.array(dtype=wp.int32)):
    """link_neighbours_dense over the whole neighbourhood (every cell within `reach`): for a few voxels listed in
    index joined to components already in parent (each tree rooted at its smallest member)."""
    i = index[wp.tid()]
    g = grid[i] - origin
    c = centroids[i]
    lo = window_lo(g, reach)
    hi = window_hi(dense, g, reach)
    x = lo[0]
    while x <= hi[0]:
        y = lo[1]
        while y <= hi[1]:
            z = lo[2]
            while z <= hi[2]:
                j = dense[x, y, z]
                if j >= 0 and j != i and keep[j] != 0 and wp.length(centroids[j] - c) <= tolerance:
                    union(parent, i, j)
                z += 1
            y += 1
        x += 1


@wp.kernel
def grow_labels(index: wp.array(dtype=wp.int32), grid: wp.array(dtype=wp.vec3i), centroids: wp.array(dtype=wp.vec3),
                cluster: wp.array(dtype=wp.int32), origin: wp.vec3i, dense: wp.array3d(dtype=wp.int32), reach: int,
                label_in: wp.array(dtype=wp.int32), label_out: wp.array(dtype=wp.int32)):
    """One step of growing piece labels into unlabelled (-1) voxels of the same cluster: each voxel listed in
    index (those of a cluster unlabelled before the first step; label_out equals label_in at all others) takes
    the label of its nearest labelled neighbour within `reach` cells."""
    i = index[wp.tid()]
    label_out[i] = label_in[i]
    if label_in[i] >= 0:
        return
    g = grid[i] - origin
    c = centroids[i]
    best = float(1.0e30)
    lo = window_lo(g, reach)
    hi = window_hi(dense, g, reach)
    x = lo[0]
    while x <= hi[0]:
        y = lo[1]
        while y <= hi[1]:
            z = lo[2]
            while z <= hi[2]:
                j = dense[x, y, z]
                if j >= 0 and label_in[j] >= 0 and cluster[j] == cluster[i]:
                    d = wp.length(centroids[j] - c)
                    if d < best:
                        best = d
                        label_out[i] = label_in[j]
                z += 1
            y += 1
        x += 1
