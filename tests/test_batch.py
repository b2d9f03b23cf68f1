"""geomdet.batch, the paper's stages for a batch of frames, against the same oracles as the single-frame stages
(np.unique, Open3D's segment_plane, brute-force connected components) and the mOSD ground truth."""
import numpy as np
import pytest

from geomdet import CameraModel, Frame, load_png_pair
from geomdet.batch import BatchProposals, project_boxes
from geomdet.cli.bench import bundled_frames, load_frames
from geomdet.config import ProposalConfig, VoxelConfig, WorkspaceConfig
from geomdet.proposals.plane import PlaneFit
from geomdet.proposals.voxels import deproject
from oracles import (BOXES, assert_boxes_found, assert_same_plane, brute_force_components, mosd_ground_truth,
                     open3d_plane, partition, separated_single_part_frames, unique_oracle)
from scenes import KINECT, Scene, render

TABLE_VIEW = (0.0, -0.8, 0.7)
BIG_TABLE = Scene(table=(3.0, 3.0), boxes=BOXES)  # the table holds more points than the floor, as the paper needs


@pytest.fixture(scope="module")
def frames():
    folder = bundled_frames()
    return load_frames(folder, CameraModel.load(folder / "camera.json"))


@pytest.fixture(scope="module")
def batch():
    return BatchProposals()


@pytest.fixture(scope="module")
def proposals(frames, batch):
    return batch(frames)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_batch_voxels_equal_np_unique_per_frame(frames, stride):
    cfg = ProposalConfig(voxels=VoxelConfig(pixel_stride=stride))
    out = BatchProposals(cfg).downsample(np.stack([f.depth for f in frames[:3]]), frames[0].camera)
    for f, v in zip(frames[:3], out):
        pts = deproject(f.depth, f.camera.depth)
        mask = (f.depth >= cfg.voxels.min_depth) & (f.depth <= cfg.voxels.max_depth)
        sampled = np.zeros_like(mask)
        sampled[::stride, ::stride] = True
        grid, counts, centroids = unique_oracle(pts[mask & sampled], cfg.voxels.leaf_size)
        np.testing.assert_array_equal(v["grid"], grid)  # in cell order already
        np.testing.assert_array_equal(v["counts"], counts)
        np.testing.assert_allclose(v["centroids"], centroids, atol=1e-6)


def test_batch_workspace_passes_points_through(frames):
    lo, hi = (-0.2, -0.3, 0.5), (0.1, 0.2, 0.9)
    f = frames[0]
    v = BatchProposals(ProposalConfig(workspace=WorkspaceConfig((lo, hi)))).downsample(f.depth[None], f.camera)[0]
    pts = deproject(f.depth, f.camera.depth)[::2, ::2].reshape(-1, 3)
    inside = np.all((pts >= np.float32(lo)) & (pts <= np.float32(hi)), axis=1) & (pts[:, 2] >= 0.2)
    grid, counts, _ = unique_oracle(pts[inside], 0.01)
    np.testing.assert_array_equal(v["grid"], grid)
    np.testing.assert_array_equal(v["counts"], counts)


def test_batch_planes_match_open3d(frames, batch, proposals):
    voxels = batch.downsample(np.stack([f.depth for f in frames]), frames[0].camera)
    for det, v in zip(proposals, voxels):
        ours = PlaneFit(np.asarray(det.plane.normal), det.plane.d, None)
        assert_same_plane(ours, open3d_plane(v["centroids"], 0.015))
        assert det.plane.n_inliers == int((np.abs(ours.height(v["centroids"])) <= 0.015).sum())


