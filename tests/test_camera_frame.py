"""CameraModel and Frame: camera.json parsing, validation, projection (paper eq. 1) and loaders."""
import json

import numpy as np
import pytest

from geomdet import CameraError, CameraModel, Frame, FrameError, Intrinsics, load_cloud, load_png_pair

BASE = {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "depth_scale": 0.001}


def rot(axis, deg):
    a = np.deg2rad(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def unregistered() -> CameraModel:
    T = np.eye(4)
    T[:3, :3] = rot([0.2, 1, 0.1], 2.0)
    T[:3, 3] = [-0.025, 0.001, 0.002]
    return CameraModel.from_dict({**BASE, "color": {"width": 1280, "height": 960, "fx": 1050.0, "fy": 1049.0,
                                                    "cx": 640.2, "cy": 479.1}, "depth_to_color": T.tolist()})


def test_registered_camera_json(samples):
    cam = CameraModel.load(samples / "camera.json")
    assert cam.registered and cam.color == cam.depth and cam.depth_scale == 0.001
    assert CameraModel.from_dict(cam.to_dict()) == cam


def test_unregistered_round_trip_through_json():
    cam = unregistered()
    again = CameraModel.from_dict(json.loads(json.dumps(cam.to_dict())))
    assert not again.registered and again == cam
    np.testing.assert_allclose(again.depth_to_color, cam.depth_to_color)
    assert again.color == cam.color


def test_projection_round_trip_exact():
    """point -> colour pixel (eq. 1) -> colour ray -> point at the same range: exact to 1e-6 m."""
    cam = unregistered()
    rng = np.random.default_rng(1)
    p = rng.uniform([-0.5, -0.4, 0.4], [0.5, 0.4, 2.5], size=(1000, 3))
    uv = cam.project_to_color(p)
    pc = cam.depth_to_color_points(p)
    ray = cam.color.ray(uv)
    back = ray * np.linalg.norm(pc, axis=1, keepdims=True)
    np.testing.assert_allclose(back, pc, atol=1e-6)
    # and the same through depth deprojection on the depth camera
    uvd = cam.depth.project(p)
    np.testing.assert_allclose(cam.depth.deproject(uvd, p[:, 2]), p, atol=1e-6)


@pytest.mark.parametrize("field", ["width", "height", "fx", "fy", "cx", "cy"])
def test_missing_field_is_named(field):
    d = dict(BASE)
    del d[field]
    with pytest.raises(CameraError, match=field):
        CameraModel.from_dict(d)


@pytest.mark.parametrize("bad, match", [({"fx": -1.0}, "positive"), ({"fy": 0}, "positive"),
                                        ({"width": 0}, "width"), ({"fx": "525"}, "fx"),
                                        ({"fx": float("nan")}, "fx"), ({"depth_scale": 0}, "depth_scale"),
                                        ({"depth_to_color": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "4x4"),
                                        ({"depth_to_color": np.diag([2.0, 2.0, 2.0, 1.0]).tolist()}, "rigid"),
                                        ({"depth_to_color": np.diag([1.0, 1.0, 1.0, 2.0]).tolist()}, "last row")])
def test_invalid_camera_rejected(bad, match):
    with pytest.raises(CameraError, match=match):
        CameraModel.from_dict({**BASE, **bad})


def test_camera_file_errors(tmp_path):
    with pytest.raises(CameraError, match="not found"):
        CameraModel.load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CameraError, match="not valid JSON"):
        CameraModel.load(tmp_path / "bad.json")


def test_frame_from_arrays_normalises_depth():
    cam = CameraModel(Intrinsics(4, 3, 10.0, 10.0, 1.5, 1.0))
    raw = np.array([[0, 1000, 2000, 65535]] * 3, np.uint16)
    f = Frame.from_arrays(raw, None, cam)
    assert f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth[0], [0, 1.0, 2.0, 65.535], rtol=1e-6)
    metres = np.array([[np.nan, np.inf, -1.0, 0.5]] * 3, np.float32)
    f = Frame.from_arrays(metres, None, cam)
    np.testing.assert_array_equal(f.depth[0], [0, 0, 0, 0.5])
    assert f.n_valid == 3


@pytest.mark.parametrize("depth, color, match", [
    (np.zeros((3, 5), np.uint16), None, "5x3"),
    (np.zeros((3, 4), np.int32), None, "uint16"),
    (np.zeros((3, 4, 2), np.uint16), None, "2-D"),
    (np.zeros((3, 4), np.uint16), np.zeros((3, 4, 3), np.float32), "uint8"),
    (np.zeros((3, 4), np.uint16), np.zeros((3, 4), np.uint8), "HxWx3"),
    (np.zeros((3, 4), np.uint16), np.zeros((4, 4, 3), np.uint8), "colour image is 4x4"),
])
def test_frame_rejects_bad_arrays(depth, color, match):
    cam = CameraModel(Intrinsics(4, 3, 10.0, 10.0, 1.5, 1.0))
    with pytest.raises(FrameError, match=match):
        Frame.from_arrays(depth, color, cam)


def test_png_pair_loads(samples):
    cam = CameraModel.load(samples / "camera.json")
    f = load_png_pair(samples / "learn0-color.png", samples / "learn0-depth.png", cam)
    assert f.depth.shape == (480, 640) and f.color.shape == (480, 640, 3)
    assert 0.3 < np.median(f.depth[f.depth > 0]) < 2.0
    with pytest.raises(FrameError, match="cannot read"):
        load_png_pair(samples / "missing.png", samples / "learn0-depth.png", cam)
    with pytest.raises(FrameError, match="16-bit"):
        load_png_pair(None, samples / "learn0-color.png", cam)


def test_organized_cloud_loads_like_png(samples, tmp_path):
    """An organized PCD written by Open3D (NaN = invalid) gives the same depth as the PNG pair."""
    import open3d as o3d

    cam = CameraModel.load(samples / "camera.json")
    f = load_png_pair(samples / "learn0-color.png", samples / "learn0-depth.png", cam)
    v, u = np.mgrid[0:480, 0:640]
    z = f.depth.astype(np.float64)
    pts = np.stack([(u - cam.depth.cx) * z / cam.depth.fx, (v - cam.depth.cy) * z / cam.depth.fy, z], -1)
    pts[z == 0] = np.nan
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.reshape(-1, 3)))
    pcd.colors = o3d.utility.Vector3dVector(f.color.reshape(-1, 3) / 255.0)
    for ext in ("pcd", "ply"):
        path = tmp_path / f"cloud.{ext}"
        assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=False)
        g = load_cloud(path, cam)
        np.testing.assert_allclose(g.depth, f.depth, atol=1e-6)
        assert np.abs(g.color.astype(int) - f.color).max() <= 1
    with pytest.raises(FrameError, match="organized"):
        load_cloud(path, CameraModel(Intrinsics(10, 10, 5.0, 5.0, 5.0, 5.0)))
