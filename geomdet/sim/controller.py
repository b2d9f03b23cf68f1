"""The arm controller's view of the world: geomdet's detect replies and nothing else.

It asks the service for the latest camera frame in the robot's base frame (``frame="base"``), picks the wanted
object nearest the robot base, and turns its reply (position, table-frame extent, table plane) into a suction
grasp: above the object's top along the table normal, then straight down against the normal.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from geomdet.clients import DetectClient, DetectError, DetectResult, Detection, Plane, ServiceBusy


@dataclass(frozen=True)
class Grasp:
    """A top-down suction grasp (metres, base frame): come to ``pre_grasp``, move along ``approach`` (minus the
    table normal) past ``top`` (the object's highest point, from its extent) until the cup touches; ``height``:
    the object's height above the table; ``obstacles``: the other objects as upright cylinders
    [(centre xy, radius, top z), ...] (see `obstacle`)."""

    label: str
    position: np.ndarray
    top: np.ndarray
    approach: np.ndarray
    pre_grasp: np.ndarray
    height: float
    obstacles: list


def plan_grasp(obj: Detection, plane: Plane, others=(), clearance: float = 0.12) -> Grasp:
    """Grasp an object from above, aimed at its 3D box's centre (the middle of what the camera sees, less biased
    toward the camera than the centroid of the visible points); its top is that point's foot on the table plus
    the object's height (extent[2]) along the normal; the pre-grasp point is ``clearance`` above the top."""
    n = np.asarray(plane.normal, dtype=np.float64)
    p = np.asarray(obj.box3d.center, dtype=np.float64)
    height = obj.extent[2] if obj.extent is not None else 2 * plane.height(obj.position)
    top = p - plane.height(p) * n + height * n
    boxes = [obstacle(o, plane) for o in others if o is not obj]
    return Grasp(obj.label, np.asarray(obj.position, dtype=np.float64), top, -n, top + clearance * n, float(height),
                 boxes)


def obstacle(obj: Detection, plane: Plane) -> tuple[np.ndarray, float, float]:
    """An object as an upright cylinder for clearance checks (metres, base frame with z up): centre (x, y) of its
    3D box, radius half its table-frame width (the replies carry no orientation), top at its height above the
    table. The base-frame box itself is looser: it bounds the camera-frame box's turned corners."""
    c = np.asarray(obj.box3d.center, dtype=np.float64)
    if obj.extent is not None:
        radius, height = obj.extent[0] / 2, obj.extent[2]
    else:
        size = np.asarray(obj.box3d.size)
        radius, height = float(max(size[:2]) / 2), float(size[2])
    top = c - plane.height(c) * np.asarray(plane.normal) + height * np.asarray(plane.normal)
    return c[:2], float(radius), float(top[2])


@dataclass
class Look:
    """One fresh reply and what getting it cost: queries sent, their client-side round trips (ms)."""

    result: DetectResult
    queries: int
    latencies_ms: list[float] = field(default_factory=list)


class Perception:
    """Fresh detect replies for a camera driver that publishes on ``geomdet/<camera>/frames``: after the driver
    published frame ``frame_id``, `look` asks for the latest frame until the reply is for that frame."""

    def __init__(self, client: DetectClient, classes: list[str] | None = None, timeout: float = 20.0):
        self.client = client
        self.classes = classes or None
        self.timeout = timeout

    def look(self, frame_id: str, republish=None, period: float = 0.5) -> Look:
        """The reply for frame ``frame_id``; DetectError when the service does not deliver it within the timeout.
        ``republish()`` (the camera driver sending the frame again, as a streaming camera would) is called every
        ``period`` seconds while the service has not seen the frame: a put may be dropped under load."""
        t0 = time.monotonic()
        deadline, again = t0 + self.timeout, t0 + period
        queries, lat = 0, []
        while True:
            if republish is not None and time.monotonic() > again:
                republish()
                again = time.monotonic() + period
            queries += 1
            try:
                r = self.client.detect_latest(classes=self.classes, frame="base", max_age=self.timeout, timeout=5.0)
                lat.append(r.latency_ms)
                if r.frame_id == frame_id:
                    return Look(r, queries, lat)
            except ServiceBusy:
                pass
            except DetectError as e:
                if e.code not in ("no_frame", "stale_frame", "timeout"):
                    raise
            if time.monotonic() > deadline:
                raise DetectError("timeout", f"no reply for frame {frame_id!r} within {self.timeout} s")
            time.sleep(0.01)


def choose(result: DetectResult, failed: list[np.ndarray], radius: float = 0.03) -> Detection | None:
    """The object to pick next: the one nearest the robot base (base-frame distance) among those with the fewest
    failed picks within ``radius`` metres of their position (``failed``: where picks failed), so that an object
    the hand could not reach past a neighbour waits until the neighbour is gone; never one that failed twice."""
    def fails(o: Detection) -> int:
        return sum(np.linalg.norm(np.asarray(o.position) - f) < radius for f in failed)

    ranked = [(fails(o), o.distance, i) for i, o in enumerate(result.objects)]
    best = min((r for r in ranked if r[0] < 2), default=None)
    return None if best is None else result.objects[best[2]]
