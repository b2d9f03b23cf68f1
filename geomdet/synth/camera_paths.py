"""Camera poses for synthetic frames: the view of a scene and its path (still, left-right, high-low).

Camera poses are ``world_from_camera`` 4x4 matrices in OpenCV axes (x right, y down, z forward); the world is
metres, z up.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .errors import SynthError
from .meshes import unit

if TYPE_CHECKING:
    from .placement import Scene

MOTIONS = ("none", "left-right", "high-low")

@dataclass(frozen=True)
class ViewConfig:
    """Where the camera stands: distance to the look-at point on the table (m), look-down angle below the horizon
    (deg), azimuth jitter around facing the wall (deg), roll jitter (deg); motion path and its sweep (deg)."""

    distance: tuple[float, float] = (0.5, 1.2)
    elevation: tuple[float, float] = (30.0, 70.0)
    azimuth: float = 35.0
    roll: float = 3.0
    motion: str = "none"
    sweep: float = 25.0

    def __post_init__(self):
        if self.motion not in MOTIONS:
            raise SynthError(f"unknown motion {self.motion!r}; choose from {', '.join(MOTIONS)}")
        if not (0.1 <= self.distance[0] <= self.distance[1]) or not (0 < self.elevation[0] <= self.elevation[1] <= 90):
            raise SynthError(f"bad camera ranges: distance {self.distance} m, elevation {self.elevation} deg")

def look_at(eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """world_from_camera (OpenCV axes) for a camera at ``eye`` looking at ``target``, z up, rolled about its axis."""
    z = unit(np.asarray(target, float) - np.asarray(eye, float))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = unit(x if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0]))
    y = np.cross(z, x)
    r = math.radians(roll_deg)
    x, y = math.cos(r) * x + math.sin(r) * y, -math.sin(r) * x + math.cos(r) * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def orbit_pose(target: np.ndarray, distance: float, elevation: float, azimuth: float, roll: float) -> np.ndarray:
    """Camera ``distance`` m from ``target``, looking down ``elevation`` deg, facing +y turned by ``azimuth`` deg."""
    e, a = math.radians(elevation), math.radians(azimuth)
    fwd = np.array([math.sin(a), math.cos(a), 0.0])
    eye = np.asarray(target, float) - distance * math.cos(e) * fwd + np.array([0, 0, distance * math.sin(e)])
    return look_at(eye, target, roll)


def camera_path(scene: Scene, cfg: ViewConfig, frames: int) -> list[np.ndarray]:
    """world_from_camera poses of a sequence: still, sweeping left-right (azimuth) or high-low (elevation)."""
    d, e, a, r = scene.view
    if cfg.motion == "none" or frames <= 1:
        return [orbit_pose(scene.target, d, e, a, r)] * max(1, frames)
    s = np.linspace(-1.0, 1.0, frames)
    if cfg.motion == "left-right":
        return [orbit_pose(scene.target, d, e, a + cfg.sweep * k, r) for k in s]
    lo, hi = cfg.elevation
    return [orbit_pose(scene.target, d, float(x), a, r) for x in np.linspace(hi, lo, frames)]
