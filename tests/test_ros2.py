"""ROS 2 over zenoh: RIHS01 hashes against published ones, rmw_zenoh keys / tokens / attachments against
rmw_zenoh's docs/design.md, and the detector end to end over real zenoh sessions on loopback: Images and
CameraInfo serialized with rosbags and put on rmw_zenoh keys by hand, detections read back on the output keys
and decoded with rosbags."""
from __future__ import annotations

import json
import queue
import signal
import struct
import time

import numpy as np
import pytest

from bags import image_msg, info_msg
from geomdet.camera import CameraModel
from geomdet.frame import Frame, read_color, read_depth
from geomdet.io import ros2_messages as rm
from geomdet.io.ros2 import Attachment, Node, Ros2Error, dds_type_name, topic_key
from geomdet.io.ros2_bridge import Ros2Detector, Ros2Topics
from geomdet.clients import open_session
from loopback import MOSD, free_endpoint, serve_process

CAM = json.loads((MOSD / "camera.json").read_text())
WAIT = 30.0

# Published RIHS01 hashes:
# - std_msgs/msg/String: ros2/rmw_zenoh docs/design.md (key expression and liveliness examples)
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
# - sensor_msgs/msg/Image: `ros2 topic info -v` output in ros-perception/image_pipeline image_pipeline/doc/tutorials.rst
IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
# - vision_msgs 4.x: the hashes an independent rmw_zenoh client publishes for Detection3DArray / Detection2DArray
DET3D_HASH = "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
DET2D_HASH = "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968"


@pytest.fixture(scope="module")
def ts():
    return rm.typestore()


def test_rihs01_hashes_match_the_published_ones(ts):
    assert ts.hash_rihs01("std_msgs/msg/String") == STRING_HASH
    assert ts.hash_rihs01("sensor_msgs/msg/Image") == IMAGE_HASH
    assert ts.hash_rihs01(rm.DETECTION_3D) == DET3D_HASH
    assert ts.hash_rihs01(rm.DETECTION_2D) == DET2D_HASH


