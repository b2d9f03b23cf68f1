"""Deprojection and voxel-hash downsampling of a depth image.

Voxels live in an open-addressing hash table keyed by their packed grid coordinate; every valid pixel adds
its point to its voxel with atomics, so one launch builds the whole downsampled cloud. Sums are kept in
fixed point (0.1 micrometre), each pixel's point converted on its own, so that the result depends neither on
the order threads add in nor on how pixels are split into runs (one row a thread on the CPU, 16 pixels on
CUDA): every device gives the same centroids to the bit.

Voxels are listed in one canonical order on every device, whatever the table's size: that of each voxel's
first pixel in raster order (v * W + u). The insertion records it twice: the insertion rank of each slot
(that order where threads run in turn, as on Warp's CPU device) and the smallest raster index of its pixels
(an atomic min: that order once sorted, where threads race for slots, as on CUDA).
"""
import warp as wp

EMPTY = wp.constant(wp.int64(-1))
KEY_OFFSET = wp.constant(wp.int64(1 << 20))  # grid coordinates are packed as 21-bit fields, offset to be >= 0
KEY_MASK = wp.constant(wp.int64((1 << 21) - 1))
FIXED_POINT = wp.constant(1.0e7)  # fixed-point units per metre for the centroid sums
# Longest probe run of an insertion. At the table's half load runs stay a few slots long; a frame with more
# voxels than the table holds gives up here (counted as overflow, so the table grows) instead of probing the
# whole full table for every pixel (O(pixels x slots): seconds for one 640x480 frame of noise).
MAX_PROBES = wp.constant(256)
NO_PIXEL = wp.constant(2147483647)  # first pixel of an empty slot: after every raster index


@wp.func
def deproject_pixel(u: int, v: int, z: float, inv_fx: float, inv_fy: float, cx: float, cy: float):
    """Pixel (u, v) at depth z (metres) -> point in the depth-camera frame (metres); focal lengths given inverted."""
    return wp.vec3((float(u) - cx) * z * inv_fx, (float(v) - cy) * z * inv_fy, z)


@wp.func
def pack_key(ix: int, iy: int, iz: int):
    """Grid coordinate -> 63-bit hash key."""
    return ((wp.int64(ix) + KEY_OFFSET) << wp.int64(42)) | ((wp.int64(iy) + KEY_OFFSET) << wp.int64(21)) | (
        wp.int64(iz) + KEY_OFFSET)


@wp.func
def unpack_key(key: wp.int64):
    """63-bit hash key -> grid coordinate."""
    return wp.vec3i(int((key >> wp.int64(42)) - KEY_OFFSET), int(((key >> wp.int64(21)) & KEY_MASK) - KEY_OFFSET),
                    int((key & KEY_MASK) - KEY_OFFSET))


@wp.func
def hash_slot(key: wp.int64, mask: int):
    """First probe slot of a key (multiplicative hashing of its 64 bits)."""
    h = wp.uint64(key) * wp.uint64(11400714819323198485)
    return int(h >> wp.uint64(40)) & mask


@wp.func
def find_slot(keys: wp.array(dtype=wp.int64), key: wp.int64):
    """Slot holding key, or -1 when the key is absent."""
    mask = keys.shape[0] - 1
    slot = hash_slot(key, mask)
    probe = int(0)
    while probe < keys.shape[0]:  # a while loop: Warp's CPU code runs it several times faster than a for loop
        k = keys[slot]
        if k == key:
            return slot
        if k == EMPTY:
            return -1
        slot = (slot + 1) & mask
        probe += 1
    return -1


@wp.kernel
def deproject(depth: wp.array2d(dtype=float), inv_fx: float, inv_fy: float, cx: float, cy: float,
              points: wp.array2d(dtype=wp.vec3)):
    """points[v, u] = deprojected pixel (metres); invalid pixels (0, NaN) give z = 0."""
    v, u = wp.tid()
    z = depth[v, u]
    if z > 0.0:
        points[v, u] = deproject_pixel(u, v, z, inv_fx, inv_fy, cx, cy)
    else:
        points[v, u] = wp.vec3(0.0, 0.0, 0.0)


@wp.func
def insert_key_ranked(keys: wp.array(dtype=wp.int64), key: wp.int64, n_keys: wp.array(dtype=wp.int32)):
    """Slot of key, inserting it if new (n_keys[0] counts insertions), and the key's insertion rank (n_keys[0]
    before it; -1 where the key was there already); slot -1 and n_keys[1] += 1 when the table is full.
    Past 7/8 load the table is full: such a pass must grow the table and run again whatever this call
    returns (geomdet.proposals.voxels.VoxelTable.fill), so it gives up at once instead of probing."""
    if n_keys[0] >= keys.shape[0] - keys.shape[0] / 8:
        wp.atomic_add(n_keys, 1, 1)
        return -1, -1
    mask = keys.shape[0] - 1
    slot = hash_slot(key, mask)
    probes = wp.min(keys.shape[0], MAX_PROBES)
    probe = int(0)
    while probe < probes:
        prev = wp.atomic_cas(keys, slot, EMPTY, key)
        if prev == EMPTY:
            return slot, wp.atomic_add(n_keys, 0, 1)
        if prev == key:
            return slot, -1
        slot = (slot + 1) & mask
        probe += 1
    wp.atomic_add(n_keys, 1, 1)
    return -1, -1


