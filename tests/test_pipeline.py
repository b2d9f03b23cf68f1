"""The whole proposal pipeline on real mOSD frames (ground truth) and analytic box-world scenes."""
import cv2
import numpy as np
import pytest
from geomdet import CameraModel, Frame, FrameError, Intrinsics, load_png_pair
from geomdet.config import WorkspaceConfig
from geomdet.pipeline import Pipeline, ProposalConfig
from oracles import BOXES, assert_boxes_found, mosd_ground_truth, separated_single_part_frames
from scenes import KINECT, Scene, look_at, render, world_to_camera

def match(det, gt_labels):
    """Ground-truth object id of each detection: the id most of its pixels carry (0 or 1 = table/none)."""
    ids = gt_labels // 10
    out = []
    for k in range(len(det.objects)):
        vals, counts = np.unique(ids[det.labels == k + 1], return_counts=True)
        out.append(int(vals[np.argmax(counts)]))
    return out


@pytest.mark.slow
def test_mosd_separated_objects_found_once(mosd, pipeline):
    cam = CameraModel.load(mosd / "camera.json")
    gt = mosd_ground_truth(mosd)
    names = separated_single_part_frames(mosd, gt, cam)
    assert len(names) >= 15
    for name in names:
        f = load_png_pair(mosd / "learn" / f"{name}-color.png", mosd / "learn" / f"{name}-depth.png", cam)
        det = pipeline.detect(f)
        lab = cv2.imread(str(mosd / "learn" / f"{name}-label.png"), cv2.IMREAD_ANYDEPTH)
        got = match(det, lab)
        want = sorted(int(r["object_id"]) for r in gt[name])
        assert sorted(got) == want, f"{name}: detections matched {got}, ground truth {want}"
        for r in gt[name]:
            o = det.objects[got.index(int(r["object_id"]))]
            err = np.linalg.norm(np.array(o.position) - [float(r["cx"]), float(r["cy"]), float(r["cz"])])
            assert err < 0.015, f"{name} object {r['object_id']}: centroid off by {err * 100:.1f} cm"


def test_detection_fields_are_consistent(samples, pipeline):
    cam = CameraModel.load(samples / "camera.json")
    f = load_png_pair(samples / "learn0-color.png", samples / "learn0-depth.png", cam)
    det = pipeline.detect(f)
    assert len(det.objects) == 2 and det.labels.dtype == np.uint16
    n = np.asarray(det.plane.normal)
    assert abs(np.linalg.norm(n) - 1) < 1e-6 and det.plane.d > 0
    for k, o in enumerate(det.objects):
        v, u = np.nonzero(det.labels == k + 1)
        assert len(v) == o.n_points
        z = f.depth[v, u]
        pts = cam.depth.deproject(np.stack([u, v], 1), z)
        np.testing.assert_allclose(o.position, pts.mean(0), atol=2e-6)
        np.testing.assert_allclose(o.box_min, pts.min(0), atol=2e-6)
        np.testing.assert_allclose(o.box_max, pts.max(0), atol=2e-6)
        assert o.box == [u.min(), v.min(), u.max() + 1, v.max() + 1]
        c = o.crop
        assert c[0] <= o.box[0] and c[1] <= o.box[1] and c[2] >= o.box[2] and c[3] >= o.box[3]
        assert 0 <= c[0] and 0 <= c[1] and c[2] <= cam.color.width and c[3] <= cam.color.height
        height = (pts @ n + det.plane.d).max()
        assert abs(o.extent[2] - height) < 0.01
    d = det.to_dict()
    assert set(d) >= {"objects", "plane", "timing_ms"} and "total" in d["timing_ms"]
    assert set(d["objects"][0]) >= {"label", "score", "known", "box", "crop", "position", "box3d", "n_points"}


def camera_frame(depth, camera=None):
    return Frame.from_arrays(depth, None, camera or CameraModel(KINECT))


