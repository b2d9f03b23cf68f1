"""`geomdet serve --ros2`: a ROS 2 node over rmw_zenoh that detects objects in a camera's topics.

Subscribes to a colour Image (or CompressedImage, for topics ending in ``/compressed``), a depth Image (16UC1 mm,
32FC1 m, or compressedDepth) and the colour CameraInfo; pairs colour and depth by stamp; workers (one per
pipeline) detect on the newest pair (a pair replaced before a worker took it is counted as dropped) and publish,
under the output namespace (default ``/geomdet``):

    detections_3d   vision_msgs/Detection3DArray  (depth camera frame, metres)
    detections_2d   vision_msgs/Detection2DArray  (colour image, pixels)
    markers         visualization_msgs/MarkerArray (RViz)

Depth is taken as aligned to colour (e.g. RealSense ``aligned_depth_to_color``) unless a camera.json is given.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from geomdet.camera import CameraModel
from geomdet.clients.wire import WireFrame
from geomdet.frame import Frame, FrameError

from . import ros2_messages as rm
from .pairing import PairStats, StampPairer
from .ros2 import Node
from .ros_images import ImageError, camera_from_info, color_image, depth_image, stamp_seconds

log = logging.getLogger("geomdet.io.ros2")


@dataclass(frozen=True)
class Ros2Topics:
    """Input topics and the output namespace (fully qualified ROS names)."""

    color: str = "/camera/camera/color/image_raw"
    depth: str = "/camera/camera/aligned_depth_to_color/image_raw"
    info: str = "/camera/camera/color/camera_info"
    output: str = "/geomdet"


def _image_type(topic: str) -> str:
    return rm.COMPRESSED if topic.rstrip("/").rsplit("/", 1)[-1] in ("compressed", "compressedDepth") else rm.IMAGE


class Ros2Detector:
    """Detect on a ROS 2 camera's topics and publish vision_msgs / MarkerArray, on an open zenoh session.

    pipeline: ``detect(Frame) -> Detection``, or a list of them: one worker thread each, each taking the newest
    pair when it is free (results may then go out slightly out of stamp order); camera: a fixed
    camera model (otherwise built from CameraInfo, depth aligned to colour); on_detection(frame, det): optional
    hook (e.g. a Rerun viewer); on_frame(WireFrame): optional hook given every pair once a camera is known (e.g.
    the zenoh service's latest frame, so ``detect_latest`` answers on the ROS camera), on zenoh's thread.
    """

    def __init__(self, session, pipeline, *, topics: Ros2Topics = Ros2Topics(), domain: int = 0,
                 camera: CameraModel | None = None, tolerance_s: float = 0.02, node_name: str = "geomdet",
                 on_detection=None, on_frame=None):
        self.session, self.topics, self.domain = session, topics, domain
        self.pipelines = list(pipeline) if isinstance(pipeline, (list, tuple)) else [pipeline]
        if not self.pipelines:
            raise ValueError("Ros2Detector needs at least one pipeline")
        self.ts = rm.typestore()
        self.fixed_camera = camera
        self.camera = camera
        self.on_detection = on_detection
        self.on_frame = on_frame
        self.node = Node(session, self.ts, name=node_name, domain=domain)
        self.pair_stats = PairStats()
        self._pairer = StampPairer(tolerance_s, self.pair_stats)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._latest = None
        self._closing = False
        self.counts = {"processed": 0, "dropped": 0, "no_camera": 0, "bad_frames": 0, "bad_latest": 0}
        self.latency_ms: list[float] = []
        self._workers = [threading.Thread(target=self._work, args=(p,), name=f"geomdet-ros2-{i}", daemon=True)
                         for i, p in enumerate(self.pipelines)]

    def start(self) -> "Ros2Detector":
        t, n = self.topics, self.node
        out = t.output.rstrip("/")
        self.pub_3d = n.create_publisher(f"{out}/detections_3d", rm.DETECTION_3D)
        self.pub_2d = n.create_publisher(f"{out}/detections_2d", rm.DETECTION_2D)
        self.pub_markers = n.create_publisher(f"{out}/markers", rm.MARKERS)
        for w in self._workers:
            w.start()
        self.sub_info = n.create_subscription(t.info, rm.CAMERA_INFO, self._on_info)
        self.sub_color = n.create_subscription(t.color, _image_type(t.color), lambda m, a: self._on_image("color", m))
        self.sub_depth = n.create_subscription(t.depth, _image_type(t.depth), lambda m, a: self._on_image("depth", m))
        return self

    # -- zenoh callbacks -----------------------------------------------------------------------------------

    def _on_info(self, msg, _att) -> None:
        if self.fixed_camera is not None:
            return
        try:
            camera = camera_from_info(msg)
        except (ImageError, ValueError) as e:
            log.warning("ignoring CameraInfo on %s: %s", self.topics.info, e)
            return
        if camera != self.camera:
            log.info("camera from %s: %s", self.topics.info, camera.to_dict())
        self.camera = camera

    def _on_image(self, kind: str, msg) -> None:
        with self._lock:
            pairs = self._pairer.push(kind, stamp_seconds(msg.header), msg)
            if not pairs:
                return
            if self._latest is not None:
                self.counts["dropped"] += 1
            self._latest = (pairs[-1], time.perf_counter())
            self.counts["dropped"] += len(pairs) - 1
            self._wake.notify()
        camera = self.camera
        if self.on_frame is not None and camera is not None:
            d_stamp, d_msg, _, c_msg = pairs[-1]
            try:
                self.on_frame(WireFrame(depth_image(d_msg), color_image(c_msg), camera, d_msg.header.frame_id,
                                        d_stamp))
            except ImageError:
                self._count("bad_latest")  # not handed on; the worker reports the message if it takes it

    # -- the worker ----------------------------------------------------------------------------------------

    def _count(self, name: str) -> int:
        with self._lock:
            self.counts[name] += 1
            return self.counts[name]

    def _work(self, pipeline) -> None:
        while True:
            with self._lock:
                while self._latest is None and not self._closing:
                    self._wake.wait(timeout=0.5)
                if self._closing:
                    return
                job, self._latest = self._latest, None
            try:
                self._detect(pipeline, *job)
            except Exception:  # a bug must cost one frame, never the worker
                log.exception("ROS 2 frame failed")
                self._count("bad_frames")

    def _detect(self, pipeline, pair, t_arrival: float) -> None:
        d_stamp, d_msg, _c_stamp, c_msg = pair
        camera = self.camera
        if camera is None:
            if self._count("no_camera") == 1:
                log.warning("no CameraInfo yet on %s; frames wait for it", self.topics.info)
            return
        try:
            frame = Frame.from_arrays(depth_image(d_msg), color_image(c_msg), camera)
        except (ImageError, FrameError) as e:
            bad = self._count("bad_frames")
            if bad == 1 or bad % 100 == 0:
                log.warning("rejected frame (%d so far): %s", bad, e)
            return
        det = pipeline.detect(frame)
        ts = self.ts
        h3 = rm.header(ts, d_stamp, d_msg.header.frame_id)
        h2 = rm.header(ts, d_stamp, c_msg.header.frame_id)
        self.pub_3d.publish(rm.detection3d_array(ts, det, h3))
        self.pub_2d.publish(rm.detection2d_array(ts, det, h2))
        self.pub_markers.publish(rm.marker_array(ts, det, h3))
        with self._lock:
            self.counts["processed"] += 1
            self.latency_ms.append((time.perf_counter() - t_arrival) * 1e3)
        if self.on_detection is not None:
            self.on_detection(frame, det)

    def stats(self) -> dict:
        """Counters: messages in, pairs, processed, dropped (replaced before processing + unpaired), latency."""
        with self._lock:
            p = self.pair_stats
            lat = np.asarray(self.latency_ms[-1000:])
            return {"color": p.color, "depth": p.depth, "paired": p.paired, "unpaired_color": p.unpaired_color,
                    "unpaired_depth": p.unpaired_depth, **self.counts,
                    "rejected": sum(s.rejected for s in (self.sub_color, self.sub_depth, self.sub_info)),
                    "latency_ms_p50": float(np.median(lat)) if len(lat) else None,
                    "latency_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None}

    def close(self) -> None:
        """Stop the workers (after their current frames) and withdraw the node's topics and tokens."""
        with self._lock:
            self._closing = True
            self._wake.notify_all()
        for w in self._workers:
            if w.is_alive():
                w.join(timeout=30)
        self.node.close()

    def __enter__(self) -> "Ros2Detector":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def add_arguments(p) -> None:
    """`geomdet serve` options of the ROS 2 bridge."""
    d = Ros2Topics()
    g = p.add_argument_group("ROS 2 over rmw_zenoh (--ros2)")
    g.add_argument("--ros2", action="store_true", help="also run as a ROS 2 node (rmw_zenoh wire format): detect "
                                                       "on camera topics, publish vision_msgs and markers")
    g.add_argument("--domain", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's, else 0)")
    g.add_argument("--ros2-color", default=d.color, help=f"colour Image / CompressedImage topic (default {d.color})")
    g.add_argument("--ros2-depth", default=d.depth, help=f"depth Image topic, aligned to colour (default {d.depth})")
    g.add_argument("--ros2-info", default=d.info, help=f"colour CameraInfo topic (default {d.info})")
    g.add_argument("--ros2-output", default=d.output, help=f"namespace of the published topics (default {d.output})")
    g.add_argument("--ros2-workers", type=int, default=1, help="frames detected at once (default 1)")