@wp.func
def insert_key(keys: wp.array(dtype=wp.int64), key: wp.int64, n_keys: wp.array(dtype=wp.int32)):
    """Slot of key, inserting it if new (insert_key_ranked without the rank)."""
    slot, _rank = insert_key_ranked(keys, key, n_keys)
    return slot


@wp.func
def fixed_point(x: wp.float64):
    """Metres -> fixed-point units (truncated toward zero; the bias is below 1e-7 m)."""
    return wp.int64(x * wp.float64(FIXED_POINT))


@wp.func
def cell(x: float):
    """floor(x) as an int, without a libm call."""
    i = int(x)
    if float(i) > x:
        i -= 1
    return i


@wp.func
def flush_voxel(sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32), slot: int,
                sx: wp.float64, sy: wp.float64, sz: wp.float64, n: int):
    """Add a run's partial sums (metres) to its voxel, in fixed point."""
    wp.atomic_add(sums, slot, 0, fixed_point(sx))
    wp.atomic_add(sums, slot, 1, fixed_point(sy))
    wp.atomic_add(sums, slot, 2, fixed_point(sz))
    wp.atomic_add(counts, slot, n)


@wp.func
def flush_fixed(sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32), slot: int,
                sx: wp.int64, sy: wp.int64, sz: wp.int64, n: int):
    """Add a run's fixed-point sums (one conversion a pixel) and pixel count to its voxel."""
    wp.atomic_add(sums, slot, 0, sx)
    wp.atomic_add(sums, slot, 1, sy)
    wp.atomic_add(sums, slot, 2, sz)
    wp.atomic_add(counts, slot, n)


@wp.kernel
def hash_pixels(depth: wp.array2d(dtype=float), inv_fx: float, inv_fy: float, cx: float, cy: float,
                inv_leaf: float, min_depth: float, max_depth: float, stride: int, run: int,
                keys: wp.array(dtype=wp.int64), sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32),
                n_keys: wp.array(dtype=wp.int32), pixel_slot: wp.array2d(dtype=wp.int32),
                slot_rank: wp.array(dtype=wp.int32), first_pixel: wp.array(dtype=wp.int32), track_first: int):
    """Insert every valid pixel's point into its voxel: key, fixed-point coordinate sums and pixel count, the
    slot's insertion rank and, with track_first (where threads race), the smallest raster index (v * W + u) of
    its pixels (pre-fill with NO_PIXEL).

    Each thread walks a run of `run` pixels along a row, where neighbours mostly share a voxel, and adds to
    the table only when the voxel changes. Pixels off the stride grid are left untouched (pre-fill with -1).
    """
    t = wp.tid()
    width = depth.shape[1]
    runs_per_row = (width + run - 1) / run
    v = t / runs_per_row
    u0 = (t - v * runs_per_row) * run
    u1 = wp.min(u0 + run, width)
    if (v % stride) != 0:
        return
    cur_key = EMPTY
    cur_slot = int(-1)
    sx = wp.int64(0)
    sy = wp.int64(0)
    sz = wp.int64(0)
    n = int(0)
    u = (u0 + stride - 1) / stride * stride  # the stride grid, wherever the run starts
    while u < u1:  # a while loop: Warp's CPU code runs it several times faster than a for loop
        slot_out = int(-1)
        z = depth[v, u]
        if z >= min_depth and z <= max_depth:
            p = deproject_pixel(u, v, z, inv_fx, inv_fy, cx, cy)
            key = pack_key(cell(p[0] * inv_leaf), cell(p[1] * inv_leaf), cell(p[2] * inv_leaf))
            if key != cur_key:
                if n > 0:
                    flush_fixed(sums, counts, cur_slot, sx, sy, sz, n)
                cur_key = key
                cur_slot, rank = insert_key_ranked(keys, key, n_keys)
                if rank >= 0:
                    slot_rank[cur_slot] = rank
                if track_first != 0 and cur_slot >= 0:
                    wp.atomic_min(first_pixel, cur_slot, v * width + u)
                sx = wp.int64(0)
                sy = wp.int64(0)
                sz = wp.int64(0)
                n = 0
            if cur_slot >= 0:
                sx += fixed_point(wp.float64(p[0]))
                sy += fixed_point(wp.float64(p[1]))
                sz += fixed_point(wp.float64(p[2]))
                n += 1
                slot_out = cur_slot
        pixel_slot[v, u] = slot_out
        u += stride
    if n > 0:
        flush_fixed(sums, counts, cur_slot, sx, sy, sz, n)


