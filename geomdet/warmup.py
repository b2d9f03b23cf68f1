"""A synthetic tabletop frame for a camera, ray cast analytically, for warming a pipeline up: a table with
boxes seen from above at the camera's depth and colour sizes, so that one detect on it runs every stage of
the default configuration (voxels, plane, clusters, split, merge, bases, objects, masks, crops, classifier) at
the sizes the camera's frames will have.

World frame: z up, the table top at z = 0 (metres); the camera looks at the table from 0.7 m away and 0.6 m
above it.
"""
from __future__ import annotations

import numpy as np

from .camera import CameraModel, Intrinsics
from .frame import Frame

TABLE = (1.2, 0.8)  # metres, centred at the origin
FLOOR_Z = -0.75  # metres
EYE, TARGET = (0.0, -0.7, 0.6), (0.0, 0.05, 0.0)
# boxes standing on the table (min corner, max corner; metres): apart, two touching, one tall
BOXES = (((-0.30, -0.05, 0.0), (-0.22, 0.03, 0.10)), ((-0.10, 0.10, 0.0), (0.00, 0.16, 0.06)),
         ((0.00, 0.10, 0.0), (0.07, 0.18, 0.12)), ((0.18, -0.10, 0.0), (0.24, -0.04, 0.18)),
         ((0.05, -0.20, 0.0), (0.13, -0.14, 0.04)))
# RGB per surface: floor, table, then each box; a checker of +-12 grey levels on every surface
COLOURS = np.array([[60, 60, 70], [150, 140, 120], [200, 40, 40], [40, 160, 60], [40, 60, 200], [220, 200, 40],
                    [160, 60, 180]], np.int16)


def camera_for(image_shape: tuple[int, int]) -> CameraModel:
    """A registered camera of (rows, columns) pixels with a Kinect-like field of view (525 px focal length at
    640 columns)."""
    h, w = (int(x) for x in image_shape)
    f = 525.0 * w / 640.0
    return CameraModel(Intrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2))


def warmup_frame(camera: CameraModel) -> Frame:
    """The synthetic tabletop frame of `camera`: float32 depth (metres) at its depth size and a uint8 RGB image
    at its colour size (the colour camera placed by camera.depth_to_color)."""
    rot, eye = _look_at(np.array(EYE), np.array(TARGET))
    depth, depth_surface = _cast(camera.depth, rot, eye)
    to_color = camera.depth_to_color  # depth-camera point -> colour-camera point
    c_rot = rot @ to_color[:3, :3].T
    c_eye = eye + rot @ (-to_color[:3, :3].T @ to_color[:3, 3])
    registered = camera.color == camera.depth and np.array_equal(to_color, np.eye(4))
    surface = depth_surface if registered else _cast(camera.color, c_rot, c_eye)[1]
    ci = camera.color
    v, u = np.mgrid[0:ci.height, 0:ci.width]
    checker = np.where(((u // 8) + (v // 8)) % 2 == 0, 12, -12).astype(np.int16)
    color = np.clip(COLOURS[surface] + checker[..., None], 0, 255).astype(np.uint8)
    color[surface < 0] = 0
    return Frame.from_arrays(depth, color, camera)


def _look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world rotation (OpenCV axes: x right, y down, z forward) and the camera's position."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1), eye


def _cast(intr: Intrinsics, rot: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth along the optical axis (metres, 0 where nothing is hit) and the surface index hit per pixel
    (0 floor, 1 table, 2.. boxes, -1 none) for a camera at `eye` with camera-to-world rotation `rot`."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    d = rays @ rot.T  # world directions; the ray parameter is the depth
    n = len(d)
    t = np.full(n, np.inf)
    surface = np.full(n, -1, np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for index, z in ((0, FLOOR_Z), (1, 0.0)):
            tz = (z - eye[2]) / d[:, 2]
            p = eye + tz[:, None] * d
            hit = tz > 0
            if index == 1:
                hit &= (np.abs(p[:, 0]) <= TABLE[0] / 2) & (np.abs(p[:, 1]) <= TABLE[1] / 2)
            closer = hit & (tz < t)
            t[closer], surface[closer] = tz[closer], index
        inv = 1.0 / d  # +-inf along an axis the ray does not move on: its slab is everywhere or nowhere
        for index, (lo, hi) in enumerate(BOXES, start=2):
            t1, t2 = (np.asarray(lo) - eye) * inv, (np.asarray(hi) - eye) * inv
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            t_in = np.maximum(np.maximum(near[:, 0], near[:, 1]), near[:, 2])
            t_out = np.minimum(np.minimum(far[:, 0], far[:, 1]), far[:, 2])
            closer = (t_out >= t_in) & (t_in > 0) & (t_in < t)
            t[closer], surface[closer] = t_in[closer], index
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(intr.height, intr.width)
    return depth, surface.reshape(intr.height, intr.width)
