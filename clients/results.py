"""Typed views of the service's replies (the detect JSON of DESIGN.md, plus frame echo and service info)."""
from __future__ import annotations

from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]
PixelBox = tuple[int, int, int, int]


class DetectError(Exception):
    """The service answered with an error (or did not answer). ``code`` is the wire error code
    (docs/wire.md), ``message`` the service's explanation."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class ServiceBusy(DetectError):
    """Every worker of the service was busy; retry later or start another instance. ``retry_after``: seconds the
    service said to wait before asking again (None where it said nothing)."""

    def __init__(self, code: str, message: str, retry_after: float | None = None):
        super().__init__(code, message)
        self.retry_after = retry_after


class DetectTimeout(DetectError, TimeoutError):
    """No reply arrived: no service is reachable, it went away while answering, or the timeout passed."""


def error_for(code: str, message: str, retry_after: float | None = None) -> DetectError:
    """The exception for an error code (``retry_after``, seconds: kept by `ServiceBusy`)."""
    if code == "busy":
        return ServiceBusy(code, message, retry_after)
    return (DetectTimeout if code == "timeout" else DetectError)(code, message)


@dataclass(frozen=True)
class Box3D:
    """Axis-aligned 3D box in the depth-camera frame (metres)."""

    min: Vec3
    max: Vec3

    @property
    def center(self) -> Vec3:
        return tuple((a + b) / 2 for a, b in zip(self.min, self.max))

    @property
    def size(self) -> Vec3:
        return tuple(b - a for a, b in zip(self.min, self.max))


@dataclass(frozen=True)
class Detection:
    """One object on the table.

    label/score/known: class name (``object`` without a classifier, ``unknown`` when rejected), confidence, and
    whether the label is trusted; box: tight [u0, v0, u1, v1] in colour pixels (u1, v1 exclusive); crop: the
    grown box that was classified; position: centroid (metres, depth-camera frame); box3d: 3D box (metres);
    extent: (width, depth, height) in the table frame (metres); n_points: valid depth pixels of the object.
    """

    label: str
    score: float
    known: bool
    box: PixelBox
    crop: PixelBox
    position: Vec3
    box3d: Box3D
    n_points: int
    extent: Vec3 | None = None

    @classmethod
    def from_dict(cls, d: dict) -> "Detection":
        return cls(label=str(d["label"]), score=float(d["score"]), known=bool(d["known"]),
                   box=tuple(int(x) for x in d["box"]), crop=tuple(int(x) for x in d["crop"]),
                   position=tuple(float(x) for x in d["position"]),
                   box3d=Box3D(tuple(float(x) for x in d["box3d"]["min"]), tuple(float(x) for x in d["box3d"]["max"])),
                   n_points=int(d["n_points"]),
                   extent=tuple(float(x) for x in d["extent"]) if d.get("extent") is not None else None)

    @property
    def distance(self) -> float:
        """Distance of the centroid from the depth camera (metres)."""
        return sum(x * x for x in self.position) ** 0.5


@dataclass(frozen=True)
class Plane:
    """Supporting plane n . p + d = 0 (depth-camera frame, metres); the unit normal points toward the camera."""

    normal: Vec3
    d: float

    def height(self, point) -> float:
        """Signed height of a point above the plane (metres)."""
        return sum(n * p for n, p in zip(self.normal, point)) + self.d


@dataclass(frozen=True)
class DetectResult:
    """One detect reply.

    frame_id/stamp: echoed from the frame; age_s: for `detect_latest`, how long the service had held the frame;
    instance: the answering service instance; latency_ms: round trip measured by this client; coordinates:
    ``camera`` (positions, boxes and plane in the depth-camera frame) or ``base`` (the robot's base frame, asked for
    with ``frame="base"``); raw: the JSON.
    """

    objects: tuple[Detection, ...]
    plane: Plane | None
    timing_ms: dict
    frame_id: str = ""
    stamp: float | None = None
    age_s: float | None = None
    instance: str = ""
    latency_ms: float = 0.0
    warnings: tuple[str, ...] = ()
    coordinates: str = "camera"
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict, latency_ms: float = 0.0) -> "DetectResult":
        frame = d.get("frame") or {}
        plane = d.get("plane")
        return cls(objects=tuple(Detection.from_dict(o) for o in d["objects"]),
                   plane=Plane(tuple(float(x) for x in plane["normal"]), float(plane["d"])) if plane else None,
                   timing_ms=dict(d.get("timing_ms", {})), frame_id=str(frame.get("id", "")),
                   stamp=frame.get("stamp"), age_s=frame.get("age_s"), instance=str(d.get("instance", "")),
                   latency_ms=latency_ms, warnings=tuple(d.get("warnings", ())),
                   coordinates=str(d.get("coordinates", "camera")), raw=d)

    def of_class(self, *labels: str) -> list[Detection]:
        """The objects with one of these labels (all objects when none are given)."""
        return [o for o in self.objects if not labels or o.label in labels]

    def nearest(self, *labels: str) -> Detection | None:
        """The object (of these labels) closest to the camera, or None."""
        return min(self.of_class(*labels), key=lambda o: o.distance, default=None)


@dataclass(frozen=True)
class ServiceInfo:
    """What a service instance reports on ``geomdet/<camera>/info``."""

    instance: str
    version: str
    camera_id: str
    device: str
    model: str | None
    classes: tuple[str, ...]
    params: dict
    counters: dict
    latency_ms: dict
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict) -> "ServiceInfo":
        return cls(instance=str(d["instance"]), version=str(d["version"]), camera_id=str(d["camera_id"]),
                   device=str(d["device"]), model=d.get("model"), classes=tuple(d.get("classes", ())),
                   params=dict(d.get("params", {})), counters=dict(d.get("counters", {})),
                   latency_ms=dict(d.get("latency_ms", {})), raw=d)
