"""Detection results and their JSON form (the `geomdet detect` contract in DESIGN.md)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Plane:
    """Supporting plane n . p + d = 0 in the depth-camera frame; unit normal points toward the camera (metres)."""

    normal: tuple[float, float, float]
    d: float
    n_inliers: int = 0

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed height (metres) of (N, 3) points above the plane."""
        return np.asarray(points, dtype=np.float64) @ np.asarray(self.normal) + self.d

    def to_dict(self) -> dict:
        return {"normal": [float(x) for x in self.normal], "d": float(self.d)}


@dataclass
class DetectedObject:
    """One object standing on the plane.

    box: tight [u0, v0, u1, v1] in colour-image pixels (u1, v1 exclusive); crop: box grown by the border, clamped.
    position: centroid (metres, depth-camera frame); box_min/box_max: axis-aligned 3D box (metres, depth frame);
    extent: (width, depth, height) in the table frame (metres); n_points: valid depth pixels of the object.
    """

    box: list[int]
    crop: list[int]
    position: list[float]
    box_min: list[float]
    box_max: list[float]
    extent: list[float]
    n_points: int
    n_voxels: int
    label: str = "object"
    score: float = 0.0
    known: bool = False

    def to_dict(self) -> dict:
        return {"label": self.label, "score": round(float(self.score), 4), "known": bool(self.known),
                "box": [int(x) for x in self.box], "crop": [int(x) for x in self.crop],
                "position": [round(float(x), 5) for x in self.position],
                "box3d": {"min": [round(float(x), 5) for x in self.box_min],
                          "max": [round(float(x), 5) for x in self.box_max]},
                "extent": [round(float(x), 5) for x in self.extent],
                "height": round(float(self.extent[2]), 5),
                "n_points": int(self.n_points)}


@dataclass
class Detection:
    """Everything found in one frame. ``labels`` is the (H, W) uint16 instance image on the depth grid
    (0 = none, k = objects[k-1]), kept in memory and written only on request."""

    objects: list[DetectedObject]
    plane: Plane | None
    timing_ms: dict = field(default_factory=dict)
    labels: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = {"objects": [o.to_dict() for o in self.objects],
             "plane": self.plane.to_dict() if self.plane is not None else None,
             "timing_ms": {k: round(float(v), 3) for k, v in self.timing_ms.items()}}
        if self.warnings:
            d["warnings"] = list(self.warnings)
        return d
