"""A pick-and-place loop: ask the service what is on the table, pick the nearest object of a wanted class, print
the grasp target (centroid, approach straight down the table normal from a pre-grasp point above it).

Run it against a served folder of frames (the service replays them as a camera driver would publish them):

    geomdet serve --replay geomdet/data/mosd &
    python -m geomdet.clients.examples.arm_controller --want object --count 5
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

from geomdet.clients import DEFAULT_ENDPOINT, DetectClient, DetectError, Detection, Plane, ServiceBusy

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Grasp:
    """Where the gripper goes (metres, depth-camera frame): ``pre_grasp`` is ``clearance`` above the object along
    the table normal; the gripper then moves along ``approach`` (minus the normal) to ``position``."""

    label: str
    position: Vec3
    approach: Vec3
    pre_grasp: Vec3
    height_above_table: float


def grasp_target(obj: Detection, plane: Plane, clearance: float = 0.10) -> Grasp:
    """Grasp an object at its centroid, approaching from above along the table normal."""
    up = plane.normal  # unit normal, pointing away from the table toward the camera
    pre = tuple(p + clearance * n for p, n in zip(obj.position, up))
    return Grasp(obj.label, obj.position, tuple(-n for n in up), pre, plane.height(obj.position))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--camera-id", default="cam0")
    p.add_argument("--connect", nargs="*", default=[DEFAULT_ENDPOINT], metavar="ENDPOINT")
    p.add_argument("--want", nargs="*", default=[], metavar="CLASS", help="classes to pick (default: any)")
    p.add_argument("--count", type=int, default=0, help="picks to plan before stopping (default: forever)")
    p.add_argument("--period", type=float, default=0.5, help="seconds the arm 'moves' between picks")
    p.add_argument("--max-age", type=float, default=2.0, help="refuse frames older than this (seconds)")
    args = p.parse_args(argv)

    with DetectClient(args.camera_id, connect=args.connect) as client:
        client.wait_for_service(timeout=30)
        planned = 0
        while args.count <= 0 or planned < args.count:
            try:
                result = client.detect_latest(classes=args.want or None, max_age=args.max_age)
            except ServiceBusy:
                time.sleep(0.05)
                continue
            except DetectError as e:
                if e.code not in ("no_frame", "stale_frame"):
                    raise
                print(f"waiting for the camera: {e.message}", flush=True)
                time.sleep(0.5)
                continue
            target = result.nearest(*args.want)
            if target is None or result.plane is None:
                print(f"[{result.frame_id}] nothing to pick", flush=True)
            else:
                g = grasp_target(target, result.plane)
                print(f"[{result.frame_id}] pick {g.label} ({target.score:.2f}) at {_v(g.position)} m, "
                      f"{g.height_above_table:.3f} m above the table: pre-grasp {_v(g.pre_grasp)}, "
                      f"approach {_v(g.approach)}", flush=True)
                planned += 1
            time.sleep(args.period)
    return 0


def _v(v) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


if __name__ == "__main__":
    sys.exit(main())