def test_keys_follow_rmw_zenoh_design():
    assert dds_type_name("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"
    assert topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == \
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    assert topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == \
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    with pytest.raises(Ros2Error, match="pkg/msg/Name"):
        dds_type_name("Image")


def test_attachment_layout():
    gid = bytes(range(16))
    raw = struct.pack("<q", 7) + struct.pack("<q", 1_700_000_000_123_456_789) + bytes([16]) + gid
    att = Attachment.decode(raw)
    assert (att.sequence, att.stamp_ns, att.gid) == (7, 1_700_000_000_123_456_789, gid)
    assert att.encode() == raw
    with pytest.raises(Ros2Error, match="attachment"):
        Attachment.decode(raw[:20])


def test_liveliness_tokens_are_the_design_md_examples(ts):
    """design.md: listener node and its chatter subscription on domain 2, entity id 10, QoS ::,10:,:,:,,"""
    with open_session(listen=[free_endpoint()]) as s:
        node = Node(s, ts, name="listener", domain=2)
        node.create_subscription("chatter", "std_msgs/msg/String", lambda m, a: None)
        zid = str(s.zid())
        got = sorted(str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/2/**", timeout=5.0))
        node.close()
        assert got == sorted([f"@ros2_lv/2/{zid}/0/0/NN/%/%/listener",
                              f"@ros2_lv/2/{zid}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
                              f"{STRING_HASH}/::,10:,:,:,,"])
        assert not list(s.liveliness().get("@ros2_lv/2/**", timeout=2.0))


def _put(session, key, ts, msg, typename, seq):
    gid = b"\x11" * 16
    session.put(key, bytes(ts.serialize_cdr(msg, typename)),
                attachment=struct.pack("<qqB", seq, time.time_ns(), 16) + gid)


def _stream_until(replies: queue.Queue, send, wait: float = WAIT) -> int:
    """Call send(seq) about once a second, as a camera driver streams, until `replies` holds something: a
    subscriber's declaration can reach the camera's session after the node's liveliness tokens. The last seq."""
    deadline, seq = time.monotonic() + wait, 0
    while replies.empty() and time.monotonic() < deadline:
        seq += 1
        send(seq)
        end = time.monotonic() + 1.0
        while replies.empty() and time.monotonic() < end:
            time.sleep(0.05)
    return seq


@pytest.mark.slow
def test_detector_end_to_end_over_rmw_zenoh_keys(ts, pipeline):
    color, depth = read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png")
    want = pipeline.detect(Frame.from_arrays(depth, color, CameraModel.from_dict(CAM))).objects
    cam_end, det_end = free_endpoint(), free_endpoint()
    topics = Ros2Topics()
    with open_session(listen=[cam_end]) as camera_s, open_session(listen=[det_end], connect=[cam_end]) as det_s:
        outputs = {name: queue.Queue() for name in ("3d", "2d", "markers")}
        keys = {"3d": f"0/geomdet/detections_3d/{dds_type_name(rm.DETECTION_3D)}/{DET3D_HASH}",
                "2d": f"0/geomdet/detections_2d/{dds_type_name(rm.DETECTION_2D)}/{DET2D_HASH}",
                "markers": f"0/geomdet/markers/{dds_type_name(rm.MARKERS)}/{ts.hash_rihs01(rm.MARKERS)}"}
        subs = [camera_s.declare_subscriber(k, lambda s, n=n: outputs[n].put((s.payload.to_bytes(),
                                                                             s.attachment.to_bytes())))
                for n, k in keys.items()]
        with Ros2Detector(det_s, pipeline, topics=topics) as node:
            # the node and its five topics show up as rmw_zenoh's graph expects
            deadline = time.monotonic() + WAIT
            while time.monotonic() < deadline:
                tokens = [str(r.ok.key_expr) for r in camera_s.liveliness().get("@ros2_lv/0/**", timeout=5.0)]
                if len(tokens) == 7:
                    break
                time.sleep(0.2)
            kinds = sorted(t.split("/")[5] for t in tokens)
            assert kinds == ["MP", "MP", "MP", "MS", "MS", "MS", "NN"], tokens
            assert any(t.endswith(f"%camera%camera%color%image_raw/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}"
                                  f"/::,10:,:,:,,") for t in tokens)
            # a camera driver's messages, put by hand on rmw_zenoh keys
            img_key = lambda topic: f"0/{topic.strip('/')}/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}"
            info_key = f"0/{topics.info.strip('/')}/sensor_msgs::msg::dds_::CameraInfo_/" \
                       f"{ts.hash_rihs01(rm.CAMERA_INFO)}"
            stamp_ns = 1_700_000_000_250_000_000
            info = info_msg(ts, "ros2", stamp_ns, "color_optical", CAM)
            depth_msg = image_msg(ts, "ros2", stamp_ns, "color_optical", depth, "16UC1")
            color_msg = image_msg(ts, "ros2", stamp_ns + 4_000_000, "color_optical", color, "rgb8")

            def send(seq):
                _put(camera_s, info_key, ts, info, rm.CAMERA_INFO, seq)
                time.sleep(0.2)
                _put(camera_s, img_key(topics.depth), ts, depth_msg, rm.IMAGE, seq)
                _put(camera_s, img_key(topics.color), ts, color_msg, rm.IMAGE, seq)

            seq = _stream_until(outputs["3d"], send)
            got3, att3 = outputs["3d"].get(timeout=1.0)
            got2, _ = outputs["2d"].get(timeout=WAIT)
            gotm, _ = outputs["markers"].get(timeout=WAIT)
            deadline = time.monotonic() + WAIT  # the worker counts a frame after publishing it
            while node.stats()["processed"] < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
            stats = node.stats()
        for s in subs:
            s.undeclare()
    msg3 = ts.deserialize_cdr(got3, rm.DETECTION_3D)
    assert (msg3.header.stamp.sec, msg3.header.stamp.nanosec) == (1_700_000_000, 250_000_000)
    assert msg3.header.frame_id == "color_optical"
    assert len(msg3.detections) == len(want) > 0
    for d, o in zip(msg3.detections, want):
        lo, hi = np.array(o.box_min), np.array(o.box_max)
        c, size = d.bbox.center.position, d.bbox.size
        assert np.allclose([c.x, c.y, c.z], (lo + hi) / 2) and np.allclose([size.x, size.y, size.z], hi - lo)
        (h,) = d.results
        assert h.hypothesis.class_id == "object"
        p = h.pose.pose.position
        assert np.allclose([p.x, p.y, p.z], o.position)
    msg2 = ts.deserialize_cdr(got2, rm.DETECTION_2D)
    for d, o in zip(msg2.detections, want):
        u0, v0, u1, v1 = o.box
        assert (d.bbox.center.position.x, d.bbox.center.position.y) == ((u0 + u1) / 2, (v0 + v1) / 2)
        assert (d.bbox.size_x, d.bbox.size_y) == (u1 - u0, v1 - v0)
    markers = ts.deserialize_cdr(gotm, rm.MARKERS).markers
    assert markers[0].action == 3 and len(markers) == 1 + 2 * len(want)  # DELETEALL, then a cube and a label each
    att = Attachment.decode(att3)
    assert att.sequence == 1 and len(att.gid) == 16 and abs(att.stamp_ns - time.time_ns()) < 60e9
    assert stats["processed"] >= 1 and stats["processed"] + stats["dropped"] <= stats["paired"] <= seq


@pytest.mark.slow
def test_serve_ros2_announces_detects_answers_detect_latest_and_stops_on_sigterm(ts, pipeline):
    from geomdet.clients import DetectClient

    color, depth = read_color(MOSD / "learn5-color.png"), read_depth(MOSD / "learn5-depth.png")
    want = pipeline.detect(Frame.from_arrays(depth, color, CameraModel.from_dict(CAM))).objects
    with serve_process("--workers", "1", "--ros2", "--domain", "7", "--ros2-color", "/cam/color", "--ros2-depth",
                       "/cam/depth", "--ros2-info", "/cam/info") as served:
        with open_session(connect=[served.endpoint]) as s:
            deadline, tokens = time.monotonic() + 120, []
            while time.monotonic() < deadline and len(tokens) < 7:
                time.sleep(0.5)
                tokens = [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/7/**", timeout=2.0)]
            assert len(tokens) == 7 and any("/NN/%/%/geomdet" in t for t in tokens), tokens
            out = queue.Queue()
            sub = s.declare_subscriber(f"7/geomdet/detections_3d/{dds_type_name(rm.DETECTION_3D)}/{DET3D_HASH}",
                                       lambda sample: out.put(sample.payload.to_bytes()))
            t_ns = 1_700_000_001_000_000_000
            info = info_msg(ts, "ros2", t_ns, "cam", CAM)
            depth_msg, color_msg = image_msg(ts, "ros2", t_ns, "cam", depth, "16UC1"), \
                image_msg(ts, "ros2", t_ns, "cam", color, "rgb8")

            def send(seq):
                _put(s, f"7/cam/info/sensor_msgs::msg::dds_::CameraInfo_/{ts.hash_rihs01(rm.CAMERA_INFO)}", ts,
                     info, rm.CAMERA_INFO, seq)
                time.sleep(0.2)
                _put(s, f"7/cam/depth/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}", ts, depth_msg, rm.IMAGE, seq)
                _put(s, f"7/cam/color/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}", ts, color_msg, rm.IMAGE, seq)

            _stream_until(out, send)
            msg = ts.deserialize_cdr(out.get(timeout=1.0), rm.DETECTION_3D)
            assert [d.bbox.size.z for d in msg.detections] == pytest.approx(
                [o.box_max[2] - o.box_min[2] for o in want])
            with DetectClient("cam0", session=s) as client:  # the ROS camera's frame, over geomdet's own keys
                client.wait_for_service(timeout=WAIT)
                r = client.detect_latest(timeout=WAIT, max_age=60.0)
            assert [list(o.box) for o in r.objects] == [o.box for o in want] and r.frame_id == "cam"
            sub.undeclare()
        served.proc.send_signal(signal.SIGTERM)
        assert served.proc.wait(timeout=60) == 0
    out = served.output
    assert "ROS 2 node geomdet on domain 7" in out and "stopped after" in out, out


def test_subscription_takes_humble_keys_and_counts_what_it_cannot_decode(ts):
    """Humble's rmw_zenoh puts `TypeHashNotSupported` where the hash goes: still received and decoded, counted as a
    foreign hash; a payload that is not CDR of the type is counted as rejected, and the next one still arrives."""
    got = queue.Queue()
    with open_session(listen=[free_endpoint()]) as s:
        node = Node(s, ts, name="listener")
        sub = node.create_subscription("/chatter", "std_msgs/msg/String", lambda m, a: got.put((m.data, a)))
        key = "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
        msg = ts.types["std_msgs/msg/String"](data="hello from humble")
        _put(s, key, ts, msg, "std_msgs/msg/String", 5)
        data, att = got.get(timeout=WAIT)
        assert data == "hello from humble" and att.sequence == 5 and att.gid == b"\x11" * 16
        s.put(key, b"\x00\x01\x00\x00\xff\xff\xff\x7f", attachment=struct.pack("<qqB", 6, 0, 16) + bytes(16))
        _put(s, f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}", ts, msg, "std_msgs/msg/String", 7)
        assert got.get(timeout=WAIT)[1].sequence == 7
        assert (sub.received, sub.rejected, sub.foreign_hash) == (3, 1, 2)
        node.close()


@pytest.mark.slow
def test_detector_takes_compressed_colour_and_compressed_depth(ts, pipeline):
    import cv2

    from bags import compressed_msg
    from geomdet.io.ros_images import encode_compressed_depth

    color, depth = read_color(MOSD / "learn12-color.png"), read_depth(MOSD / "learn12-depth.png")
    want = pipeline.detect(Frame.from_arrays(depth, color, CameraModel.from_dict(CAM))).objects
    topics = Ros2Topics(color="/cam/color/image_raw/compressed", depth="/cam/depth/image_raw/compressedDepth",
                        info="/cam/color/camera_info")
    cam_end = free_endpoint()
    with open_session(listen=[cam_end]) as camera_s, open_session(connect=[cam_end]) as det_s:
        out = queue.Queue()
        sub = camera_s.declare_subscriber(f"0/geomdet/detections_3d/{dds_type_name(rm.DETECTION_3D)}/{DET3D_HASH}",
                                          lambda s: out.put(s.payload.to_bytes()))
        with Ros2Detector(det_s, pipeline, topics=topics) as node:
            deadline = time.monotonic() + WAIT
            while time.monotonic() < deadline and len(list(camera_s.liveliness().get("@ros2_lv/0/**",
                                                                                      timeout=5.0))) < 7:
                time.sleep(0.2)
            comp = f"sensor_msgs::msg::dds_::CompressedImage_/{ts.hash_rihs01(rm.COMPRESSED)}"
            t_ns = 1_700_000_002_000_000_000
            fmt, data = encode_compressed_depth(depth)
            jpeg = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))[1].tobytes()

            def send(seq):
                _put(camera_s, f"0/cam/color/camera_info/sensor_msgs::msg::dds_::CameraInfo_/"
                               f"{ts.hash_rihs01(rm.CAMERA_INFO)}", ts, info_msg(ts, "ros2", t_ns, "c", CAM),
                     rm.CAMERA_INFO, seq)
                time.sleep(0.2)
                _put(camera_s, f"0/cam/depth/image_raw/compressedDepth/{comp}", ts,
                     compressed_msg(ts, "ros2", t_ns, "c", fmt, data), rm.COMPRESSED, seq)
                _put(camera_s, f"0/cam/color/image_raw/compressed/{comp}", ts,
                     compressed_msg(ts, "ros2", t_ns, "c", "rgb8; jpeg compressed bgr8", jpeg), rm.COMPRESSED, seq)

            _stream_until(out, send)
            msg = ts.deserialize_cdr(out.get(timeout=1.0), rm.DETECTION_3D)
            assert node.stats()["bad_frames"] == 0
        sub.undeclare()
    assert len(msg.detections) == len(want) > 0
    for d, o in zip(msg.detections, want):  # lossless depth: the same boxes; JPEG colour changes no geometry
        size = d.bbox.size
        assert np.allclose([size.x, size.y, size.z], np.array(o.box_max) - np.array(o.box_min))
