"""RGB-D frames from recorded ROS data: rosbag2 (MCAP or sqlite3) and ROS 1 ``.bag`` files, read with rosbags.

Colour (sensor_msgs/Image or CompressedImage) and depth (Image 16UC1/32FC1 or compressedDepth) messages are
paired by header stamp within a tolerance; CameraInfo becomes the camera model (camera.json). An aligned-depth
topic (RealSense ``aligned_depth_to_color``, Azure Kinect ``depth_to_rgb``, OpenNI ``depth_registered``, or a
depth topic without its own CameraInfo) is taken as registered to colour. Topics left out are chosen when the
bag holds one plausible candidate.
"""
from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from geomdet.camera import CameraModel

from .pairing import PairStats, pair_by_stamp
from .ros_images import ImageError, camera_from_info, color_image, depth_image, info_distortion, stamp_seconds

log = logging.getLogger("geomdet.io.bag")

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
TF_STATIC = "tf2_msgs/msg/TFMessage"
DEFAULT_TOLERANCE_S = 0.02


class BagError(ValueError):
    """A bag cannot give frames: unreadable, a topic missing or ambiguous, no colour/depth pairs."""


@dataclass(frozen=True)
class BagTopics:
    """The topics frames are read from; ``color`` None for depth-only bags, ``info`` the colour (or, without
    colour, depth) CameraInfo, ``depth_info`` the depth camera's own CameraInfo when depth is not aligned."""

    depth: str
    color: str | None
    info: str | None
    depth_info: str | None = None


@dataclass
class BagFrame:
    """One colour/depth pair: name ``frame000123``, stamps in seconds, colour RGB uint8 (or None), depth uint16
    millimetres or float32 metres."""

    name: str
    stamp: float
    color_stamp: float | None
    color: np.ndarray | None
    depth: np.ndarray


def is_bag(path: str | Path) -> bool:
    """True for a ROS 1 ``.bag`` file, a rosbag2 folder (metadata.yaml) or a rosbag2 ``.mcap`` / ``.db3`` file."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.suffix in (".bag", ".mcap", ".db3"))


def open_reader(path: str | Path):
    """An opened rosbags AnyReader (rosbag2 folder or file, ROS 1 bag). Raises BagError."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise BagError("reading bags needs rosbags: pip install 'geomdet[ros]'") from None
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag not found: {p}")
    if p.is_file() and p.suffix in (".mcap", ".db3") and (p.parent / "metadata.yaml").is_file():
        p = p.parent
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as e:  # rosbags raises its own error types per format
        raise BagError(f"cannot read bag {p}: {type(e).__name__}: {e}") from None
    return reader


def _topics_of(reader, types: tuple[str, ...]) -> list[str]:
    return sorted({c.topic for c in reader.connections if c.msgtype in types})


def _sibling_info(topic: str, infos: list[str]) -> str | None:
    """The CameraInfo published beside an image topic (``/cam/color/image_raw[/compressed]`` ->
    ``/cam/color/camera_info``)."""
    parts = topic.rstrip("/").split("/")
    while parts and parts[-1] in ("compressed", "compressedDepth"):
        parts.pop()
    for cut in (1, 2):
        if len(parts) > cut:
            cand = "/".join(parts[:-cut] + ["camera_info"])
            if cand in infos:
                return cand
    return None


ALIGNED_HINTS = ("aligned", "depth_to_rgb", "depth_to_color", "depth_registered")  # RealSense, Azure Kinect, OpenNI


def _aligned(topic: str) -> bool:
    """A depth topic registered to the colour camera, by the names common drivers give it."""
    return any(h in topic.lower() for h in ALIGNED_HINTS)


def _pick(kind: str, given: str | None, candidates: list[str], available: list[str]) -> str:
    if given is not None:
        if given not in available:
            raise BagError(f"{kind} topic {given!r} is not an image topic of this bag; image topics: "
                           f"{', '.join(available) or 'none'}")
        return given
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise BagError(f"no {kind} image topic found; image topics: {', '.join(available) or 'none'} "
                       f"(name one with --{kind}-topic)")
    raise BagError(f"several {kind} image topics: {', '.join(candidates)}; name one with --{kind}-topic")


