"""What the service does with one request, independent of zenoh: parameters, frames, replies, counters."""
from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from geomdet.camera import CameraModel
from geomdet.clients.wire import WireFrame
from geomdet.frame import Frame
from geomdet.result import Detection


class RequestError(Exception):
    """A request the service refuses; becomes an error reply ``{"code", "message"}``."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class DetectParams:
    """Selector parameters of a detect query (``geomdet/cam0/detect?classes=mug,bowl;min_score=0.5``).

    classes: keep only objects with these labels (None: all); min_score: keep objects scoring at least this;
    max_age: for an empty-payload query, refuse a latest frame older than this (seconds); frame: coordinates of
    positions, boxes and plane: ``camera`` (the depth camera's, default) or ``base`` (the robot's, through the
    camera's ``camera_to_base``).
    """

    classes: tuple[str, ...] | None = None
    min_score: float | None = None
    max_age: float | None = None
    frame: str = "camera"


def parse_params(items) -> DetectParams:
    """Parse (name, value) pairs; names starting with '_' are zenoh's and ignored. Raises RequestError."""
    values = {}
    for name, value in items:
        if name.startswith("_"):
            continue
        if name not in ("classes", "min_score", "max_age", "frame"):
            raise RequestError("bad_params", f"unknown parameter {name[:64]!r}; known: classes, min_score, max_age, "
                                             f"frame")
        values[name] = value
    classes = None
    if "classes" in values:
        classes = tuple(c for c in values["classes"].split(",") if c)
        if not classes:
            raise RequestError("bad_params", "classes must list at least one class name")
    frame = values.get("frame", "camera")
    if frame not in ("camera", "base"):
        raise RequestError("bad_params", f"frame must be 'camera' or 'base', got {frame[:64]!r}")
    return DetectParams(classes, _number(values, "min_score", 0.0, 1.0), _number(values, "max_age", 0.0, math.inf),
                        frame)


def client_wait(items) -> float | None:
    """Seconds the client said it waits for the reply (selector parameter ``_wait_ms``), or None."""
    for name, value in items:
        if name == "_wait_ms":
            try:
                wait = float(value) / 1e3
            except ValueError:
                return None
            return wait if math.isfinite(wait) and wait > 0 else None
    return None


def _number(values: dict, name: str, lo: float, hi: float) -> float | None:
    if name not in values:
        return None
    try:
        v = float(values[name])
    except ValueError:
        raise RequestError("bad_params", f"{name} must be a number, got {values[name][:64]!r}") from None
    if not (lo <= v <= hi) or math.isnan(v):
        raise RequestError("bad_params", f"{name} must be in [{lo}, {hi}], got {v}")
    return v


def to_frame(wf: WireFrame, stored: CameraModel | None) -> Frame:
    """A pipeline Frame from a decoded message, using the stored calibration when the message carries none."""
    camera = wf.camera if wf.camera is not None else stored
    if camera is None:
        raise RequestError("no_camera", "the frame carries no camera and this service has no stored calibration "
                                        "(start it with --camera camera.json, or send the camera)")
    return Frame.from_arrays(wf.depth, wf.color, camera)


def detect_reply(det: Detection, wf: WireFrame, params: DetectParams, *, instance: str, age_s: float | None,
                 service_ms: float, camera: CameraModel | None = None) -> dict:
    """The reply JSON: DESIGN.md's detect JSON, filtered by the parameters, plus the frame echo and instance;
    with ``frame=base``, positions, 3D boxes and the plane in the robot's base frame (``camera``: the frame's
    camera model, whose ``camera_to_base`` is used; RequestError ``bad_params`` when it has none)."""
    body = det.to_dict()
    if params.frame == "base":
        if camera is None or camera.camera_to_base is None:
            raise RequestError("bad_params", "frame=base needs the camera's camera_to_base transform (camera.json), "
                                             "and this frame's camera has none")
        to_base(body, camera.camera_to_base)
    body["objects"] = [o for o in body["objects"]
                       if (params.classes is None or o["label"] in params.classes)
                       and (params.min_score is None or o["score"] >= params.min_score)]
    body["timing_ms"]["service"] = round(service_ms, 3)
    body["frame"] = {"id": wf.frame_id, "stamp": wf.stamp, "age_s": None if age_s is None else round(age_s, 4)}
    body["instance"] = instance
    body["coordinates"] = params.frame
    return body


def to_base(body: dict, camera_to_base: np.ndarray) -> None:
    """Rewrite a detect JSON's positions, 3D boxes (the axis-aligned box around the moved box's corners) and plane
    from the depth-camera frame into the base frame p_base = R p + t (metres), in place."""
    R, t = camera_to_base[:3, :3], camera_to_base[:3, 3]
    for o in body["objects"]:
        o["position"] = (R @ np.asarray(o["position"], dtype=np.float64) + t).tolist()
        lo, hi = np.asarray(o["box3d"]["min"], np.float64), np.asarray(o["box3d"]["max"], np.float64)
        corners = np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)]) @ R.T + t
        o["box3d"] = {"min": corners.min(axis=0).tolist(), "max": corners.max(axis=0).tolist()}
    plane = body.get("plane")
    if plane is not None:
        n = R @ np.asarray(plane["normal"], dtype=np.float64)
        plane["normal"] = n.tolist()
        plane["d"] = float(plane["d"] - n @ t)