@pytest.mark.parametrize("eye", [(0.0, -0.7, 0.5), (0.4, -0.6, 0.8), (-0.3, -0.9, 0.45)])
def test_box_world_scene(eye, pipeline):
    depth = render(Scene(boxes=BOXES), eye, (0, 0, 0), KINECT, noise_m=0.0015)
    det = pipeline.detect(camera_frame(depth))
    assert_boxes_found(det, BOXES, eye, (0, 0, 0))
    n_world = np.asarray(det.plane.normal) @ look_at(eye, (0, 0, 0))[0].T
    assert n_world[2] > 0.999  # the table's normal is world-up


def test_object_held_above_the_table(pipeline):
    """A box held 2 cm above the table (in a gripper): nothing lies in the band its base would grow into, and it
    is still found once."""
    boxes = [((-0.05, -0.05, 0.02), (0.05, 0.05, 0.15))]
    eye = (0.0, -0.7, 0.5)
    det = pipeline.detect(camera_frame(render(Scene(boxes=boxes), eye, (0, 0, 0), KINECT)))
    assert_boxes_found(det, boxes, eye, (0, 0, 0))


def test_floor_larger_than_table_is_not_the_support(pipeline):
    """Seen from 2 m up and away, the floor holds far more points than the small table; the table must win."""
    scene = Scene(table=(0.6, 0.5), boxes=[((-0.15, -0.1, 0.0), (-0.05, 0.0, 0.15)),
                                           ((0.05, 0.0, 0.0), (0.15, 0.12, 0.1))])
    eye, target = (0.0, -1.9, 1.3), (0.0, 0.0, -0.3)
    depth = render(scene, eye, target, KINECT)
    det = pipeline.detect(camera_frame(depth))
    R, c = look_at(eye, target)
    n_world = np.asarray(det.plane.normal) @ R.T
    table_point = world_to_camera([[0.0, 0.0, 0.0]], eye, target)[0]
    assert abs(table_point @ np.asarray(det.plane.normal) + det.plane.d) < 0.005, "support plane is not the table"
    assert n_world[2] > 0.999
    assert_boxes_found(det, scene.boxes, eye, target)


OCCLUDED = [((-0.2, 0.1, 0.0), (0.2, 0.16, 0.07)),  # a long low box ...
            ((-0.04, -0.06, 0.0), (0.04, 0.0, 0.25))]  # ... whose middle a tall narrow box in front hides


@pytest.mark.parametrize("merge", [True, False])
def test_object_cut_in_two_by_an_occluder_is_one_object(merge):
    """Seen low over a tall box, a long box behind it shows as two parts; they are rejoined (beyond the paper),
    while with merge_occluded off the parts stay separate, which shows the scene does cut it."""
    eye, target = (0.0, -0.9, 0.25), (0.0, 0.1, 0.03)
    depth = render(Scene(boxes=OCCLUDED), eye, target, KINECT, noise_m=0.0015)
    det = Pipeline(ProposalConfig.from_dict({"merge_occluded": merge})).detect(camera_frame(depth))
    R, c = look_at(eye, target)
    behind = [o for o in det.objects if (np.asarray(o.position) @ R.T + c)[1] > 0.05]
    if merge:
        assert_boxes_found(det, OCCLUDED, eye, target)
        assert behind[0].extent[0] > 0.35  # spans the long box's 40 cm
    else:
        assert len(behind) == 2


def test_separate_objects_behind_an_occluder_with_a_visible_gap_stay_apart(pipeline):
    """Two equal boxes behind a tall one, the table visible between them: no rejoining."""
    boxes = [((-0.15, 0.1, 0.0), (-0.05, 0.16, 0.07)), ((0.05, 0.1, 0.0), (0.15, 0.16, 0.07)),
             ((-0.02, -0.06, 0.0), (0.02, 0.0, 0.25))]
    eye, target = (0.0, -0.9, 0.25), (0.0, 0.1, 0.03)
    det = pipeline.detect(camera_frame(render(Scene(boxes=boxes), eye, target, KINECT, noise_m=0.0015)))
    assert_boxes_found(det, boxes, eye, target)


