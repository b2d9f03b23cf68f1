"""The synthetic warm-up frame (geomdet.warmup): at the camera's sizes, and a scene in which the default
pipeline finds every box (so a warm-up detect runs every stage), checked against the boxes' own projections."""
import numpy as np

from geomdet import CameraModel, Intrinsics
from geomdet.pipeline import Pipeline
from geomdet.warmup import BOXES, EYE, TARGET, _look_at, camera_for, warmup_frame


def box_centres_in_depth_pixels(camera: CameraModel) -> np.ndarray:
    """(u, v) of each box's top-face centre in the depth image (pinhole projection, independent of the caster)."""
    rot, eye = _look_at(np.array(EYE), np.array(TARGET))
    tops = np.array([[(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]] for lo, hi in BOXES])
    cam = (tops - eye) @ rot  # world -> camera (rot is camera-to-world)
    i = camera.depth
    return np.stack([i.fx * cam[:, 0] / cam[:, 2] + i.cx, i.fy * cam[:, 1] / cam[:, 2] + i.cy], 1)


def test_warmup_frame_has_the_cameras_sizes():
    cam = CameraModel(Intrinsics(320, 240, 262.5, 262.5, 159.5, 119.5), color=Intrinsics(640, 480, 525, 525, 319.5,
                                                                                      239.5))
    f = warmup_frame(cam)
    assert f.depth.shape == (240, 320) and f.depth.dtype == np.float32 and f.color.shape == (480, 640, 3)
    assert (f.depth > 0).mean() > 0.99  # table and floor fill the view: the voxel stage sees a full frame
    reg = camera_for((480, 640))
    assert reg.depth == reg.color and warmup_frame(reg).color.shape == (480, 640, 3)


def test_pipeline_finds_every_box_of_the_warmup_frame():
    """Each box's top centre falls in one detected object's label region; the table is the plane."""
    cam = camera_for((480, 640))
    det = Pipeline().detect(warmup_frame(cam))
    rot, _ = _look_at(np.array(EYE), np.array(TARGET))
    assert det.plane is not None and abs(np.array(det.plane.normal) @ (rot.T @ [0.0, 0.0, 1.0])) > np.cos(
        np.radians(1.0))
    uv = np.round(box_centres_in_depth_pixels(cam)).astype(int)
    labels = det.labels[uv[:, 1], uv[:, 0]]
    assert (labels > 0).all(), labels
    assert 4 <= len(det.objects) <= len(BOXES)  # the two touching boxes may stay one object