class LatestFrame:
    """The newest good frame received on ``frames`` and when it arrived (monotonic seconds)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._frame: WireFrame | None = None
        self._t = 0.0

    def put(self, wf: WireFrame) -> None:
        with self._lock:
            self._frame, self._t = wf, time.monotonic()

    def get(self, max_age: float | None) -> tuple[WireFrame, float]:
        """(frame, age in seconds); raises RequestError when there is none or it is older than max_age."""
        with self._lock:
            wf, t = self._frame, self._t
        if wf is None:
            raise RequestError("no_frame", "empty query payload asks for the latest frame, but no frame has been "
                                           "published on the frames key yet")
        age = time.monotonic() - t
        if max_age is not None and age > max_age:
            raise RequestError("stale_frame", f"the latest frame is {age:.3f} s old, older than max_age={max_age} s")
        return wf, age

    def age(self) -> float | None:
        with self._lock:
            return None if self._frame is None else time.monotonic() - self._t


class Stats:
    """Thread-safe counters and a window of recent detect latencies (milliseconds, arrival to reply)."""

    def __init__(self, window: int = 2048):
        self._lock = threading.Lock()
        self._counts = Counter()
        self._errors = Counter()
        self._latency = deque(maxlen=window)

    def count(self, name: str) -> int:
        """Add one to a counter; returns its new value."""
        with self._lock:
            self._counts[name] += 1
            return self._counts[name]

    def error(self, code: str) -> None:
        with self._lock:
            self._counts["errors"] += 1
            self._errors[code] += 1

    def replied(self, latency_ms: float) -> None:
        with self._lock:
            self._counts["replies"] += 1
            self._latency.append(latency_ms)

    def snapshot(self) -> dict:
        """{"counters": {...}, "latency_ms": {"n", "p50", "p90", "max"}, "errors_by_code": {...}}"""
        with self._lock:
            counts, errors = dict(self._counts), dict(self._errors)
            lat = np.asarray(self._latency, dtype=np.float64)
        names = ("queries", "replies", "errors", "busy", "expired", "frames", "frames_rejected")
        latency = {"n": int(lat.size)}
        if lat.size:
            latency.update(p50=round(float(np.percentile(lat, 50)), 3), p90=round(float(np.percentile(lat, 90)), 3),
                           max=round(float(lat.max()), 3))
        return {"counters": {k: int(counts.get(k, 0)) for k in names}, "latency_ms": latency,
                "errors_by_code": errors}
