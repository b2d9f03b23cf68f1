"""Analytic ray casting of box-world tabletop scenes: an independent oracle for the pipeline tests.

World frame: z up, the table top at z = 0. Surfaces are a floor plane, an optional wall, the table top (a
rectangle) and axis-aligned boxes standing on it. Depth is exact (no noise) unless noise_m is given.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geomdet.camera import CameraModel, Intrinsics


@dataclass
class Scene:
    table: tuple[float, float] = (1.2, 0.8)  # size x, y (metres), centred at the origin
    table_height: float = 0.75  # floor is at z = -table_height
    boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = field(default_factory=list)
    wall_y: float | None = None  # a wall at y = wall_y facing -y
    cylinders: list[tuple[float, float, float, float]] = field(default_factory=list)  # upright (x, y, radius, height)


def look_at(eye, target) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world rotation (OpenCV axes: x right, y down, z forward) and camera position."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1), eye


def _slab(o, d, lo, hi):
    """Ray-box entry distance (inf when missed), vectorised over rays d (N, 3) from origin o."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmax > 0)
    return np.where(hit, np.where(tmin > 0, tmin, np.inf), np.inf)


def _cylinder(o, d, x, y, radius, height):
    """Ray entry distance into an upright cylinder standing on z = 0 (side and top cap), inf when missed."""
    ox, oy = o[0] - x, o[1] - y
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox ** 2 + oy ** 2 - radius ** 2
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        zs = o[2] + ts * d[:, 2]
        side = np.where((disc >= 0) & (ts > 0) & (zs >= 0) & (zs <= height), ts, np.inf)
        tc = (height - o[2]) / d[:, 2]
        px, py = ox + tc * d[:, 0], oy + tc * d[:, 1]
        cap = np.where((tc > 0) & (px ** 2 + py ** 2 <= radius ** 2), tc, np.inf)
    return np.minimum(side, cap)


def render(scene: Scene, eye, target, intr: Intrinsics, noise_m: float = 0.0, seed: int = 0) -> np.ndarray:
    """Depth image (H, W) float32 metres of the scene seen from eye looking at target."""
    R, c = look_at(eye, target)
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    d = rays @ R.T  # world directions; the ray parameter t equals the depth
    t = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = (-scene.table_height - c[2]) / d[:, 2]
        t = np.where(tf > 0, np.minimum(t, tf), t)
        tt = (0.0 - c[2]) / d[:, 2]
        p = c + tt[:, None] * d
        on = (tt > 0) & (np.abs(p[:, 0]) <= scene.table[0] / 2) & (np.abs(p[:, 1]) <= scene.table[1] / 2)
        t = np.where(on, np.minimum(t, tt), t)
        if scene.wall_y is not None:
            tw = (scene.wall_y - c[1]) / d[:, 1]
            t = np.where(tw > 0, np.minimum(t, tw), t)
    for lo, hi in scene.boxes:
        t = np.minimum(t, _slab(c, d, np.asarray(lo, float), np.asarray(hi, float)))
    for x, y, r, h in scene.cylinders:
        t = np.minimum(t, _cylinder(c, d, x, y, r, h))
    depth = np.where(np.isfinite(t), t, 0.0).reshape(intr.height, intr.width)
    if noise_m:
        rng = np.random.default_rng(seed)
        depth = np.where(depth > 0, depth + rng.normal(0, noise_m, depth.shape) * depth ** 2, 0.0)
    return depth.astype(np.float32)


def world_to_camera(points, eye, target) -> np.ndarray:
    R, c = look_at(eye, target)
    return (np.asarray(points, float) - c) @ R


KINECT = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)


def kinect() -> CameraModel:
    return CameraModel(KINECT)
