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
    clearance: float = 0.12

    def tilted(self, approach) -> "Grasp":
        """The same grasp along another approach direction (unit, base frame): the pre-grasp point lies
        ``clearance`` back from the top along it."""
        a = np.asarray(approach, dtype=np.float64)
        return Grasp(self.label, self.position, self.top, a, self.top - self.clearance * a, self.height,
                     self.obstacles, self.clearance)

    def lowest(self, normal) -> np.ndarray:
        """The deepest point of the descent (base frame): 1.5 cm above the table along the approach."""
        n = np.asarray(normal, dtype=np.float64)
        depth = max(self.height - 0.015, 0.0) / max(float(-self.approach @ n), 0.5)
        return self.top + depth * self.approach


def plan_grasp(obj: Detection, plane: Plane, others=(), clearance: float = 0.12, retry: bool = False) -> Grasp:
    """Grasp an object from above, aimed at its 3D box's centre (the middle of what the camera sees, less biased
    toward the camera than the centroid of the visible points), or with ``retry`` (a pick failed there before)
    at the centroid of its visible points, so as not to repeat the failed move; the top is the aim's foot on
    the table plus the object's height (extent[2]) along the normal; the pre-grasp point is ``clearance`` above
    the top."""
    n = np.asarray(plane.normal, dtype=np.float64)
    p = np.asarray(obj.position if retry else obj.box3d.center, dtype=np.float64)
    height = obj.extent[2] if obj.extent is not None else 2 * plane.height(obj.position)
    top = p - plane.height(p) * n + height * n
    boxes = [obstacle(o, plane) for o in others if o is not obj]
    return Grasp(obj.label, np.asarray(obj.position, dtype=np.float64), top, -n, top + clearance * n, float(height),
                 boxes, clearance)


def approaches(normal, tilts=(np.radians(25.0), np.radians(40.0)), azimuths: int = 8) -> list[np.ndarray]:
    """Approach directions for the cup (unit vectors, base frame): straight down the table's unit ``normal``
    first, then tilted from it by each of ``tilts`` (radians) toward ``azimuths`` evenly spaced directions along
    the table.
    A tilted approach keeps the hand, which trails behind the cup, off the neighbours on the other side; the
    cup still meets an upward face within the seal's 45 degrees."""
    n = np.asarray(normal, dtype=np.float64)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    out = [-n]
    for t in tilts:
        for phi in np.linspace(0.0, 2 * np.pi, azimuths, endpoint=False):
            out.append(-np.cos(t) * n + np.sin(t) * (np.cos(phi) * e1 + np.sin(phi) * e2))
    return out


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


def crowded(obj: Detection, others, plane: Plane, gap: float = 0.05, taller: float = 0.02) -> bool:
    """Whether a neighbour more than ``taller`` metres higher stands within ``gap`` metres of the object's
    centre (horizontally, past the neighbour's radius): the hand, coming down to the object's top, would pass
    beside it. Cylinders from the replies (see `obstacle`)."""
    centre, _, top = obstacle(obj, plane)
    return any(np.linalg.norm(c - centre) - r < gap and t > top + taller
               for c, r, t in (obstacle(o, plane) for o in others if o is not obj))


def failures_at(obj: Detection, failed: list[np.ndarray], radius: float = 0.03) -> int:
    """How many of the failed picks (their aimed positions, ``failed``) lie within ``radius`` metres of the
    object's position."""
    return int(sum(np.linalg.norm(np.asarray(obj.position) - f) < radius for f in failed))


def choose(result: DetectResult, failed: list[np.ndarray], radius: float = 0.03) -> Detection | None:
    """The object to pick next: the one nearest the robot base (base-frame distance) among those with the fewest
    failed picks within ``radius`` metres of their position (``failed``: where picks failed), so that an object
    the hand could not reach past a neighbour waits until the neighbour is gone, and among those the ones no
    taller neighbour crowds (`crowded`) first; never one that failed twice."""
    objs = result.objects
    ranked = [(failures_at(o, failed, radius), result.plane is not None and crowded(o, objs, result.plane), o.distance, i)
              for i, o in enumerate(objs)]
    best = min((r for r in ranked if r[0] < 2), default=None)
    return None if best is None else objs[best[3]]
