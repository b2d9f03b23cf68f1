"""sensor_msgs Image / CompressedImage / CameraInfo <-> numpy arrays and camera.json, for ROS 1 and ROS 2.

Messages are the dataclasses rosbags' typestores build (ROS 2 names CameraInfo's matrices ``k``/``d``, ROS 1
``K``/``D``; both are read). Depth follows REP 118: ``16UC1`` in millimetres, ``32FC1`` in metres.
Colour comes out as HxWx3 uint8 RGB, depth as HxW uint16 (millimetres) or float32 (metres).
"""
from __future__ import annotations

import struct

import numpy as np

from geomdet.camera import CameraModel, Intrinsics

# encoding -> (numpy dtype, channels)
ENCODINGS = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
             "mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "8UC3": (np.uint8, 3), "mono16": (np.uint16, 1),
             "16UC1": (np.uint16, 1), "32FC1": (np.float32, 1)}
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC3")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
DEPTH_SCALE_16UC1 = 0.001  # REP 118: 16-bit depth images are millimetres
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class ImageError(ValueError):
    """A message cannot be turned into a colour or depth image (unknown encoding, wrong size, bad data)."""


def image_to_array(msg) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) or (H, W, C) array in the message's own encoding (rows padded by ``step`` are
    cut, big-endian data swapped)."""
    enc = msg.encoding
    if enc not in ENCODINGS:
        raise ImageError(f"unknown image encoding {enc!r}; geomdet reads {', '.join(ENCODINGS)}")
    dtype, channels = ENCODINGS[enc]
    h, w = int(msg.height), int(msg.width)
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * channels * dt.itemsize
    data = np.frombuffer(memoryview(msg.data), np.uint8)
    step = int(msg.step) or row
    if step < row or len(data) < step * (h - 1) + row:
        raise ImageError(f"{enc} image {w}x{h} needs {row} bytes a row and {step} * {h} bytes, got step {msg.step} "
                         f"and {len(data)} bytes")
    rows = np.lib.stride_tricks.as_strided(data, (h, row), (step, 1))
    arr = np.ascontiguousarray(rows).view(dt).reshape((h, w, channels) if channels > 1 else (h, w))
    return arr.astype(dt.newbyteorder("="), copy=False)


def to_rgb(arr: np.ndarray, encoding: str) -> np.ndarray:
    """An image in ``encoding`` -> HxWx3 uint8 RGB."""
    if encoding not in COLOR_ENCODINGS:
        raise ImageError(f"{encoding!r} is not a colour encoding; use one of {', '.join(COLOR_ENCODINGS)}")
    if arr.ndim == 2:
        return np.repeat(arr[:, :, None], 3, axis=2)
    if encoding in ("bgr8", "bgra8"):
        return np.ascontiguousarray(arr[:, :, 2::-1])
    return np.ascontiguousarray(arr[:, :, :3])


def color_image(msg) -> np.ndarray:
    """sensor_msgs/Image or CompressedImage -> HxWx3 uint8 RGB."""
    if hasattr(msg, "encoding"):
        return to_rgb(image_to_array(msg), msg.encoding)
    import cv2

    img = cv2.imdecode(np.frombuffer(memoryview(msg.data), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError(f"cannot decode compressed colour image (format {msg.format!r})")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def depth_image(msg) -> np.ndarray:
    """sensor_msgs/Image (16UC1/mono16 millimetres, 32FC1 metres) or a compressedDepth CompressedImage ->
    uint16 millimetres or float32 metres."""
    if hasattr(msg, "encoding"):
        if msg.encoding not in DEPTH_ENCODINGS:
            raise ImageError(f"{msg.encoding!r} is not a depth encoding; use one of {', '.join(DEPTH_ENCODINGS)}")
        return image_to_array(msg)
    return decode_compressed_depth(bytes(memoryview(msg.data)), msg.format)


def decode_compressed_depth(data: bytes, fmt: str) -> np.ndarray:
    """image_transport's compressedDepth: a 12-byte header (int32 format, float32 quantisation A, B) and a PNG
    (older writers: the PNG alone). ``16UC1`` holds millimetres as they are; ``32FC1`` holds inverse depth,
    metres = A / (value - B), value 0 = invalid."""
    import cv2

    head = fmt.split(";")[0].strip()
    if "compressedDepth" not in fmt:
        raise ImageError(f"compressed depth format {fmt!r} is not image_transport's compressedDepth")
    if data[:8] == PNG_MAGIC:
        png, quant = data, None
    elif data[12:20] == PNG_MAGIC:
        png, quant = data[12:], struct.unpack("<iff", data[:12])[1:]
    else:
        raise ImageError(f"compressedDepth message ({fmt!r}) holds no PNG (RVL is not supported)")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_ANYDEPTH)
    if img is None or img.dtype != np.uint16:
        raise ImageError(f"cannot decode the compressedDepth PNG of a {fmt!r} message")
    if head in ("16UC1", "mono16"):
        return img
    if head == "32FC1":
        if quant is None:
            raise ImageError("32FC1 compressedDepth message has no quantisation header")
        a, b = quant
        out = np.zeros(img.shape, np.float32)
        valid = img > 0
        out[valid] = a / (img[valid].astype(np.float32) - b)
        return out
    raise ImageError(f"compressedDepth of {head!r} is not supported; use 16UC1 or 32FC1")


def encode_compressed_depth(depth: np.ndarray) -> tuple[str, bytes]:
    """(format, data) of a 16UC1 compressedDepth message as image_transport writes it (header + PNG)."""
    import cv2

    if depth.dtype != np.uint16:
        raise ImageError(f"compressedDepth encoding here takes uint16 millimetres, got {depth.dtype}")
    ok, png = cv2.imencode(".png", depth)
    if not ok:
        raise ImageError("cannot PNG-encode the depth image")
    return "16UC1; compressedDepth png", struct.pack("<iff", 1, 0.0, 0.0) + png.tobytes()


def array_to_image_fields(arr: np.ndarray, encoding: str) -> dict:
    """The height/width/encoding/is_bigendian/step/data fields of a sensor_msgs/Image holding ``arr``."""
    if encoding not in ENCODINGS:
        raise ImageError(f"unknown image encoding {encoding!r}")
    dtype, channels = ENCODINGS[encoding]
    arr = np.ascontiguousarray(arr, dtype=dtype)
    if (arr.shape[2] if arr.ndim == 3 else 1) != channels:
        raise ImageError(f"{encoding} needs {channels} channels, got an array of shape {arr.shape}")
    h, w = arr.shape[:2]
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
            "step": w * channels * arr.itemsize, "data": arr.reshape(-1).view(np.uint8)}


def stamp_seconds(header) -> float:
    """A std_msgs/Header's stamp in seconds (ROS 1 ``secs/nsecs`` and ROS 2 ``sec/nanosec`` both read)."""
    s = header.stamp
    return float(getattr(s, "sec", 0)) + 1e-9 * float(getattr(s, "nanosec", 0))