@wp.kernel
def mark_occupied(keys: wp.array(dtype=wp.int64), occupied: wp.array(dtype=wp.int32)):
    """occupied[slot] = 1 where the slot holds a voxel."""
    s = wp.tid()
    occupied[s] = wp.where(keys[s] != EMPTY, 1, 0)


@wp.kernel
def iota(values: wp.array(dtype=wp.int32)):
    """values[i] = i."""
    i = wp.tid()
    values[i] = i


@wp.kernel
def gather_voxels(keys: wp.array(dtype=wp.int64), offsets: wp.array(dtype=wp.int32),
                  voxel_keys: wp.array(dtype=wp.int64), voxel_slot: wp.array(dtype=wp.int32)):
    """Compact the occupied slots into a dense voxel list (slot order)."""
    s = wp.tid()
    if keys[s] != EMPTY:
        i = offsets[s]
        voxel_keys[i] = keys[s]
        voxel_slot[i] = s


@wp.kernel
def gather_first_pixels(keys: wp.array(dtype=wp.int64), first_pixel: wp.array(dtype=wp.int32),
                        offsets: wp.array(dtype=wp.int32), voxel_first: wp.array(dtype=wp.int32),
                        voxel_slot: wp.array(dtype=wp.int32)):
    """Compact the occupied slots into a dense list (slot order) of their first pixels and slots, to be sorted
    by first pixel."""
    s = wp.tid()
    if keys[s] != EMPTY:
        i = offsets[s]
        voxel_first[i] = first_pixel[s]
        voxel_slot[i] = s


@wp.func
def voxel_centroid(sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32), slot: int):
    """Mean of the points (metres) a slot's pixels added in fixed point."""
    inv = wp.float64(1.0) / (wp.float64(counts[slot]) * wp.float64(FIXED_POINT))
    return wp.vec3(float(wp.float64(sums[slot, 0]) * inv), float(wp.float64(sums[slot, 1]) * inv),
                   float(wp.float64(sums[slot, 2]) * inv))


@wp.func
def finish_voxel(i: int, order: wp.array(dtype=wp.int32), voxel_slot: wp.array(dtype=wp.int32),
                 keys: wp.array(dtype=wp.int64), sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32),
                 slot_voxel: wp.array(dtype=wp.int32), centroids: wp.array(dtype=wp.vec3),
                 voxel_count: wp.array(dtype=wp.int32), voxel_grid: wp.array(dtype=wp.vec3i)):
    """Voxel i of the sorted list gets its centroid (metres), pixel count and grid cell; its slot maps back to i."""
    s = voxel_slot[order[i]]
    centroids[i] = voxel_centroid(sums, counts, s)
    voxel_count[i] = counts[s]
    voxel_grid[i] = unpack_key(keys[s])
    slot_voxel[s] = i


@wp.kernel
def finish_voxels(order: wp.array(dtype=wp.int32), voxel_slot: wp.array(dtype=wp.int32),
                  keys: wp.array(dtype=wp.int64), sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32),
                  slot_voxel: wp.array(dtype=wp.int32), centroids: wp.array(dtype=wp.vec3),
                  voxel_count: wp.array(dtype=wp.int32), voxel_grid: wp.array(dtype=wp.vec3i)):
    """Voxel i (of the list sorted by `order`) gets its centroid (metres), pixel count and grid coordinate; its
    slot maps back to i."""
    finish_voxel(wp.tid(), order, voxel_slot, keys, sums, counts, slot_voxel, centroids, voxel_count, voxel_grid)


@wp.kernel
def finish_voxels_ranked(keys: wp.array(dtype=wp.int64), slot_rank: wp.array(dtype=wp.int32),
                         sums: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32),
                         slot_voxel: wp.array(dtype=wp.int32), centroids: wp.array(dtype=wp.vec3),
                         voxel_count: wp.array(dtype=wp.int32), voxel_grid: wp.array(dtype=wp.vec3i)):
    """Over every slot: an occupied slot's voxel is its insertion rank (the first-pixel order where threads run
    in turn); it gets its centroid (metres), pixel count and grid coordinate; empty slots map to voxel -1."""
    s = wp.tid()
    if keys[s] == EMPTY:
        slot_voxel[s] = -1
        return
    i = slot_rank[s]
    centroids[i] = voxel_centroid(sums, counts, s)
    voxel_count[i] = counts[s]
    voxel_grid[i] = unpack_key(keys[s])
    slot_voxel[s] = i

wp.set_module_options({"enable_backward": False, "optimization_level": 3})
