"""The simulated RGB-D camera: a Kinect-like 640x480 sensor above the table, rendered by PyBullet's TinyRenderer
(headless, CPU), depth degraded by geomdet's sensor model (geomdet.synth.sensor.depth_sensor: axial noise,
projector shadows, ragged edges, holes). Its camera.json carries ``camera_to_base`` so the service can answer
in the robot's base frame."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geomdet.camera import CameraModel, Intrinsics
from geomdet.synth.sensor import SensorConfig, depth_sensor


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """camera_to_base 4x4 of a camera at ``eye`` looking at ``target`` (OpenCV axes: x right, y down, z forward)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, np.cross(f, r), f], axis=1)
    T[:3, 3] = eye
    return T


@dataclass(frozen=True)
class SimCameraConfig:
    """Pose (metres, base frame), intrinsics (pixels), clipping planes (metres) and colour noise (0-255 sigma)."""

    eye: tuple[float, float, float] = (0.15, 0.0, 0.85)
    target: tuple[float, float, float] = (0.55, 0.0, 0.0)
    width: int = 640
    height: int = 480
    f: float = 525.0
    near: float = 0.1
    far: float = 5.0
    color_noise: float = 2.0


class SimCamera:
    """Renders colour (H, W, 3) uint8, depth (H, W) uint16 mm with sensor noise, and the body-id mask."""

    def __init__(self, pb, config: SimCameraConfig = SimCameraConfig(), sensor: SensorConfig = SensorConfig()):
        self.pb = pb
        self.config = config
        self.sensor = sensor
        c = config
        self.camera_to_base = look_at(c.eye, c.target)
        self.intrinsics = Intrinsics(c.width, c.height, c.f, c.f, (c.width - 1) / 2, (c.height - 1) / 2)
        self.model = CameraModel(self.intrinsics, 0.001, camera_to_base=self.camera_to_base)
        gl = self.camera_to_base @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes: y up, looking down -z
        self._view = np.linalg.inv(gl).T.ravel().tolist()  # column-major
        self._proj = _projection(self.intrinsics, c.near, c.far).T.ravel().tolist()

    def camera_json(self) -> dict:
        """The camera.json of this camera (DESIGN.md), with ``camera_to_base``."""
        return self.model.to_dict()

    def render(self, rng: np.random.Generator, noisy: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(colour, depth mm, body ids with -1 = none) of the current scene."""
        c = self.config
        _, _, rgba, zbuf, seg = self.pb.getCameraImage(c.width, c.height, self._view, self._proj,
                                                       renderer=self.pb.ER_TINY_RENDERER, shadow=0,
                                                       lightDirection=[0.4, -0.3, 1.0])
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(c.height, c.width, 4)
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(c.height, c.width)
        seg = np.asarray(seg, dtype=np.int32).reshape(c.height, c.width)
        z = (c.far * c.near / (c.far - (c.far - c.near) * zbuf)).astype(np.float32)
        z[zbuf >= 1.0] = 0
        color = rgba[..., :3]
        if not noisy:
            return color.copy(), np.rint(z * 1000).astype(np.uint16), seg
        depth = depth_sensor(z, None, self.intrinsics, self.sensor, rng)
        if c.color_noise > 0:
            color = np.clip(color + rng.normal(0, c.color_noise, color.shape), 0, 255).astype(np.uint8)
        return color, depth, seg


def _projection(intr: Intrinsics, near: float, far: float) -> np.ndarray:
    """OpenGL projection of pinhole intrinsics; pixel (i, j) centres match OpenCV's u = fx x / z + cx."""
    w, h = intr.width, intr.height
    cx, cy = intr.cx + 0.5, intr.cy + 0.5
    return np.array([[2 * intr.fx / w, 0, 1 - 2 * cx / w, 0],
                     [0, 2 * intr.fy / h, 2 * cy / h - 1, 0],
                     [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
                     [0, 0, -1, 0]])