def test_batch_objects_are_brute_force_components(frames, batch, proposals):
    cfg = batch.config
    voxels = batch.downsample(np.stack([f.depth for f in frames]), frames[0].camera)
    for det, v in zip(proposals, voxels):
        c = v["centroids"]
        h = c.astype(np.float64) @ np.asarray(det.plane.normal) + det.plane.d
        keep = (np.abs(h) > cfg.plane.distance_threshold) & (h > cfg.cut_height) & (h <= cfg.band.max_height)
        idx, labels = brute_force_components(c, v["grid"], keep, cfg.cluster.tolerance, 2)
        comps = [g for g in partition(zip(idx, labels)) if cfg.cluster.min_voxels <= len(g) <= cfg.cluster.max_voxels]
        comps.sort(key=lambda g: (-len(g), min(g)))
        assert [o.n_voxels for o in det.objects] == [len(g) for g in comps]
        for o, g in zip(det.objects, comps):
            members = np.array(sorted(g))
            np.testing.assert_allclose(o.box_min, c[members].min(axis=0), atol=1e-7)
            np.testing.assert_allclose(o.box_max, c[members].max(axis=0), atol=1e-7)
            weights = v["counts"][members].astype(np.float64)
            np.testing.assert_allclose(o.position, weights @ c[members] / weights.sum(), atol=2e-6)
            assert o.n_points == int(weights.sum())
            assert o.extent[2] == pytest.approx(h[members].max(), abs=1e-6)


def eq1_box(lo, hi, camera_dict):
    """Reference paper eq. 1 for one 3D box, written out from camera.json's fields."""
    c = camera_dict.get("color", camera_dict)
    T = np.asarray(camera_dict.get("depth_to_color", np.eye(4)))
    uv = []
    for x in (lo[0], hi[0]):
        for y in (lo[1], hi[1]):
            for z in (lo[2], hi[2]):
                q = T[:3, :3] @ [x, y, z] + T[:3, 3]
                uv.append((c["fx"] * q[0] / q[2] + c["cx"], c["fy"] * q[1] / q[2] + c["cy"]))
    uv = np.array(uv)
    return [*uv.min(axis=0), *uv.max(axis=0)]


def test_batch_boxes_are_the_projected_3d_boxes(frames, proposals):
    cam = frames[0].camera
    for det in proposals:
        for o in det.objects:
            ext = project_boxes(np.array([o.box_min]), np.array([o.box_max]), cam)[0]
            np.testing.assert_allclose(ext, eq1_box(o.box_min, o.box_max, cam.to_dict()), atol=1e-6)
            assert o.box == [int(np.floor(ext[0] + 0.5)), int(np.floor(ext[1] + 0.5)),
                             min(int(np.floor(ext[2] + 0.5)) + 1, 640), min(int(np.floor(ext[3] + 0.5)) + 1, 480)]
            assert o.crop[0] <= o.box[0] and o.crop[1] <= o.box[1] and o.crop[2] >= o.box[2] and o.crop[3] >= o.box[3]


def test_batch_boxes_through_an_unregistered_colour_camera():
    d = {**KINECT.to_dict(), "color": {"width": 1280, "height": 1024, "fx": 1050.0, "fy": 1050.0, "cx": 640.0,
                                       "cy": 512.0},
         "depth_to_color": [[0.9998, -0.02, 0.0, 0.025], [0.02, 0.9998, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1]]}
    d["depth_to_color"][0][0] = d["depth_to_color"][1][1] = float(np.sqrt(1 - 0.02 ** 2))
    cam = CameraModel.from_dict(d)
    frame = Frame.from_arrays(render(BIG_TABLE, TABLE_VIEW, (0, 0, 0), KINECT), None, cam)
    det = BatchProposals()([frame])[0]
    assert len(det.objects) == 4
    for o in det.objects:
        ext = eq1_box(o.box_min, o.box_max, d)
        assert o.box == [int(np.floor(ext[0] + 0.5)), int(np.floor(ext[1] + 0.5)), int(np.floor(ext[2] + 0.5)) + 1,
                         int(np.floor(ext[3] + 0.5)) + 1]


def test_a_frame_gives_the_same_proposals_in_any_batch(frames, batch, proposals):
    def plain(d):
        return {k: v for k, v in d.to_dict().items() if k != "timing_ms"}

    alone = [plain(batch([f])[0]) for f in frames]
    assert [plain(d) for d in proposals] == alone
    assert [plain(d) for d in batch(frames[::-1] + frames[:2])] == alone[::-1] + alone[:2]


def test_batch_box_world(batch):
    eye = TABLE_VIEW
    frame = Frame.from_arrays(render(BIG_TABLE, eye, (0, 0, 0), KINECT, noise_m=0.0015), None,
                              CameraModel(KINECT))
    det = batch([frame])[0]
    assert_boxes_found(det, BOXES, eye, (0, 0, 0))


