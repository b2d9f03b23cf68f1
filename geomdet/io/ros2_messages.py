"""geomdet detections as ROS 2 messages: vision_msgs/Detection3DArray and Detection2DArray (vision_msgs 4.x, as
released for Humble, Jazzy and Kilted) and visualization_msgs/MarkerArray for RViz, built as rosbags messages.

The typestore is ROS 2 Jazzy's (rosbags) plus vision_msgs, which rosbags does not bundle; the definitions below
give the RIHS01 hashes published for vision_msgs 4.x (checked in tests/test_ros2.py).
"""
from __future__ import annotations

import numpy as np

from geomdet.result import Detection

# vision_msgs 4.x message definitions (comments and constants dropped; they do not enter RIHS01)
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nObjectHypothesisWithPose[] results\n"
                                   "BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nDetection2D[] detections\n",
    "vision_msgs/msg/Detection3D": "std_msgs/Header header\nObjectHypothesisWithPose[] results\n"
                                   "BoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
}
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DETECTION_3D = "vision_msgs/msg/Detection3DArray"
DETECTION_2D = "vision_msgs/msg/Detection2DArray"
MARKERS = "visualization_msgs/msg/MarkerArray"
PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                    [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]]) / 255.0


def typestore():
    """A fresh rosbags typestore: ROS 2 Jazzy's types plus vision_msgs 4.x. Raises ImportError without rosbags."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise ImportError("ROS 2 support needs rosbags: pip install 'geomdet[ros]'") from None
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def build(ts, typename: str, **fields):
    """A message of ``typename`` with the given fields and every other field zero / empty (recursively)."""
    from rosbags.typesys.base import Nodetype

    _, defs = ts.fielddefs[typename]
    values = {}
    for name, (kind, spec) in defs:
        if name in fields:
            values[name] = fields[name]
        elif kind == Nodetype.BASE:
            values[name] = "" if spec[0] == "string" else False if spec[0] == "bool" else 0
        elif kind == Nodetype.NAME:
            values[name] = build(ts, spec)
        else:
            (sub_kind, sub), count = spec
            if sub_kind == Nodetype.BASE and sub[0] != "string":
                values[name] = np.zeros(count if kind == Nodetype.ARRAY else 0, dtype=_NUMPY[sub[0]])
            elif kind == Nodetype.ARRAY:
                values[name] = [("" if sub_kind == Nodetype.BASE else build(ts, sub)) for _ in range(count)]
            else:
                values[name] = []
    return ts.types[typename](**values)


_NUMPY = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
          "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
          "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def header(ts, stamp_s: float, frame_id: str):
    sec = int(np.floor(stamp_s))
    return build(ts, "std_msgs/msg/Header", frame_id=frame_id,
                 stamp=build(ts, "builtin_interfaces/msg/Time", sec=sec,
                             nanosec=min(int(round((stamp_s - sec) * 1e9)), 999_999_999)))


def _point(ts, p):
    return build(ts, "geometry_msgs/msg/Point", x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(ts, p):
    return build(ts, "geometry_msgs/msg/Pose", position=_point(ts, p),
                 orientation=build(ts, "geometry_msgs/msg/Quaternion", w=1.0))


def _hypothesis(ts, o):
    return build(ts, "vision_msgs/msg/ObjectHypothesisWithPose",
                 hypothesis=build(ts, "vision_msgs/msg/ObjectHypothesis", class_id=o.label, score=float(o.score)),
                 pose=build(ts, "geometry_msgs/msg/PoseWithCovariance", pose=_pose(ts, o.position)))


def detection3d_array(ts, det: Detection, hdr):
    """Detection3DArray in the depth camera's frame: per object the class hypothesis (label, score; pose = the
    centroid) and the axis-aligned 3D box (centre, size in metres); ``id`` is the 1-based index in the detect
    JSON (the label PNG's value)."""
    out = []
    for k, o in enumerate(det.objects):
        lo, hi = np.asarray(o.box_min, float), np.asarray(o.box_max, float)
        bbox = build(ts, "vision_msgs/msg/BoundingBox3D", center=_pose(ts, (lo + hi) / 2),
                     size=build(ts, "geometry_msgs/msg/Vector3", x=hi[0] - lo[0], y=hi[1] - lo[1], z=hi[2] - lo[2]))
        out.append(build(ts, "vision_msgs/msg/Detection3D", header=hdr, results=[_hypothesis(ts, o)], bbox=bbox,
                         id=str(k + 1)))
    return build(ts, DETECTION_3D, header=hdr, detections=out)


def detection2d_array(ts, det: Detection, hdr):
    """Detection2DArray in the colour image: the tight box (centre and size, pixels) and the class hypothesis."""
    out = []
    for k, o in enumerate(det.objects):
        u0, v0, u1, v1 = (float(x) for x in o.box)
        centre = build(ts, "vision_msgs/msg/Pose2D",
                       position=build(ts, "vision_msgs/msg/Point2D", x=(u0 + u1) / 2, y=(v0 + v1) / 2))
        bbox = build(ts, "vision_msgs/msg/BoundingBox2D", center=centre, size_x=u1 - u0, size_y=v1 - v0)
        out.append(build(ts, "vision_msgs/msg/Detection2D", header=hdr, results=[_hypothesis(ts, o)], bbox=bbox,
                         id=str(k + 1)))
    return build(ts, DETECTION_2D, header=hdr, detections=out)


def marker_array(ts, det: Detection, hdr, lifetime_s: float = 1.0):
    """MarkerArray for RViz: DELETEALL, then per object a translucent CUBE (its 3D box) and a TEXT label above."""
    M = ts.types["visualization_msgs/msg/Marker"]
    life = build(ts, "builtin_interfaces/msg/Duration", sec=int(lifetime_s),
                 nanosec=int(round((lifetime_s % 1) * 1e9)))
    markers = [build(ts, "visualization_msgs/msg/Marker", header=hdr, ns="geomdet", action=M.DELETEALL)]
    for k, o in enumerate(det.objects):
        lo, hi = np.asarray(o.box_min, float), np.asarray(o.box_max, float)
        r, g, b = PALETTE[k % len(PALETTE)]
        size = hi - lo
        markers.append(build(ts, "visualization_msgs/msg/Marker", header=hdr, ns="geomdet", id=2 * k, type=M.CUBE,
                             action=M.ADD, pose=_pose(ts, (lo + hi) / 2), lifetime=life,
                             scale=build(ts, "geometry_msgs/msg/Vector3", x=size[0], y=size[1], z=size[2]),
                             color=build(ts, "std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=0.5)))
        text = o.label + (f" {o.score:.2f}" if o.known else "")
        top = ((lo[0] + hi[0]) / 2, lo[1] - 0.03, (lo[2] + hi[2]) / 2)  # camera y points down: above the box
        markers.append(build(ts, "visualization_msgs/msg/Marker", header=hdr, ns="geomdet", id=2 * k + 1,
                             type=M.TEXT_VIEW_FACING, action=M.ADD, pose=_pose(ts, top), lifetime=life, text=text,
                             scale=build(ts, "geometry_msgs/msg/Vector3", z=0.03),
                             color=build(ts, "std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=1.0)))
    return build(ts, MARKERS, markers=markers)