def choose_topics(reader, color: str | None = None, depth: str | None = None, info: str | None = None) -> BagTopics:
    """Resolve the topics: given ones are checked, missing ones chosen (aligned depth and raw images preferred).
    ``color='none'`` reads depth only."""
    images = _topics_of(reader, (IMAGE, COMPRESSED))
    infos = _topics_of(reader, (INFO,))
    raw = set(_topics_of(reader, (IMAGE,)))
    deps = [t for t in images if "depth" in t.lower()]
    if len(deps) > 1 and any(_aligned(t) for t in deps):
        deps = [t for t in deps if _aligned(t)]
    if len(deps) > 1 and any(t in raw for t in deps):
        deps = [t for t in deps if t in raw]
    depth = _pick("depth", depth, deps, images)
    if color == "none":
        color = None
    else:
        cols = [t for t in images if "depth" not in t.lower() and "ir" not in t.lower().split("/")
                and "infra" not in t.lower()]
        if len(cols) > 1 and any(t in raw for t in cols):
            cols = [t for t in cols if t in raw]
        if color is None and not cols:
            color = None
        else:
            color = _pick("color", color, cols, images)
    if info is not None and info not in infos:
        raise BagError(f"info topic {info!r} is not a CameraInfo topic of this bag; CameraInfo topics: "
                       f"{', '.join(infos) or 'none'}")
    depth_info = _sibling_info(depth, infos)
    if info is None:
        info = _sibling_info(color, infos) if color is not None else depth_info
    aligned = _aligned(depth) or color is None or depth_info is None or depth_info == info
    return BagTopics(depth=depth, color=color, info=info, depth_info=None if aligned else depth_info)


def _first_message(reader, topic: str):
    conns = [c for c in reader.connections if c.topic == topic]
    for conn, _, raw in reader.messages(connections=conns) if conns else ():
        return reader.deserialize(raw, conn.msgtype)
    raise BagError(f"topic {topic!r} holds no message")


def static_transform(reader, source: str, target: str) -> np.ndarray | None:
    """4x4 transform taking points in frame ``source`` to frame ``target`` (metres) from /tf_static, chaining
    transforms through the tree; None when the bag does not connect the two frames."""
    conns = [c for c in reader.connections if c.msgtype == TF_STATIC and c.topic.endswith("tf_static")]
    if not conns:  # rosbags reads every connection when given none
        return None
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for conn, _, raw in reader.messages(connections=conns):
        for t in reader.deserialize(raw, conn.msgtype).transforms:
            q, p = t.transform.rotation, t.transform.translation
            x, y, z, w = q.x, q.y, q.z, q.w
            T = np.eye(4)
            T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
            T[:3, 3] = [p.x, p.y, p.z]
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            edges.setdefault(child, []).append((parent, T))  # child -> parent
            edges.setdefault(parent, []).append((child, np.linalg.inv(T)))
    source, target = source.lstrip("/"), target.lstrip("/")
    todo, seen = deque([(source, np.eye(4))]), {source}
    while todo:
        frame, T = todo.popleft()
        if frame == target:
            return T
        for nxt, step in edges.get(frame, []):
            if nxt not in seen:
                seen.add(nxt)
                todo.append((nxt, step @ T))
    return None


def read_camera(reader, topics: BagTopics) -> CameraModel:
    """The camera model from the bag's CameraInfo (and /tf_static for unaligned depth). Raises BagError."""
    if topics.info is None:
        raise BagError(f"no CameraInfo found beside {topics.color or topics.depth}; name it with --info-topic or "
                       f"pass --camera camera.json")
    info = _first_message(reader, topics.info)
    dinfo = _first_message(reader, topics.depth_info) if topics.depth_info else None
    T = None
    if dinfo is not None and dinfo.header.frame_id and info.header.frame_id:
        T = static_transform(reader, dinfo.header.frame_id, info.header.frame_id)
    for m in (info, dinfo):
        if m is not None and any(abs(x) > 1e-9 for x in info_distortion(m)):
            log.warning("CameraInfo on %s has distortion %s; geomdet assumes rectified images",
                        topics.info, info_distortion(m))
    try:
        return camera_from_info(info, dinfo, T)
    except (ImageError, ValueError) as e:
        raise BagError(str(e)) from None


def _stamp(msg, log_time_ns: int) -> float:
    s = stamp_seconds(msg.header)
    return s if s > 0 else log_time_ns * 1e-9