def test_batch_bad_frames_do_not_disturb_the_others(frames, batch, proposals):
    cam = frames[0].camera
    empty = Frame.from_arrays(np.zeros(cam.depth.shape, np.float32), None, cam)
    rng = np.random.default_rng(0)
    noise = Frame.from_arrays(rng.uniform(0.5, 3.5, cam.depth.shape).astype(np.float32), None, cam)
    out = batch([frames[0], empty, noise, frames[1]])
    assert out[1].objects == [] and out[1].plane is None and out[1].warnings == ["no valid depth in range"]
    assert out[2].objects == [] and out[2].warnings
    for got, want in zip((out[0], out[3]), proposals[:2]):
        assert got.to_dict()["objects"] == want.to_dict()["objects"]


def test_batch_raw_stack_of_invalid_depths(frames, batch):
    cam = frames[0].camera
    stack = np.stack([np.full(cam.depth.shape, v, np.float32) for v in (np.nan, np.inf, -1.0, 0.0)])
    for det in batch.propose_depth(stack, cam):
        assert det.objects == [] and det.plane is None and det.warnings == ["no valid depth in range"]


def test_batch_input_errors(frames, batch):
    cam = frames[0].camera
    assert batch([]) == []
    other = CameraModel.from_dict({**cam.to_dict(), "fx": cam.depth.fx + 1})
    with pytest.raises(ValueError, match="camera"):
        batch([frames[0], Frame(frames[1].depth, None, other)])
    with pytest.raises(ValueError, match="B, H, W"):
        batch.propose_depth(frames[0].depth, cam)
    with pytest.raises(ValueError, match="depth_scale"):
        batch.propose_depth(np.zeros((1, 480, 640), np.uint16), cam)
    with pytest.raises(ValueError, match="640x480"):
        batch.propose_depth(np.zeros((2, 240, 320), np.float32), cam)
    with pytest.raises(ValueError, match="cells"):
        BatchProposals(ProposalConfig(voxels=VoxelConfig(leaf_size=0.0001))).propose_depth(frames[0].depth[None], cam)


@pytest.mark.slow
def test_batch_mosd_separated_objects_found_once(mosd):
    """The paper's stages alone pass the single-frame pipeline's ground-truth test on frames whose objects do
    not touch: each object found once, centroid within 1.5 cm, nothing else."""
    cam = CameraModel.load(mosd / "camera.json")
    gt = mosd_ground_truth(mosd)
    names = separated_single_part_frames(mosd, gt, cam)
    frames = [load_png_pair(mosd / "learn" / f"{n}-color.png", mosd / "learn" / f"{n}-depth.png", cam) for n in names]
    for name, det in zip(names, BatchProposals()(frames)):
        want = np.array([[float(r["cx"]), float(r["cy"]), float(r["cz"])] for r in gt[name]])
        got = np.array([o.position for o in det.objects]).reshape(-1, 3)
        assert len(got) == len(want), f"{name}: {len(got)} objects, ground truth {len(want)}"
        dist = np.linalg.norm(got[:, None] - want[None], axis=2)
        assert sorted(dist.argmin(axis=1).tolist()) == list(range(len(want))), f"{name}: objects matched twice"
        assert dist.min(axis=0).max() < 0.015, f"{name}: centroid off by {dist.min(axis=0).max() * 100:.1f} cm"


def test_batch_table_grows_to_its_limit_and_then_says_so(frames):
    """A batch whose voxels need more than the table's initial size grows it up to the limit, and past the limit
    the error names the cause (with a limit of 2^16 slots, at half load: 3 bundled frames fit, 7 do not)."""
    from geomdet.proposals.voxels import VoxelTable

    small = BatchProposals()
    small._table = VoxelTable("cpu", 1 << 10, smallest=1 << 10, largest=1 << 16)
    stack = np.stack([f.depth for f in frames[:3]])
    want = BatchProposals().downsample(stack, frames[0].camera)
    got = small.downsample(stack, frames[0].camera)
    assert all(np.array_equal(a["grid"], b["grid"]) and np.array_equal(a["counts"], b["counts"])
               for a, b in zip(got, want))
    with pytest.raises(ValueError, match="fewer frames"):
        small.downsample(np.stack([f.depth for f in frames]), frames[0].camera)
