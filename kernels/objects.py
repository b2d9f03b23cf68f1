"""Per-object statistics from the raw pixels: label image, centroid, 3D box and colour-image box (paper eq. 1)."""
import warp as wp

from .voxel import cell, deproject_pixel, find_slot, fixed_point, pack_key

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.func
def flush(k: int, n: int, total: wp.vec3d, lo: wp.vec3, hi: wp.vec3, box: wp.vec4, counts: wp.array(dtype=wp.int32),
          sums: wp.array2d(dtype=wp.int64), box3d_min: wp.array(dtype=wp.vec3), box3d_max: wp.array(dtype=wp.vec3),
          box2d: wp.array2d(dtype=float)):
    """Add a row run's statistics of object k (pixel count, point sum in metres, 3D box, image box) to its
    totals."""
    wp.atomic_add(counts, k, n)
    wp.atomic_add(sums, k, 0, fixed_point(total[0]))
    wp.atomic_add(sums, k, 1, fixed_point(total[1]))
    wp.atomic_add(sums, k, 2, fixed_point(total[2]))
    wp.atomic_min(box3d_min, k, lo)
    wp.atomic_max(box3d_max, k, hi)
    wp.atomic_min(box2d, k, 0, box[0])
    wp.atomic_min(box2d, k, 1, box[1])
    wp.atomic_max(box2d, k, 2, box[2])
    wp.atomic_max(box2d, k, 3, box[3])


@wp.func
def empty_run():
    """Statistics of an empty row run: pixel count, point sum, 3D box low / high, image box."""
    return (int(0), wp.vec3d(0.0, 0.0, 0.0), wp.vec3(1.0e30, 1.0e30, 1.0e30), wp.vec3(-1.0e30, -1.0e30, -1.0e30),
            wp.vec4(1.0e30, 1.0e30, -1.0e30, -1.0e30))


@wp.func
def is_identity(rotation: wp.mat33, translation: wp.vec3):
    """Whether the depth->colour transform is the identity (a registered camera)."""
    same = translation[0] == 0.0 and translation[1] == 0.0 and translation[2] == 0.0
    for i in range(3):  # constant bounds: unrolled
        for j in range(3):
            same = same and rotation[i, j] == wp.where(i == j, 1.0, 0.0)
    return same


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
    (labels starts zeroed) and accumulate each object's pixel count, point sum, 3D box (metres, depth frame) and
    box in the colour image (pixels: the point goes through depth->colour, then the colour intrinsics)."""
    v = v0 + wp.tid()
    last_key = wp.int64(-1)
    last_slot = int(-1)
    cur = int(-1)
    # running statistics of object `cur` along the row (plain locals: a struct is copied on every update)
    n, total, lo, hi, box = empty_run()
    registered = is_identity(rotation, translation)
    u = u0
    while u < u1:  # a while loop: Warp's CPU code runs it several times faster than a for loop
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
                            flush(cur, n, total, lo, hi, box, counts, sums, box3d_min, box3d_max, box2d)
                        cur = k
                        n, total, lo, hi, box = empty_run()
                    n += 1
                    total = total + wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
                    lo = wp.min(lo, p)
                    hi = wp.max(hi, p)
                    q = p  # a registered camera's colour frame is the depth frame: the same q without the product
                    if not registered:
                        q = rotation * p + translation
                    if q[2] > 0.0:
                        uc = cfx * q[0] / q[2] + ccx
                        vc = cfy * q[1] / q[2] + ccy
                        box = wp.vec4(wp.min(box[0], uc), wp.min(box[1], vc), wp.max(box[2], uc), wp.max(box[3], vc))
        u += 1
    if cur >= 0:
        flush(cur, n, total, lo, hi, box, counts, sums, box3d_min, box3d_max, box2d)
