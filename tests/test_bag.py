"""ROS bags in: real bags written by rosbags' writers (rosbag2 MCAP and sqlite3, ROS 1) from the bundled mOSD PNG
frames must give the same objects as those PNG frames; encodings, pairing and errors checked against numpy/OpenCV."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from bags import COLOR, DEPTH, INFO, T0_NS, write_rgbd_bag
from loopback import MOSD, serve_process
from geomdet.camera import CameraModel
from geomdet.frame import Frame, read_color, read_depth
from geomdet.io.bag import BagError, BagSource, is_bag
from geomdet.io.pairing import PairStats, pair_by_stamp
from geomdet.io.ros_images import (ImageError, decode_compressed_depth, encode_compressed_depth, image_to_array,
                                   to_rgb)

CAM = json.loads((MOSD / "camera.json").read_text())
NAMES = ("learn0", "learn5", "learn12")


@pytest.fixture(scope="module")
def frames():
    return [(read_color(MOSD / f"{n}-color.png"), read_depth(MOSD / f"{n}-depth.png")) for n in NAMES]


@pytest.fixture(scope="module")
def png_objects(pipeline, frames):
    cam = CameraModel.from_dict(CAM)
    return [[o.to_dict() for o in pipeline.detect(Frame.from_arrays(d, c, cam)).objects] for c, d in frames]


def bag_path(tmp_path: Path, storage: str) -> Path:
    return tmp_path / ("run.bag" if storage == "ros1" else "run")


@pytest.mark.parametrize("storage,color,depth", [("mcap", "rgb8", "16UC1"), ("sqlite3", "bgr8", "32FC1"),
                                                 ("ros1", "rgb8", "16UC1"), ("mcap", "png", "compressedDepth")])
def test_bag_gives_the_objects_of_its_png_frames(tmp_path, pipeline, frames, png_objects, storage, color, depth):
    path = write_rgbd_bag(bag_path(tmp_path, storage), frames, CAM, storage, color, depth)
    assert is_bag(path)
    with BagSource(path) as bag:
        assert bag.topics.depth.startswith(DEPTH) and bag.topics.color.startswith(COLOR)
        assert bag.topics.info == INFO and bag.topics.depth_info is None
        assert bag.camera == CameraModel.from_dict(CAM)  # CameraInfo -> camera.json
        got = list(bag)
        assert [f.name for f in got] == ["frame000000", "frame000001", "frame000002"]
        assert bag.stats.paired == 3 and bag.stats.unpaired_color == bag.stats.unpaired_depth == 0
    for f, (c, d), want in zip(got, frames, png_objects):
        assert np.array_equal(f.color, c)
        assert f.depth.dtype == (np.float32 if depth == "32FC1" else np.uint16)
        assert f.stamp == pytest.approx(f.color_stamp - 0.003, abs=1e-6)
        objs = pipeline.detect(Frame.from_arrays(f.depth, f.color, bag.camera)).objects
        assert [o.to_dict() for o in objs] == want and want


def test_lossy_and_grey_colour_keep_the_geometry(tmp_path, pipeline, frames, png_objects):
    path = write_rgbd_bag(bag_path(tmp_path, "ros1"), frames, CAM, "ros1", "jpeg", "16UC1")
    with BagSource(path) as bag:
        got = list(bag)
    for f, (c, _), want in zip(got, frames, png_objects):
        assert f.color.shape == c.shape and np.abs(f.color.astype(int) - c).mean() < 8  # JPEG, not a copy
        objs = pipeline.detect(Frame.from_arrays(f.depth, f.color, bag.camera)).objects
        assert [o.to_dict() for o in objs] == want
    path = write_rgbd_bag(tmp_path / "grey", frames[:1], CAM, "mcap", "mono8", "16UC1")
    with BagSource(path) as bag:
        (f,) = list(bag)
    grey = cv2.cvtColor(frames[0][0], cv2.COLOR_RGB2GRAY)
    assert np.array_equal(f.color, np.repeat(grey[:, :, None], 3, axis=2))


def test_unpaired_frames_are_counted_and_no_pair_is_an_error(tmp_path, frames):
    path = write_rgbd_bag(tmp_path / "extra", frames[:2], CAM, "mcap", extra_depth=2)
    with BagSource(path) as bag:
        assert len(list(bag)) == 2
        assert bag.stats.unpaired_depth == 2 and bag.stats.unpaired_color == 0
        assert "2 depth and 0 colour messages had no partner" in bag.stats.summary(bag.tolerance_s)
    path = write_rgbd_bag(tmp_path / "late", frames[:2], CAM, "mcap", color_lag_ns=50_000_000)
    with BagSource(path) as bag, pytest.raises(BagError, match=r"no colour/depth pair within 20 ms.*50\.0 ms"):
        list(bag)
    with BagSource(path, tolerance_s=0.06) as bag:
        assert len(list(bag)) == 2


def test_missing_topic_and_bad_inputs_are_named(tmp_path, frames):
    path = write_rgbd_bag(tmp_path / "b", frames[:1], CAM, "sqlite3")
    with pytest.raises(BagError, match=r"depth topic '/nope' is not an image topic.*" + DEPTH):
        BagSource(path, depth_topic="/nope")
    with pytest.raises(BagError, match=r"info topic '/nope/camera_info' is not a CameraInfo topic"):
        BagSource(path, info_topic="/nope/camera_info")
    with pytest.raises(BagError, match="bag not found"):
        BagSource(tmp_path / "missing")
    with pytest.raises(ImageError, match=r"unknown image encoding 'yuv422'"):
        image_to_array(type("M", (), dict(encoding="yuv422", height=1, width=1, is_bigendian=0, step=2,
                                          data=b"\0\0"))())


def test_an_unknown_encoding_in_a_bag_names_frame_and_encoding(tmp_path, frames):
    from bags import image_msg, _store
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _store("mcap")
    path = tmp_path / "yuv"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cc = w.add_connection(COLOR, "sensor_msgs/msg/Image", typestore=ts)
        dc = w.add_connection(DEPTH, "sensor_msgs/msg/Image", typestore=ts)
        msg = image_msg(ts, "mcap", T0_NS, "c", frames[0][0][:, :, :2], "rgb8")
        msg.encoding = "yuv422"
        w.write(cc, T0_NS, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
        w.write(dc, T0_NS, ts.serialize_cdr(image_msg(ts, "mcap", T0_NS, "c", frames[0][1], "16UC1"),
                                            "sensor_msgs/msg/Image"))
    with BagSource(path, camera=CameraModel.from_dict(CAM)) as bag, \
            pytest.raises(BagError, match=r"frame 0 .*unknown image encoding 'yuv422'"):
        list(bag)
    with pytest.raises(BagError, match="no CameraInfo found beside"):
        BagSource(path)


def test_image_rows_padding_byte_order_and_channel_order():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    padded = np.zeros((5, 7 * 3 + 3), np.uint8)
    padded[:, :21] = rgb.reshape(5, 21)
    msg = type("M", (), dict(encoding="bgr8", height=5, width=7, is_bigendian=0, step=24, data=padded.tobytes()))()
    assert np.array_equal(to_rgb(image_to_array(msg), "bgr8"), rgb[:, :, ::-1])
    depth = rng.integers(0, 5000, (4, 6), dtype=np.uint16)
    msg = type("M", (), dict(encoding="16UC1", height=4, width=6, is_bigendian=1, step=12,
                             data=depth.astype(">u2").tobytes()))()
    assert np.array_equal(image_to_array(msg), depth)
    short = type("M", (), dict(encoding="16UC1", height=4, width=6, is_bigendian=0, step=12, data=b"\0" * 40))()
    with pytest.raises(ImageError, match="needs 12 bytes a row"):
        image_to_array(short)


def test_compressed_depth_matches_image_transport_formats():
    rng = np.random.default_rng(1)
    mm = rng.integers(300, 3000, (8, 9), dtype=np.uint16)
    mm[0, 0] = 0
    fmt, data = encode_compressed_depth(mm)
    assert np.array_equal(decode_compressed_depth(data, fmt), mm)
    assert np.array_equal(decode_compressed_depth(data[12:], fmt), mm)  # old writers: the PNG alone
    # 32FC1: compressed_depth_image_transport stores inverse depth, value = A / depth + B with its defaults
    # depth_quantization 100, depth_max 10: A = 100 * 101, B = 1 - A / 10
    metres = mm.astype(np.float32) / 1000
    a = 100.0 * 101.0
    b = 1.0 - a / 10.0
    inv = np.zeros(mm.shape, np.uint16)
    ok = metres > 0
    inv[ok] = np.round(a / metres[ok] + b).astype(np.uint16)
    png = cv2.imencode(".png", inv)[1].tobytes()
    got = decode_compressed_depth(struct.pack("<iff", 0, a, b) + png, "32FC1; compressedDepth")
    assert got[0, 0] == 0 and np.allclose(got[ok], metres[ok], rtol=1e-3)
    with pytest.raises(ImageError, match="holds no PNG"):
        decode_compressed_depth(b"RVL!" + bytes(30), "16UC1; compressedDepth rvl")


def test_pairing_takes_the_nearest_stamp_and_counts_the_rest():
    ev = [("depth", 0.00, "d0"), ("color", 0.004, "c0"), ("color", 0.10, "c1"), ("depth", 0.20, "d2"),
          ("color", 0.205, "c2"), ("depth", 0.30, "d3"), ("color", 0.31, "c3a"), ("color", 0.302, "c3b")]
    stats = PairStats()
    pairs = [(d, c) for _, d, _, c in pair_by_stamp(ev, 0.02, stats)]
    assert pairs == [("d0", "c0"), ("d2", "c2"), ("d3", "c3a")]
    assert (stats.paired, stats.unpaired_color, stats.unpaired_depth) == (3, 2, 0)


@pytest.mark.slow
def test_geomdet_detect_bag_cli_matches_detect_frames(tmp_path, samples, frames):
    sub = tmp_path / "pngs"
    sub.mkdir()
    for n, (c, d) in zip(NAMES, frames):
        cv2.imwrite(str(sub / f"{n}-color.png"), cv2.cvtColor(c, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(sub / f"{n}-depth.png"), d)
    run = lambda *a: subprocess.run([sys.executable, "-m", "geomdet.cli", "detect", *map(str, a), "--model", "none"],
                                    capture_output=True, text=True, timeout=300)
    p = run("--frames", sub, "--camera", samples / "camera.json", "--out", tmp_path / "png")
    assert p.returncode == 0, p.stderr
    for storage in ("mcap", "ros1"):
        (tmp_path / storage).mkdir()
        bag = write_rgbd_bag(bag_path(tmp_path / storage, storage), frames, CAM, storage)
        out = tmp_path / f"out-{storage}"
        p = run("--bag", bag, "--color-topic", COLOR, "--depth-topic", DEPTH, "--info-topic", INFO, "--out", out)
        assert p.returncode == 0, p.stderr
        assert "3 frames from 3 depth and 3 colour messages" in p.stderr
        assert CameraModel.load(out / "camera.json") == CameraModel.from_dict(CAM)
        for i, n in enumerate(NAMES):
            want = json.loads((tmp_path / "png" / f"{n}.json").read_text())
            got = json.loads((out / f"frame{i:06d}.json").read_text())
            assert got["objects"] == want["objects"] and got["plane"] == want["plane"]
            assert got["stamp"] == pytest.approx((T0_NS + i * 100_000_000) * 1e-9)
            assert np.array_equal(cv2.imread(str(out / f"frame{i:06d}-labels.png"), cv2.IMREAD_ANYDEPTH),
                                  cv2.imread(str(tmp_path / "png" / f"{n}-labels.png"), cv2.IMREAD_ANYDEPTH))
    p = run("--bag", bag, "--depth-topic", "/camera/depth/image_rect_raw", "--out", tmp_path / "x")
    assert p.returncode == 2 and "depth topic '/camera/depth/image_rect_raw' is not an image topic" in p.stderr


@pytest.mark.slow
@pytest.mark.parametrize("source", ["bag", "folder"])
def test_serve_replay_of_a_bag_answers_detect_latest(tmp_path, frames, png_objects, source):
    from geomdet.clients import DetectClient, DetectError

    if source == "bag":
        path = write_rgbd_bag(tmp_path / "r.bag", frames, CAM, "ros1")
    else:  # the PNG folder replay it extends
        path = tmp_path / "pngs"
        path.mkdir()
        (path / "camera.json").write_text(json.dumps(CAM))
        for i, (c, d) in enumerate(frames):
            cv2.imwrite(str(path / f"frame{i:06d}-color.png"), cv2.cvtColor(c, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(path / f"frame{i:06d}-depth.png"), d)
    with serve_process("--workers", "1", "--replay", path, "--replay-fps", "20") as served:
        with DetectClient("cam0", connect=[served.endpoint]) as client:
            client.wait_for_service(timeout=120)
            seen, deadline = set(), time.monotonic() + 120
            # polled at ~20 Hz until every frame was seen: a repeat of the latest frame is answered at once (one
            # detect per published frame), so a fixed number of queries can all fall within one frame
            while len(seen) < 3 and time.monotonic() < deadline:
                while True:  # the replay's first frame can come after the service's token (the bag opens first)
                    try:
                        r = client.detect_latest(timeout=20, max_age=5.0)
                        break
                    except DetectError as e:
                        if e.code != "no_frame" or time.monotonic() > deadline:
                            raise
                        time.sleep(0.2)
                k = int(r.frame_id.removeprefix("frame"))
                assert [o.label for o in r.objects] == ["object"] * len(png_objects[k])
                assert [list(o.box) for o in r.objects] == [o["box"] for o in png_objects[k]]
                seen.add(k)
                time.sleep(0.05)
            assert seen == {0, 1, 2}
        served.proc.terminate()
        assert served.proc.wait(timeout=60) == 0
    out = served.output
    assert "stopped after" in out and "replaying 3 frames" in out, out
    if source == "bag":
        assert "3 frames from 3 depth and 3 colour messages" in out, out


def _tf(ts, parent, child, xyz, quat):
    T = ts.types
    return T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1],
                                                                                                z=xyz[2]),
                                                   rotation=T["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1],
                                                                                              z=quat[2], w=quat[3])))


@pytest.mark.parametrize("with_tf", [True, False])
def test_unaligned_depth_takes_its_own_info_and_the_tf_static_chain(tmp_path, frames, with_tf):
    from scipy.spatial.transform import Rotation
    from bags import _store
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _store("mcap")
    optical = (-0.5, 0.5, -0.5, 0.5)  # REP 103 body frame -> optical frame
    tree = [("camera_link", "camera_color_frame", (0.0, 0.015, 0.0), (0, 0, 0.0087265, 0.9999619)),
            ("camera_color_frame", "camera_color_optical_frame", (0, 0, 0), optical),
            ("camera_link", "camera_depth_frame", (0, 0, 0), (0, 0, 0, 1)),
            ("camera_depth_frame", "camera_depth_optical_frame", (0, 0, 0), optical)]
    dcam = {**CAM, "fx": 520.0, "fy": 521.0, "cx": 318.0, "cy": 241.0}
    path = tmp_path / "unaligned"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        w.write(tf, T0_NS, ts.serialize_cdr(ts.types["tf2_msgs/msg/TFMessage"](
            transforms=[_tf(ts, *t) for t in (tree if with_tf else tree[:2])]), "tf2_msgs/msg/TFMessage"))
        conns = {}
        for topic, typ in (("/camera/color/image_raw", "sensor_msgs/msg/Image"),
                           ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
                           ("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image"),
                           ("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo")):
            conns[topic] = w.add_connection(topic, typ, typestore=ts)
        from bags import image_msg, info_msg
        c, d = frames[0]
        for topic, msg, typ in (
                ("/camera/color/camera_info", info_msg(ts, "mcap", T0_NS, "camera_color_optical_frame", CAM),
                 "sensor_msgs/msg/CameraInfo"),
                ("/camera/depth/camera_info", info_msg(ts, "mcap", T0_NS, "camera_depth_optical_frame", dcam),
                 "sensor_msgs/msg/CameraInfo"),
                ("/camera/depth/image_rect_raw", image_msg(ts, "mcap", T0_NS, "camera_depth_optical_frame", d,
                                                           "16UC1"), "sensor_msgs/msg/Image"),
                ("/camera/color/image_raw", image_msg(ts, "mcap", T0_NS + 1000, "camera_color_optical_frame", c,
                                                      "rgb8"), "sensor_msgs/msg/Image")):
            w.write(conns[topic], T0_NS, ts.serialize_cdr(msg, typ))
    if not with_tf:  # the depth optical frame is not connected to the colour one
        with pytest.raises(BagError, match="different cameras and no depth->colour transform"):
            BagSource(path)
        return
    with BagSource(path) as bag:
        assert bag.topics.depth_info == "/camera/depth/camera_info" and bag.topics.info == "/camera/color/camera_info"
        cam = bag.camera
        (f,) = list(bag)
    assert not cam.registered and (cam.depth.fx, cam.depth.cy) == (520.0, 241.0) and cam.color.fx == 525.0
    pose = {}  # frame -> 4x4 pose in camera_link, from scipy's quaternion convention (x, y, z, w)
    pose["camera_link"] = np.eye(4)
    for parent, child, xyz, q in tree:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_quat(q).as_matrix(), xyz
        pose[child] = pose[parent] @ T
    want = np.linalg.inv(pose["camera_color_optical_frame"]) @ pose["camera_depth_optical_frame"]
    assert np.allclose(cam.depth_to_color, want, atol=1e-6)
    assert not np.allclose(want, np.eye(4), atol=1e-3)
    assert f.depth.shape == (480, 640)


REAL_DEV = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev"


def _real_sets(mosd: Path) -> list[tuple[str, Path, Path, str]]:
    """(name, frame folder, camera.json, bag storage)"""
    return [("mosd-learn", mosd / "learn", mosd / "camera.json", "mcap"),
            ("posecnn-nv", REAL_DEV / "posecnn-nv", REAL_DEV / "posecnn-nv" / "camera.json", "ros1"),
            ("m2t2", REAL_DEV / "m2t2", REAL_DEV / "m2t2" / "camera.json", "sqlite3"),
            ("single", REAL_DEV / "single", REAL_DEV / "single" / "camera.json", "mcap")]


@pytest.mark.slow
def test_real_frames_through_bags_give_their_png_objects(tmp_path, mosd, pipeline):
    """The real Kinect (mOSD learn split) and RealSense / Franka-cell (real-dev) frames, written to bags of each
    format, come back with exactly the objects their PNG files give."""
    from geomdet.frame import find_frames

    if not REAL_DEV.is_dir():
        pytest.skip(f"real-dev frames not found at {REAL_DEV}")
    compared = 0
    for name, folder, cam_file, storage in _real_sets(mosd):
        cam = json.loads(cam_file.read_text())
        camera = CameraModel.from_dict(cam)
        frames = [(read_color(c), read_depth(d)) for _, c, d in find_frames(folder)]
        want = [[o.to_dict() for o in pipeline.detect(Frame.from_arrays(d, c, camera)).objects] for c, d in frames]
        path = write_rgbd_bag(tmp_path / (name + (".bag" if storage == "ros1" else "")), frames, cam, storage)
        with BagSource(path) as bag:
            assert bag.camera == camera
            got = [[o.to_dict() for o in pipeline.detect(Frame.from_arrays(f.depth, f.color, bag.camera)).objects]
                   for f in bag]
        assert got == want, name
        compared += len(frames)
    assert compared >= 45 + 5


def test_azure_kinect_topic_names_pick_the_registered_depth(tmp_path, frames):
    from bags import _store, image_msg, info_msg
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _store("mcap")
    c, d = frames[0]
    path = tmp_path / "k4a"
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        msgs = [("/rgb/image_raw", image_msg(ts, "mcap", T0_NS, "rgb_camera_link", c[:, :, ::-1], "bgr8"),
                 "sensor_msgs/msg/Image"),
                ("/rgb/camera_info", info_msg(ts, "mcap", T0_NS, "rgb_camera_link", CAM), "sensor_msgs/msg/CameraInfo"),
                ("/depth/image_raw", image_msg(ts, "mcap", T0_NS, "depth_camera_link", d, "16UC1"),
                 "sensor_msgs/msg/Image"),
                ("/depth/camera_info", info_msg(ts, "mcap", T0_NS, "depth_camera_link", {**CAM, "fx": 504.0}),
                 "sensor_msgs/msg/CameraInfo"),
                ("/depth_to_rgb/image_raw", image_msg(ts, "mcap", T0_NS, "rgb_camera_link", d, "16UC1"),
                 "sensor_msgs/msg/Image"),
                ("/depth_to_rgb/camera_info", info_msg(ts, "mcap", T0_NS, "rgb_camera_link", CAM),
                 "sensor_msgs/msg/CameraInfo")]
        for topic, msg, typ in msgs:
            w.write(w.add_connection(topic, typ, typestore=ts), T0_NS, ts.serialize_cdr(msg, typ))
    with BagSource(path) as bag:
        assert (bag.topics.color, bag.topics.depth, bag.topics.info) == ("/rgb/image_raw", "/depth_to_rgb/image_raw",
                                                                         "/rgb/camera_info")
        assert bag.camera.registered and bag.camera == CameraModel.from_dict(CAM)
        (f,) = list(bag)
        assert np.array_equal(f.color, c) and np.array_equal(f.depth, d)
    with pytest.raises(BagError, match="different cameras and no depth->colour transform"):
        BagSource(path, depth_topic="/depth/image_raw")  # the unregistered one, and no /tf_static
