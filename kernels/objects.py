"""Per-object statistics from the raw pixels: label image, centroid, 3D box and colour-image box (paper eq. 1)."""
import warp as wp

from .voxel import deproject_pixel, fixed_point

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.kernel
def object_pixels(depth: wp.array2d(dtype=float), inv_fx: float, inv_fy: float, cx: float, cy: float,
                  pixel_slot: wp.array2d(dtype=wp.int32), slot_voxel: wp.array(dtype=wp.int32),
                  voxel_object: wp.array(dtype=wp.int32), rotation: wp.mat33, translation: wp.vec3,
                  cfx: float, cfy: float, ccx: float, ccy: float, u0: int, u1: int, v0: int,
                  labels: wp.array2d(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                  sums: wp.array2d(dtype=wp.int64), box3d_min: wp.array(dtype=wp.vec3),
                  box3d_max: wp.array(dtype=wp.vec3), box2d: wp.array2d(dtype=float)):
    """For image row v0 + tid, columns u0..u1-1 (the region the objects project to): paint labels[v, u] =
    object + 1 (labels starts zeroed) and add each object pixel's count, fixed-point point sum, 3D box (metres,
    depth frame) and box in the colour image (pixels: the point goes through depth->colour, then the colour
    intrinsics)."""
    v = v0 + wp.tid()
    for u in range(u0, u1):
        s = pixel_slot[v, u]
        if s >= 0:
            k = voxel_object[slot_voxel[s]]
            if k >= 0:
                labels[v, u] = k + 1
                p = deproject_pixel(u, v, depth[v, u], inv_fx, inv_fy, cx, cy)
                wp.atomic_add(counts, k, 1)
                wp.atomic_add(sums, k, 0, fixed_point(wp.float64(p[0])))
                wp.atomic_add(sums, k, 1, fixed_point(wp.float64(p[1])))
                wp.atomic_add(sums, k, 2, fixed_point(wp.float64(p[2])))
                wp.atomic_min(box3d_min, k, p)
                wp.atomic_max(box3d_max, k, p)
                q = rotation * p + translation
                if q[2] > 0.0:
                    uc = cfx * q[0] / q[2] + ccx
                    vc = cfy * q[1] / q[2] + ccy
                    wp.atomic_min(box2d, k, 0, uc)
                    wp.atomic_min(box2d, k, 1, vc)
                    wp.atomic_max(box2d, k, 2, uc)
                    wp.atomic_max(box2d, k, 3, vc)
