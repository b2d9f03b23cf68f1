"""Pinhole camera models and camera.json (the contract in DESIGN.md).

The depth camera's intrinsics live at the top level of camera.json. Unregistered sensors add a ``color``
block and a ``depth_to_color`` 4x4 rigid transform (p_color = R p_depth + t, metres, OpenCV axes:
x right, y down, z forward). Registered data (colour already aligned to depth) has neither. An optional ``camera_to_base`` 4x4 rigid transform
places the depth camera in a robot's base frame (p_base = R p_depth + t, metres), so replies can be given there.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CameraError(ValueError):
    """camera.json (or a camera dict) is missing a field or is not a valid pinhole camera."""


MAX_FOV_DEG = 150.0
"""Widest field of view (degrees, per axis) accepted for a pinhole camera: wide-angle RGB-D sensors reach about
120 degrees; a smaller focal length would spread one depth image over hundreds of metres."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: image size (pixels), focal lengths and principal point (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise CameraError(f"camera {name} must be a positive integer, got {v!r}")
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or isinstance(v, bool) or not math.isfinite(v):
                raise CameraError(f"camera {name} must be a finite number, got {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        for f, side, fname, sname in ((self.fx, self.width, "fx", "width"), (self.fy, self.height, "fy", "height")):
            least = side / (2 * math.tan(math.radians(MAX_FOV_DEG) / 2))
            if f < least:
                raise CameraError(f"camera {fname}={f:g} pixels is too short for {sname} {side}: the field of view "
                                  f"would exceed {MAX_FOV_DEG:g} degrees (fx, fy >= {least:.1f} pixels)")
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise CameraError(f"camera principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                              f"{self.width}x{self.height} image")

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> "Intrinsics":
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise CameraError(f"{where} is missing field(s): {', '.join(missing)}")
        return cls(int(d["width"]) if _is_int(d["width"]) else d["width"],
                   int(d["height"]) if _is_int(d["height"]) else d["height"],
                   _num(d["fx"], "fx"), _num(d["fy"], "fy"), _num(d["cx"], "cx"), _num(d["cy"], "cy"))

    def to_dict(self) -> dict:
        return {"width": int(self.width), "height": int(self.height), "fx": float(self.fx),
                "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy)}

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (rows, cols) in pixels."""
        return (int(self.height), int(self.width))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project (N, 3) points in this camera's frame (metres) to (N, 2) pixel coordinates (u, v)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def deproject(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Back-project pixels (N, 2) at depths z (N,) metres to (N, 3) points in this camera's frame."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(z, dtype=np.float64).reshape(-1)
        return np.stack([(uv[:, 0] - self.cx) * z / self.fx, (uv[:, 1] - self.cy) * z / self.fy, z], axis=1)

    def ray(self, uv: np.ndarray) -> np.ndarray:
        """Unit viewing rays (N, 3) through pixels (N, 2)."""
        d = self.deproject(uv, np.ones(len(np.asarray(uv).reshape(-1, 2))))
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def _rigid(T, name: str) -> np.ndarray:
    """A read-only float64 copy of a 4x4 rigid transform; CameraError naming ``name`` when it is not one."""
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CameraError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise CameraError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise CameraError(f"{name} is not a rigid transform (its rotation is not orthonormal with det +1)")
    T.setflags(write=False)
    return T


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool) or (isinstance(v, float) and v.is_integer())


def _num(v, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise CameraError(f"camera {name} must be a number, got {v!r}")
    return float(v)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """An RGB-D camera: depth intrinsics, depth scale, colour intrinsics and the depth->colour transform.

    ``color`` equals ``depth`` and ``depth_to_color`` is the identity for registered data; ``camera_to_base``
    (None when unknown) maps depth-camera points into the robot's base frame.
    """

    depth: Intrinsics
    depth_scale: float = 0.001
    color: Intrinsics | None = None
    depth_to_color: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera_to_base: np.ndarray | None = None

    def __post_init__(self):
        if not (isinstance(self.depth_scale, (int, float)) and math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise CameraError(f"depth_scale must be a positive number (metres per depth unit), got {self.depth_scale!r}")
        if self.color is None:
            object.__setattr__(self, "color", self.depth)
        object.__setattr__(self, "depth_to_color", _rigid(self.depth_to_color, "depth_to_color"))
        if self.camera_to_base is not None:
            object.__setattr__(self, "camera_to_base", _rigid(self.camera_to_base, "camera_to_base"))

    def __eq__(self, other) -> bool:
        return isinstance(other, CameraModel) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        """Build from a camera.json dict (DESIGN.md); raises CameraError naming what is wrong."""
        if not isinstance(d, dict):
            raise CameraError(f"camera must be a JSON object, got {type(d).__name__}")
        depth = Intrinsics.from_dict(d, "camera.json")
        scale = d.get("depth_scale", 0.001)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise CameraError(f"depth_scale must be a number, got {scale!r}")
        color = Intrinsics.from_dict(d["color"], "camera.json 'color'") if d.get("color") is not None else None
        T = d.get("depth_to_color")
        if T is None:
            T = np.eye(4)
        else:
            try:
                T = np.asarray(T, dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise CameraError(f"depth_to_color must be a 4x4 list of numbers: {e}") from None
        B = d.get("camera_to_base")
        if B is not None:
            try:
                B = np.asarray(B, dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise CameraError(f"camera_to_base must be a 4x4 list of numbers: {e}") from None
        return cls(depth=depth, depth_scale=float(scale), color=color, depth_to_color=T, camera_to_base=B)

    @classmethod
    def load(cls, path: str | Path) -> "CameraModel":
        """Read camera.json."""
        path = Path(path)
        if not path.is_file():
            raise CameraError(f"camera file not found: {path}")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise CameraError(f"{path} is not valid JSON: {e}") from None
        try:
            return cls.from_dict(d)
        except CameraError as e:
            raise CameraError(f"{path}: {e}") from None

    def to_dict(self) -> dict:
        d = {**self.depth.to_dict(), "depth_scale": float(self.depth_scale)}
        if not self.registered:
            d["color"] = self.color.to_dict()
            d["depth_to_color"] = self.depth_to_color.tolist()
        if self.camera_to_base is not None:
            d["camera_to_base"] = self.camera_to_base.tolist()
        return d

    @property
    def registered(self) -> bool:
        """True when colour pixels are aligned with depth pixels (same intrinsics, identity extrinsics)."""
        return self.color == self.depth and np.array_equal(self.depth_to_color, np.eye(4))

    def depth_to_color_points(self, points: np.ndarray) -> np.ndarray:
        """Transform (N, 3) points from the depth-camera frame to the colour-camera frame (metres)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.depth_to_color[:3, :3].T + self.depth_to_color[:3, 3]

    def to_base(self, points: np.ndarray) -> np.ndarray:
        """Transform (N, 3) depth-camera points (metres) into the robot's base frame; needs ``camera_to_base``."""
        if self.camera_to_base is None:
            raise CameraError("the camera has no camera_to_base transform (add it to camera.json)")
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.camera_to_base[:3, :3].T + self.camera_to_base[:3, 3]

    def project_to_color(self, points: np.ndarray) -> np.ndarray:
        """Paper eq. 1: depth-frame points (N, 3, metres) -> colour-image pixels (N, 2)."""
        return self.color.project(self.depth_to_color_points(points))
