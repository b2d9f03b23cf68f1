"""Per-object statistics from the raw pixels: label image, centroid, 3D box and colour-image box (paper eq. 1)."""
import warp as wp

from .voxel import cell, deproject_pixel, find_slot, fixed_point, pack_key

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.struct
class Accumulator:
    """Running statistics of one object along a row: pixel count, point sums (metres), 3D box and image box."""

    n: int
    sum: wp.vec3d
    lo: wp.vec3
    hi: wp.vec3
    box: wp.vec4


@wp.func
def empty_accumulator():
    a = Accumulator()
    a.n = 0
    a.sum = wp.vec3d(0.0, 0.0, 0.0)
    a.lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    a.hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    a.box = wp.vec4(1.0e30, 1.0e30, -1.0e30, -1.0e30)
    return a


@wp.func
def flush(a: Accumulator, k: int, counts: wp.array(dtype=wp.int32), sums: wp.array2d(dtype=wp.int64),
          box3d_min: wp.array(dtype=wp.vec3), box3d_max: wp.array(dtype=wp.vec3), box2d: wp.array2d(dtype=float)):
    """Add a row run's statistics of object k to its totals."""
    wp.atomic_add(counts, k, a.n)
    wp.atomic_add(sums, k, 0, fixed_point(a.sum[0]))
    wp.atomic_add(sums, k, 1, fixed_point(a.sum[1]))
    wp.atomic_add(sums, k, 2, fixed_point(a.sum[2]))
    wp.atomic_min(box3d_min, k, a.lo)
    wp.atomic_max(box3d_max, k, a.hi)
    wp.atomic_min(box2d, k, 0, a.box[0])
    wp.atomic_min(box2d, k, 1, a.box[1])
    wp.atomic_max(box2d, k, 2, a.box[2])
    wp.atomic_max(box2d, k, 3, a.box[3])


@wp.kernel
def object_pixels(depth: wp.array2d(dtype=float), inv_fx: float, inv_fy: float, cx: float, cy: float,
                  inv_leaf: float, min_depth: float, max_depth: float,
                  keys: wp.array(dtype=wp.int64), slot_voxel: wp.array(dtype=wp.int32),
                  voxel_object: wp.array(dtype=wp.int32), rotation: wp.mat33, translation: wp.vec3,
                  cfx: float, cfy: float, ccx: float, ccy: float, region: wp.array2d(dtype=wp.uint8),
                  u0: int, u1: int, v0: int,
                  labels: wp.array2d(dtype=wp.uint16), counts: wp.array(dtype=wp.int32),
                  sums: wp.array2d(dtype=wp.int64), box3d_min: wp.array(dtype=wp.vec3),
                  box3d_max: wp.array(dtype=wp.vec3), box2d: wp.array2d(dtype=float)):
    """For image row v0 + tid, columns u0..u1-1 where region is set (the boxes the objects project to): look up
    each valid pixel's voxel (also pixels the downsampling stride skipped), paint labels[v, u] = object + 1
    (labels starts zeroed) and accumulate each object's pixel count, point sum, 3D box (metres, depth frame) and box in the colour
    image (pixels: the point goes through depth->colour, then the colour intrinsics)."""
    v = v0 + wp.tid()
    last_key = wp.int64(-1)
    last_slot = int(-1)
    cur = int(-1)
    acc = empty_accumulator()
    for u in range(u0, u1):
        z = depth[v, u]
        if region[v, u] != 0 and z >= min_depth and z <= max_depth:
            p = deproject_pixel(u, v, z, inv_fx, inv_fy, cx, cy)
            key = pack_key(cell(p[0] * inv_leaf), cell(p[1] * inv_leaf), cell(p[2] * inv_leaf))
            if key != last_key:
                last_key = key
                last_slot = find_slot(keys, key)
            if last_slot >= 0:
                k = voxel_object[slot_voxel[last_slot]]
                if k >= 0:
                    labels[v, u] = wp.uint16(k + 1)
                    if k != cur:
                        if cur >= 0:
                            flush(acc, cur, counts, sums, box3d_min, box3d_max, box2d)
                        cur = k
                        acc = empty_accumulator()
                    acc.n += 1
                    acc.sum = acc.sum + wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
                    acc.lo = wp.min(acc.lo, p)
                    acc.hi = wp.max(acc.hi, p)
                    q = rotation * p + translation
                    if q[2] > 0.0:
                        uc = cfx * q[0] / q[2] + ccx
                        vc = cfy * q[1] / q[2] + ccy
                        acc.box = wp.vec4(wp.min(acc.box[0], uc), wp.min(acc.box[1], vc), wp.max(acc.box[2], uc),
                                          wp.max(acc.box[3], vc))
    if cur >= 0:
        flush(acc, cur, counts, sums, box3d_min, box3d_max, box2d)
