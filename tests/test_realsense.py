"""`geomdet camera realsense`: frame conversion on synthetic librealsense-shaped arrays, through geomdet's wire
format into a pipeline Frame; without a device the command exits at once with a clear message."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from geomdet.camera import CameraModel
from geomdet.clients.wire import decode_frame, encode_frame
from geomdet.frame import Frame
from geomdet.io.realsense import camera_json, frame_arrays


def test_bgr_and_rgba_buffers_become_rgb_and_depth_keeps_its_units():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    z16 = rng.integers(0, 4000, (48, 64), dtype=np.uint16)
    for fmt, buf in (("rgb8", rgb), ("bgr8", rgb[:, :, ::-1]), ("rgba8", np.dstack([rgb, np.full((48, 64), 255,
                                                                                                  np.uint8)])),
                     ("bgra8", np.dstack([rgb[:, :, ::-1], np.zeros((48, 64), np.uint8)]))):
        color, depth = frame_arrays(buf, z16, fmt)
        assert np.array_equal(color, rgb) and color.flags.c_contiguous, fmt
        assert np.array_equal(depth, z16) and not np.shares_memory(depth, z16)
    cam = camera_json(64, 48, 60.5, 60.25, 31.7, 23.9, 0.00025)  # a D4xx at 0.25 mm depth units
    wf = decode_frame(encode_frame(color, depth, cam, frame_id="000001", stamp=12.5))
    frame = Frame.from_arrays(wf.depth, wf.color, wf.camera)
    assert wf.camera == CameraModel.from_dict(cam) and wf.camera.registered
    assert np.allclose(frame.depth, z16.astype(np.float32) * np.float32(0.00025))
    assert np.array_equal(frame.color, rgb)


def test_bad_buffers_are_named():
    with pytest.raises(ValueError, match="not aligned to colour"):
        frame_arrays(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 6), np.uint16))
    with pytest.raises(ValueError, match="z16 depth must be HxW uint16"):
        frame_arrays(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match="'yuyv' is not one of"):
        frame_arrays(np.zeros((4, 5, 2), np.uint8), np.zeros((4, 5), np.uint16), "yuyv")
    with pytest.raises(ValueError, match="depth scale must be positive"):
        camera_json(64, 48, 60, 60, 32, 24, 0.0)


@pytest.mark.slow
def test_without_a_device_the_driver_exits_with_a_clear_message():
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "camera", "realsense", "--camera-id", "cam0"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no RealSense camera found" in p.stderr, p.stderr
    assert time.monotonic() - t0 < 120
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "camera", "realsense", "--camera-id", "a/b"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "camera id must be" in p.stderr, p.stderr
