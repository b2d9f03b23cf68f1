"""`geomdet camera realsense`: an Intel RealSense as a geomdet camera driver (pyrealsense2,
``pip install 'geomdet[realsense]'``).

Colour (rgb8) and depth (z16) stream at the camera's rate; depth is aligned to colour by librealsense
(``rs.align``), so camera.json is the colour intrinsics with the device's depth scale (registered). Each frame
goes out on ``geomdet/<camera-id>/frames`` in geomdet's wire format, where `geomdet serve` picks it up for
``detect_latest`` queries.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

import numpy as np

log = logging.getLogger("geomdet.io.realsense")
WAIT_MS = 5000  # longest wait for a frameset before the driver gives up (the camera stopped streaming)


class CameraUnavailable(RuntimeError):
    """No pyrealsense2, no device, or the device stopped delivering frames."""


def camera_json(width: int, height: int, fx: float, fy: float, ppx: float, ppy: float, depth_scale: float) -> dict:
    """camera.json of depth aligned to colour: the colour intrinsics (pixels) and the depth unit (metres)."""
    if not depth_scale > 0:
        raise ValueError(f"depth scale must be positive metres per unit, got {depth_scale}")
    return {"width": int(width), "height": int(height), "fx": float(fx), "fy": float(fy), "cx": float(ppx),
            "cy": float(ppy), "depth_scale": float(depth_scale)}


def frame_arrays(color: np.ndarray, depth: np.ndarray, color_format: str = "rgb8") -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 HxWx3, depth uint16 HxW) from librealsense's buffers: colour rgb8 / bgr8 / rgba8 / bgra8, depth
    z16 aligned to colour. Copies, so the frameset can be released."""
    color, depth = np.asarray(color), np.asarray(depth)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"z16 depth must be HxW uint16, got {depth.dtype} shape {depth.shape}")
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
    if color_format not in channels:
        raise ValueError(f"colour format {color_format!r} is not one of {', '.join(channels)}")
    if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != channels[color_format]:
        raise ValueError(f"{color_format} colour must be HxWx{channels[color_format]} uint8, got {color.dtype} "
                         f"shape {color.shape}")
    if color.shape[:2] != depth.shape:
        raise ValueError(f"depth {depth.shape[1]}x{depth.shape[0]} is not aligned to colour "
                         f"{color.shape[1]}x{color.shape[0]}")
    rgb = color[:, :, 2::-1] if color_format.startswith("bgr") else color[:, :, :3]
    return np.ascontiguousarray(rgb), depth.copy()


def open_camera(serial: str | None, width: int, height: int, fps: int):
    """(pipeline, align, camera.json dict) of a started RealSense. Raises CameraUnavailable."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise CameraUnavailable("the RealSense driver needs pyrealsense2: pip install 'geomdet[realsense]'") from None
    devices = rs.context().query_devices()
    serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
    if not serials:
        raise CameraUnavailable("no RealSense camera found (is it plugged in, on USB 3, and not used by another "
                                "program?)")
    if serial is not None and serial not in serials:
        raise CameraUnavailable(f"no RealSense with serial {serial}; connected: {', '.join(serials)}")
    cfg = rs.config()
    if serial is not None:
        cfg.enable_device(serial)
    cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
    cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    pipe = rs.pipeline()
    try:
        profile = pipe.start(cfg)
    except RuntimeError as e:
        raise CameraUnavailable(f"cannot start {width}x{height} @ {fps} Hz colour + depth: {e}") from None
    scale = profile.get_device().first_depth_sensor().get_depth_scale()
    intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
    if any(abs(c) > 1e-9 for c in intr.coeffs):
        log.warning("colour stream reports distortion %s (model %s); geomdet assumes a pinhole", intr.coeffs,
                    intr.model)
    return pipe, rs.align(rs.stream.color), camera_json(intr.width, intr.height, intr.fx, intr.fy, intr.ppx,
                                                        intr.ppy, scale)


def stream(session, key: str, pipe, align, camera: dict, stop: threading.Event) -> int:
    """Publish aligned framesets on ``key`` until ``stop``; returns frames sent. Raises CameraUnavailable when the
    camera stops delivering."""
    from geomdet.clients.wire import encode_frame

    n = 0
    while not stop.is_set():
        try:
            frames = align.process(pipe.wait_for_frames(WAIT_MS))
        except RuntimeError as e:
            raise CameraUnavailable(f"no frames from the RealSense for {WAIT_MS / 1000:g} s: {e}") from None
        c, d = frames.get_color_frame(), frames.get_depth_frame()
        if not c or not d:
            continue
        color, depth = frame_arrays(np.asanyarray(c.get_data()), np.asanyarray(d.get_data()))
        session.put(key, encode_frame(color, depth, camera, frame_id=f"{n:06d}", stamp=c.get_timestamp() / 1e3))
        n += 1
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    from geomdet.clients.session import DEFAULT_ENDPOINT

    p.add_argument("driver", choices=["realsense"], help="camera driver")
    p.add_argument("--serial", help="device serial number (default: the only connected camera)")
    p.add_argument("--camera-id", default="cam0", help="publish on geomdet/<id>/frames (default cam0)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--connect", nargs="*", default=[DEFAULT_ENDPOINT], metavar="ENDPOINT",
                   help=f"zenoh endpoints of the service (default {DEFAULT_ENDPOINT})")


def run(args) -> int:
    from geomdet.clients.session import open_session
    from geomdet.clients.wire import Keys

    logging.basicConfig(level=logging.INFO, format="%(asctime)s geomdet camera: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        key = Keys(args.camera_id).frames
        pipe, align, camera = open_camera(args.serial, args.width, args.height, args.fps)
    except (CameraUnavailable, ValueError) as e:
        print(f"geomdet camera: error: {e}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    try:
        with open_session(connect=args.connect) as session:
            log.info("streaming %dx%d @ %d Hz on %s", camera["width"], camera["height"], args.fps, key)
            n = stream(session, key, pipe, align, camera, stop)
    except CameraUnavailable as e:
        print(f"geomdet camera: error: {e}", file=sys.stderr)
        return 2
    finally:
        pipe.stop()
    log.info("sent %d frames in %.1f s", n, time.monotonic() - t0)
    return 0