class BagSource:
    """Frames of one bag: ``camera``, ``topics``, ``len()`` (depth messages, an upper bound on frames), iteration
    over BagFrame pairs (the bag is read again on every iteration) and ``stats`` of the last pass.

        with BagSource("run1.mcap") as bag:
            for f in bag: ...
    """

    def __init__(self, path: str | Path, color_topic: str | None = None, depth_topic: str | None = None,
                 info_topic: str | None = None, camera: CameraModel | None = None,
                 tolerance_s: float = DEFAULT_TOLERANCE_S):
        if not tolerance_s >= 0:
            raise BagError(f"pairing tolerance must be >= 0 seconds, got {tolerance_s}")
        self.path = Path(path)
        self.tolerance_s = tolerance_s
        self.reader = open_reader(path)
        try:
            self.topics = choose_topics(self.reader, color_topic, depth_topic, info_topic)
            self.camera = camera if camera is not None else read_camera(self.reader, self.topics)
        except BaseException:
            self.reader.close()
            raise
        self.stats = PairStats()

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> "BagSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return sum(c.msgcount for c in self.reader.connections if c.topic == self.topics.depth)

    def _events(self):
        wanted = {self.topics.depth: "depth"}
        if self.topics.color is not None:
            wanted[self.topics.color] = "color"
        conns = [c for c in self.reader.connections if c.topic in wanted]
        for conn, t_ns, raw in self.reader.messages(connections=conns):
            msg = self.reader.deserialize(raw, conn.msgtype)
            yield wanted[conn.topic], _stamp(msg, t_ns), msg

    def __iter__(self) -> Iterator[BagFrame]:
        self.stats = PairStats()
        if self.topics.color is None:
            pairs = ((s, m, None, None) for _, s, m in self._events())
        else:
            pairs = pair_by_stamp(self._events(), self.tolerance_s, self.stats)
        for i, (d_stamp, d_msg, c_stamp, c_msg) in enumerate(pairs):
            if c_msg is None:
                self.stats.depth = self.stats.paired = i + 1
            try:
                depth = depth_image(d_msg)
                color = color_image(c_msg) if c_msg is not None else None
            except ImageError as e:
                raise BagError(f"{self.path}: frame {i} ({self.topics.depth}"
                               f"{', ' + self.topics.color if c_msg is not None else ''}): {e}") from None
            self._check_shapes(depth, color)
            yield BagFrame(f"frame{i:06d}", d_stamp, c_stamp, color, depth)
        if self.stats.paired == 0:
            near = self.stats.smallest_miss_s
            raise BagError(f"{self.path}: no colour/depth pair within {self.tolerance_s * 1e3:g} ms "
                           f"({self.stats.depth} depth, {self.stats.color} colour messages"
                           + (f"; the nearest stamps differ by {near * 1e3:.1f} ms" if near is not None else "")
                           + "); raise --tolerance or check the topics")

    def _check_shapes(self, depth: np.ndarray, color: np.ndarray | None) -> None:
        cam = self.camera
        if depth.shape != cam.depth.shape:
            raise BagError(f"depth images on {self.topics.depth} are {depth.shape[1]}x{depth.shape[0]} but the "
                           f"camera is {cam.depth.width}x{cam.depth.height}")
        if color is not None and color.shape[:2] != cam.color.shape:
            raise BagError(f"colour images on {self.topics.color} are {color.shape[1]}x{color.shape[0]} but the "
                           f"camera's colour is {cam.color.width}x{cam.color.height}")


def replay(bag: BagSource, session, key: str, fps: float, stop, loop: bool = True) -> int:
    """Publish the bag's pairs on ``key`` in geomdet's wire format at ``fps`` (stamped with the publish time), read
    from the bag as they go out (nothing held in memory), until ``stop`` is set (or once through without
    ``loop``); closes the bag. Returns the frames published."""
    import time

    from geomdet.clients.wire import encode_frame

    camera, n, passes, t_next = bag.camera.to_dict(), 0, 0, time.monotonic()
    try:
        while not stop.is_set():
            for f in bag:
                session.put(key, encode_frame(f.color, f.depth, camera, frame_id=f.name, stamp=time.time()))
                n += 1
                t_next += 1.0 / fps
                if stop.wait(max(0.0, t_next - time.monotonic())):
                    break
            else:
                passes += 1
                if passes == 1:
                    log.info("%s: %s", bag.path, bag.stats.summary(bag.tolerance_s))
                if loop:
                    continue
            break
    finally:
        bag.close()
    return n


def add_arguments(p) -> None:
    """The bag options shared by `geomdet detect --bag` and `geomdet serve --replay BAG`."""
    p.add_argument("--color-topic", help="colour Image/CompressedImage topic ('none': depth only; default: the "
                                         "bag's only colour image topic)")
    p.add_argument("--depth-topic", help="depth Image (16UC1 mm, 32FC1 m) or compressedDepth topic (default: the "
                                         "bag's only depth topic, aligned-to-colour preferred)")
    p.add_argument("--info-topic", help="CameraInfo of the colour camera (default: camera_info beside the colour "
                                        "topic)")
    p.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE_S,
                   help=f"largest colour/depth stamp difference to pair (seconds, default {DEFAULT_TOLERANCE_S})")