def info_intrinsics(msg) -> Intrinsics:
    """sensor_msgs/CameraInfo -> pinhole Intrinsics (from K; distortion is not applied, see camera_from_info)."""
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64)
    if k.shape != (9,) or k[0] <= 0 or k[4] <= 0:
        raise ImageError(f"CameraInfo K must hold 9 numbers with positive focal lengths, got {k.tolist()}")
    return Intrinsics(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))


def info_distortion(msg) -> list[float]:
    """CameraInfo's distortion coefficients D (empty when none)."""
    return [float(x) for x in (msg.d if hasattr(msg, "d") else msg.D)]


def camera_from_info(color_info, depth_info=None, depth_to_color: np.ndarray | None = None,
                     depth_scale: float = DEPTH_SCALE_16UC1) -> CameraModel:
    """A CameraModel (camera.json) from CameraInfo messages.

    With only ``color_info`` the depth is taken as registered to colour (an aligned-depth topic). With both, the
    depth camera's intrinsics come from ``depth_info`` and ``depth_to_color`` (4x4, metres) is required unless the
    two are the same camera. Rectified images are expected: distortion is reported by the caller, not undone.
    """
    color = info_intrinsics(color_info)
    if depth_info is None:
        return CameraModel(depth=color, depth_scale=depth_scale)
    depth = info_intrinsics(depth_info)
    if depth == color and depth_to_color is None:
        return CameraModel(depth=depth, depth_scale=depth_scale)
    if depth_to_color is None:
        raise ImageError(f"colour ({color.width}x{color.height}, fx {color.fx:g}) and depth ({depth.width}x"
                         f"{depth.height}, fx {depth.fx:g}) are different cameras and no depth->colour transform "
                         f"is known: use an aligned depth topic, or pass --camera camera.json")
    return CameraModel(depth=depth, depth_scale=depth_scale, color=color, depth_to_color=depth_to_color)
