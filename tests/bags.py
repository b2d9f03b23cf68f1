"""Write real RGB-D bags with rosbags' own writers (rosbag2 MCAP and sqlite3, ROS 1) from PNG frames, as a
RealSense driver records them: colour on /camera/color/image_raw, depth aligned to colour on
/camera/aligned_depth_to_color/image_raw, CameraInfo on /camera/color/camera_info."""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

COLOR = "/camera/color/image_raw"
DEPTH = "/camera/aligned_depth_to_color/image_raw"
INFO = "/camera/color/camera_info"
T0_NS = 1_700_000_000_000_000_000


def _store(storage: str):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)


def _header(ts, storage: str, stamp_ns: int, frame_id: str):
    T = ts.types
    if storage == "ros1":
        return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)


def image_msg(ts, storage, stamp_ns, frame_id, arr, encoding):
    arr = np.ascontiguousarray(arr)
    h, w = arr.shape[:2]
    c = arr.shape[2] if arr.ndim == 3 else 1
    return ts.types["sensor_msgs/msg/Image"](header=_header(ts, storage, stamp_ns, frame_id), height=h, width=w,
                                             encoding=encoding, is_bigendian=0, step=w * c * arr.itemsize,
                                             data=arr.reshape(-1).view(np.uint8))


def compressed_msg(ts, storage, stamp_ns, frame_id, fmt, data: bytes):
    return ts.types["sensor_msgs/msg/CompressedImage"](header=_header(ts, storage, stamp_ns, frame_id), format=fmt,
                                                       data=np.frombuffer(data, np.uint8))


def info_msg(ts, storage, stamp_ns, frame_id, cam: dict):
    T = ts.types
    k = np.array([cam["fx"], 0, cam["cx"], 0, cam["fy"], cam["cy"], 0, 0, 1], np.float64)
    p = np.array([cam["fx"], 0, cam["cx"], 0, 0, cam["fy"], cam["cy"], 0, 0, 0, 1, 0], np.float64)
    mats = ({"D": np.zeros(5), "K": k, "R": np.eye(3).ravel(), "P": p} if storage == "ros1" else
            {"d": np.zeros(5), "k": k, "r": np.eye(3).ravel(), "p": p})
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](header=_header(ts, storage, stamp_ns, frame_id), height=cam["height"],
                                           width=cam["width"], distortion_model="plumb_bob", **mats, binning_x=0,
                                           binning_y=0, roi=roi)


def write_rgbd_bag(path: Path, frames: list[tuple[np.ndarray, np.ndarray]], cam: dict, storage: str = "mcap",
                   color: str = "rgb8", depth: str = "16UC1", color_lag_ns: int = 3_000_000,
                   period_ns: int = 100_000_000, extra_depth: int = 0) -> Path:
    """frames: [(RGB uint8, depth uint16 mm)]. color: rgb8 | bgr8 | mono8 | jpeg | png; depth: 16UC1 | 32FC1 |
    compressedDepth. Colour is stamped ``color_lag_ns`` after its depth; ``extra_depth`` depth-only messages are
    appended (they have no colour partner)."""
    ts = _store(storage)
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap"
                        else StoragePlugin.SQLITE3)
    C, D, I_ = ("sensor_msgs/msg/CompressedImage" if color in ("jpeg", "png") else "sensor_msgs/msg/Image",
                "sensor_msgs/msg/CompressedImage" if depth == "compressedDepth" else "sensor_msgs/msg/Image",
                "sensor_msgs/msg/CameraInfo")
    ser = ts.serialize_ros1 if storage == "ros1" else ts.serialize_cdr
    color_topic = COLOR + ("/compressed" if color in ("jpeg", "png") else "")
    depth_topic = DEPTH + ("/compressedDepth" if depth == "compressedDepth" else "")
    with writer:
        cc = writer.add_connection(color_topic, C, typestore=ts)
        dc = writer.add_connection(depth_topic, D, typestore=ts)
        ic = writer.add_connection(INFO, I_, typestore=ts)
        fid = "camera_color_optical_frame"
        stamps = [T0_NS + i * period_ns for i in range(len(frames) + extra_depth)]
        for i, t in enumerate(stamps):
            rgb, dep = frames[min(i, len(frames) - 1)]
            writer.write(ic, t, ser(info_msg(ts, storage, t, fid, cam), I_))
            if depth == "16UC1":
                dmsg = image_msg(ts, storage, t, fid, dep, "16UC1")
            elif depth == "32FC1":
                dmsg = image_msg(ts, storage, t, fid, dep.astype(np.float32) * np.float32(0.001), "32FC1")
            else:
                ok, png = cv2.imencode(".png", dep)
                dmsg = compressed_msg(ts, storage, t, fid, "16UC1; compressedDepth png",
                                      struct.pack("<iff", 1, 0.0, 0.0) + png.tobytes())
            writer.write(dc, t, ser(dmsg, D))
            if i >= len(frames):
                continue
            tc = t + color_lag_ns
            if color in ("rgb8", "bgr8", "mono8"):
                arr = {"rgb8": rgb, "bgr8": rgb[:, :, ::-1], "mono8": cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)}[color]
                cmsg = image_msg(ts, storage, tc, fid, arr, color)
            else:
                bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
                ok, buf = cv2.imencode("." + ("jpg" if color == "jpeg" else "png"), bgr)
                cmsg = compressed_msg(ts, storage, tc, fid, f"rgb8; {color} compressed bgr8", buf.tobytes())
            writer.write(cc, tc, ser(cmsg, C))
    return path
