"""Detection results and their JSON form (the `geomdet detect` contract, docs/contracts.md).

Two kinds of result, one type each, as their fields are measured differently:

- `Detection` of `DetectedObject` (geomdet.pipeline.Pipeline, one frame): every object is measured from all
  its valid depth pixels: ``box`` is the tight box of those pixels projected into the colour image,
  ``position`` their mean, ``box_min``/``box_max`` their 3D box, ``extent`` the spans along the principal axes
  of the object's feet on the table plus its height, ``n_points`` their count; ``labels`` is the instance image.
- `BatchDetection` of `ProposedObject` (geomdet.batch.BatchProposals, the paper's stages for many frames at
  once): objects are measured from their voxels: ``box`` is the 3D box projected into the colour image (paper
  eq. 1), ``position`` the mean of the pixels hashed into the voxels (every ``pixel_stride``-th pixel),
  ``box_min``/``box_max`` the box of the voxel centroids, ``extent`` the spans along the plane's fixed
  in-plane axes (larger first) plus the height, ``n_points`` the hashed pixels; there is no instance image.

Both write the same JSON keys.
"""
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
class _ObjectFields:
    """The fields both kinds of object have, and their JSON; what each holds depends on the kind."""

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
        """The object's entry of the detect JSON."""
        return {"label": self.label, "score": round(float(self.score), 4), "known": bool(self.known),
                "box": [int(x) for x in self.box], "crop": [int(x) for x in self.crop],
                "position": [round(float(x), 5) for x in self.position],
                "box3d": {"min": [round(float(x), 5) for x in self.box_min],
                          "max": [round(float(x), 5) for x in self.box_max]},
                "extent": [round(float(x), 5) for x in self.extent],
                "height": round(float(self.extent[2]), 5),
                "n_points": int(self.n_points)}


@dataclass
class DetectedObject(_ObjectFields):
    """One object standing on the plane, measured from its pixels (see this module's docstring).

    box: tight [u0, v0, u1, v1] in colour-image pixels (u1, v1 exclusive); crop: box grown by the border, clamped.
    position: centroid (metres, depth-camera frame); box_min/box_max: axis-aligned 3D box (metres, depth frame);
    extent: (width, depth, height) in the table frame (metres); n_points: valid depth pixels of the object;
    n_voxels: its voxels.
    """


@dataclass
class ProposedObject(_ObjectFields):
    """One object of `BatchProposals`, measured from its voxels (see this module's docstring).

    box: [u0, v0, u1, v1] colour-image box of the projected 3D box (u1, v1 exclusive); crop: box grown by the
    border, clamped; position: mean of the hashed pixels (metres, depth frame); box_min/box_max: box of the voxel
    centroids (metres, depth frame); extent: spans along the plane's in-plane axes, larger first, and height
    (metres); n_points: hashed pixels; n_voxels: voxels.
    """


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
        return detection_json(self)


@dataclass
class BatchDetection:
    """What `BatchProposals` found in one frame of a batch: `ProposedObject`s (see this module's docstring), the
    dominant plane, the batch's time per frame and warnings; no instance image."""

    objects: list[ProposedObject]
    plane: Plane | None
    timing_ms: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return detection_json(self)


def detection_json(det: Detection | BatchDetection) -> dict:
    """The detect JSON of one frame."""
    d = {"objects": [o.to_dict() for o in det.objects],
         "plane": det.plane.to_dict() if det.plane is not None else None,
         "timing_ms": {k: round(float(v), 3) for k, v in det.timing_ms.items()}}
    if det.warnings:
        d["warnings"] = list(det.warnings)
    return d