def test_object_split_by_a_band_without_depth_is_one_object(pipeline):
    """A long box whose middle returns no depth (a dark or shiny band) is one object, not two."""
    box = ((-0.2, 0.0, 0.0), (0.2, 0.08, 0.07))
    eye, target = (0.0, -0.7, 0.5), (0.0, 0.0, 0.0)
    depth = render(Scene(boxes=[box]), eye, target, KINECT, noise_m=0.0015)
    on_box = depth < render(Scene(), eye, target, KINECT) - 0.005
    p = world_to_camera(np.zeros((1, 3)), eye, target)  # the box's middle (x = 0)
    col = KINECT.fx * p[0, 0] / p[0, 2] + KINECT.cx
    band = np.abs(np.arange(KINECT.width) - col)[None, :] < 12  # ~4 cm of the box at 0.85 m
    depth[on_box & band] = 0.0
    split = Pipeline(ProposalConfig.from_dict({"merge_occluded": False})).detect(camera_frame(depth))
    assert len(split.objects) == 2, "the band should cut the box in two for this test to mean anything"
    assert_boxes_found(pipeline.detect(camera_frame(depth)), [box], eye, target)


def test_objects_one_behind_the_other_stay_apart(pipeline):
    """Two equal boxes, one behind the other, seen low: they stay two objects."""
    boxes = [((-0.1, -0.05, 0.0), (0.1, 0.0, 0.08)), ((-0.1, 0.05, 0.0), (0.1, 0.1, 0.08))]
    eye, target = (0.0, -0.8, 0.25), (0.0, 0.05, 0.04)
    det = pipeline.detect(camera_frame(render(Scene(boxes=boxes), eye, target, KINECT, noise_m=0.0015)))
    assert_boxes_found(det, boxes, eye, target)


