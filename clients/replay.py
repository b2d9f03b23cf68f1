"""A stand-in camera driver: publish a folder of NAME-color.png / NAME-depth.png frames (and its camera.json) on
``geomdet/<camera>/frames``. Reading PNGs needs OpenCV, imported only here.

    python -m geomdet.clients.replay --frames geomdet/data/mosd --fps 5 --connect tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from .session import DEFAULT_ENDPOINT, open_session
from .wire import Keys, encode_frame


Recorded = list[tuple[str, np.ndarray | None, np.ndarray]]


def load_frames(folder: str | Path, camera: str | Path | None = None) -> tuple[dict, Recorded]:
    """(camera.json dict, [(name, color RGB or None, depth uint16)]) of a frame folder, in natural name order."""
    from geomdet.frame import find_frames, read_color, read_depth

    folder = Path(folder)
    camera_path = Path(camera) if camera is not None else folder / "camera.json"
    if not camera_path.is_file():
        raise FileNotFoundError(f"no camera.json at {camera_path} (pass the camera file explicitly)")
    cam = json.loads(camera_path.read_text())
    frames = [(name, read_color(c) if c is not None else None, read_depth(d)) for name, c, d in find_frames(folder)]
    return cam, frames


def replay(session: zenoh.Session, key: str, camera: dict, frames: list, fps: float, stop: threading.Event,
           loop: bool = True) -> int:
    """Publish `load_frames` output on ``key`` at ``fps`` (stamped with the publish time) until ``stop`` is set
    (or once through when ``loop`` is false). Returns the number of frames published."""
    period = 1.0 / fps
    n, t_next = 0, time.monotonic()
    while not stop.is_set():
        name, color, depth = frames[n % len(frames)]
        session.put(key, encode_frame(color, depth, camera, frame_id=name, stamp=time.time()))
        n += 1
        if not loop and n == len(frames):
            break
        t_next += period
        stop.wait(max(0.0, t_next - time.monotonic()))
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m geomdet.clients.replay", description=__doc__.split("\n")[0])
    p.add_argument("--frames", required=True, metavar="DIR", help="folder of NAME-color.png / NAME-depth.png")
    p.add_argument("--camera", metavar="JSON", help="camera.json (default DIR/camera.json)")
    p.add_argument("--camera-id", default="cam0")
    p.add_argument("--fps", type=float, default=5.0)
    p.add_argument("--once", action="store_true", help="publish each frame once, then exit")
    p.add_argument("--connect", nargs="*", default=[DEFAULT_ENDPOINT], metavar="ENDPOINT")
    args = p.parse_args(argv)
    stop = threading.Event()
    with open_session(connect=args.connect) as session:
        try:
            cam, frames = load_frames(args.frames, args.camera)
            n = replay(session, Keys(args.camera_id).frames, cam, frames, args.fps, stop, loop=not args.once)
        except KeyboardInterrupt:
            return 0
    print(f"published {n} frames", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