@pytest.mark.parametrize("seen, owner, rejoined", [
    (1.2, -1, False),   # the gap is seen through: something lies behind it
    (0.9, 2, True),     # a third object in front hides it
    (0.9, 0, False),    # one of the two stands in front of it: merely out of sight
    (0.0, -1, False),   # no depth anywhere: no evidence
    (1.0, -1, False),   # at the gap's depth, but that surface is the table
])
def test_gap_rule(seen, owner, rejoined):
    """geomdet.proposals.merge.gap_unseen on a drawn depth image: a 10 cm gap at 1 m, across the image's middle row."""
    from geomdet.proposals.merge import gap_unseen

    a, b = np.array([-0.05, 0.0, 1.0]), np.array([0.05, 0.0, 1.0])
    depth = np.full((KINECT.height, KINECT.width), seen, np.float32)
    who = np.full((KINECT.height // 2, KINECT.width // 2), owner, np.int32)
    normal, d = np.array([0.0, 0.0, -1.0]), 1.0 if seen == 1.0 else 2.0  # the table at 1 m or at 2 m
    assert gap_unseen(a, b, (0, 1), depth, who, 2, KINECT, normal, d) is rejoined
    if rejoined:  # depth missing along most of it still leaves the occluder's evidence
        depth[:, :315] = 0.0
        assert gap_unseen(a, b, (0, 1), depth, who, 2, KINECT, normal, d)


def test_wall_behind_table_gives_no_false_objects(pipeline):
    scene = Scene(boxes=BOXES[:2], wall_y=0.45)
    eye = (0.0, -0.8, 0.55)
    det = pipeline.detect(camera_frame(render(scene, eye, (0, 0.1, 0), KINECT)))
    assert_boxes_found(det, scene.boxes, eye, (0, 0.1, 0))


def test_unregistered_colour_box_is_eq1_projection(pipeline):
    T = np.eye(4)
    T[:3, 3] = [-0.025, 0.0, 0.0]
    cam = CameraModel(KINECT, 0.001, Intrinsics(1280, 1024, 1050.0, 1050.0, 639.5, 511.5), T)
    depth = render(Scene(boxes=BOXES), (0.0, -0.7, 0.5), (0, 0, 0), KINECT)
    det = pipeline.detect(Frame.from_arrays(depth, np.zeros((1024, 1280, 3), np.uint8), cam))
    assert len(det.objects) == 4
    for k, o in enumerate(det.objects):
        v, u = np.nonzero(det.labels == k + 1)
        uv = cam.project_to_color(cam.depth.deproject(np.stack([u, v], 1), depth[v, u]))
        want = [np.floor(uv[:, 0].min() + 0.5), np.floor(uv[:, 1].min() + 0.5),
                np.floor(uv[:, 0].max() + 0.5) + 1, np.floor(uv[:, 1].max() + 0.5) + 1]
        assert o.box == [int(x) for x in want]
        w, h = o.box[2] - o.box[0], o.box[3] - o.box[1]
        assert abs((o.crop[2] - o.crop[0]) - 1.4 * w) <= 2 and abs((o.crop[3] - o.crop[1]) - 1.4 * h) <= 2


def test_same_seed_same_result(samples):
    cam = CameraModel.load(samples / "camera.json")
    f = load_png_pair(samples / "learn20-color.png", samples / "learn20-depth.png", cam)
    a, b = Pipeline().detect(f), Pipeline().detect(f)
    assert [o.to_dict() for o in a.objects] == [o.to_dict() for o in b.objects]
    np.testing.assert_array_equal(a.labels, b.labels)


def test_opencv_threads_set_only_when_asked(samples):
    """Pipeline sets OpenCV's thread count (default one), None leaves it; the objects do not depend on it."""
    cam = CameraModel.load(samples / "camera.json")
    f = load_png_pair(samples / "learn20-color.png", samples / "learn20-depth.png", cam)
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        two = cv2.getNumThreads()  # 2, or 1 where OpenCV is built without threads
        kept = Pipeline(opencv_threads=None)
        assert cv2.getNumThreads() == two
        a = kept.detect(f)
        one = Pipeline()
        assert cv2.getNumThreads() == 1
        b = one.detect(f)
    finally:
        cv2.setNumThreads(before)
    assert [o.to_dict() for o in a.objects] == [o.to_dict() for o in b.objects]


def test_workspace_box_restricts_objects(pipeline):
    """Camera x is world x for this pose, so a workspace of camera x <= -0.12 m holds only the first box."""
    eye = (0.0, -0.7, 0.5)
    frame = camera_frame(render(Scene(boxes=BOXES), eye, (0, 0, 0), KINECT))
    assert len(pipeline.detect(frame).objects) == 4
    left = Pipeline(ProposalConfig(workspace=WorkspaceConfig(((-2.0, -2.0, 0.0), (-0.12, 2.0, 3.0))))).detect(frame)
    assert_boxes_found(left, BOXES[:1], eye, (0, 0, 0))


# --- bad input: an empty result with a reason, or a clear error; never a crash or a hang ---------------------

def test_all_invalid_depth(pipeline):
    for depth in (np.zeros((480, 640), np.float32), np.full((480, 640), np.nan, np.float32),
                  np.full((480, 640), np.inf, np.float32)):
        det = pipeline.detect(camera_frame(depth))
        assert det.objects == [] and det.plane is None and det.warnings
        assert det.to_dict()["objects"] == []


def test_no_plane(pipeline):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.5, (480, 640)).astype(np.float32)
    det = pipeline.detect(camera_frame(depth))
    assert det.objects == []


def test_plane_with_nothing_on_it(pipeline):
    depth = render(Scene(table=(3.0, 3.0)), (0.0, -0.7, 0.6), (0, 0, 0), KINECT, noise_m=0.002)
    det = pipeline.detect(camera_frame(depth))
    assert det.objects == [] and det.plane is not None


def test_single_huge_object(pipeline):
    """A box covering most of the table: its faces are planes too, but it stands on the table."""
    boxes = [((-0.4, -0.3, 0.0), (0.4, 0.3, 0.3))]
    eye = (0.0, -1.1, 0.9)
    det = pipeline.detect(camera_frame(render(Scene(boxes=boxes), eye, (0, 0, 0), KINECT)))
    assert_boxes_found(det, boxes, eye, (0, 0, 0))


def test_mismatched_and_wrong_dtype_inputs():
    cam = CameraModel(KINECT)
    with pytest.raises(FrameError, match="640x480"):
        Frame.from_arrays(np.zeros((240, 320), np.uint16), None, cam)
    with pytest.raises(FrameError, match="uint16"):
        Frame.from_arrays(np.zeros((480, 640), np.uint8), None, cam)
    with pytest.raises(FrameError, match="colour image"):
        Frame.from_arrays(np.zeros((480, 640), np.uint16), np.zeros((240, 320, 3), np.uint8), cam)
