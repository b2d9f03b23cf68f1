"""The same kernels on CUDA give the CPU's answers, and the device-resident single-frame path
(geomdet.device_path) gives the host path's voxels and objects. The device path's tests run on Warp's CPU
device here and on cuda:0 where Warp sees one; the CPU-against-CUDA tests run only where it does."""
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from geomdet import CameraModel, Intrinsics, load_png_pair
from geomdet.config import ProposalConfig
from geomdet.device_path import FrameVoxels
from geomdet.device_stages import band_clusters, filter_records, record_extent
from geomdet.frame import Frame
from geomdet.pipeline import Pipeline
from geomdet.proposals.bases import base_candidates
from geomdet.proposals.cluster import cluster_voxels, components_to_clusters
from geomdet.proposals.filters import filter_objects, table_region, within_reach
from geomdet.proposals.height_band import height_band
from geomdet.proposals.objects import table_extent
from geomdet.proposals.plane import segment_plane, support_plane
from geomdet.proposals.voxels import VoxelCloud, VoxelHasher, voxelize
from geomdet.proposals.workspace import workspace_mask
from geomdet.result import Detection
from scenes import KINECT, Scene, render

wp.init()
CUDA = bool(wp.get_cuda_device_count())
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device")
DEVICES = ["cpu"] + (["cuda:0"] if CUDA else [])
NAMES = ["learn0", "learn12", "learn20", "learn36", "learn42"]


@pytest.fixture(scope="module", params=NAMES)
def frame(request, samples):
    cam = CameraModel.load(samples / "camera.json")
    n = request.param
    return load_png_pair(samples / f"{n}-color.png", samples / f"{n}-depth.png", cam)


def by_key(v):
    order = np.lexsort(v.grid.T[::-1])
    return v.grid[order], v.counts[order], v.centroids[order]


@needs_cuda
@pytest.mark.parametrize("stride", [1, 2])
def test_voxels_cuda_equal_cpu(frame, stride):
    a = by_key(VoxelHasher("cpu")(frame.depth, frame.camera.depth, 0.01, stride=stride))
    b = by_key(VoxelHasher("cuda:0")(frame.depth, frame.camera.depth, 0.01, stride=stride))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_allclose(a[2], b[2], atol=1e-6)


@needs_cuda
def test_plane_and_clusters_cuda_equal_cpu(frame):
    cpu = VoxelHasher("cpu")(frame.depth, frame.camera.depth, 0.01)
    gpu = VoxelHasher("cuda:0")(frame.depth, frame.camera.depth, 0.01)
    fc = segment_plane(cpu.centroids, device="cpu")
    fg = segment_plane(gpu.centroids, device="cuda:0")
    assert np.degrees(np.arccos(min(1.0, abs(fc.normal @ fg.normal)))) < 0.2 and abs(fc.d - fg.d) < 0.001
    # clustering of the same kept voxels: identical partitions (labels = smallest member, in each order)
    keep_c = ~fc.inliers & (fc.height(cpu.centroids) > 0.015)
    rc = cluster_voxels(cpu, keep_c, 0.02, "cpu")
    order_c, order_g = np.lexsort(cpu.grid.T[::-1]), np.lexsort(gpu.grid.T[::-1])
    keep_g = np.zeros(len(gpu), bool)
    keep_g[order_g] = keep_c[order_c]
    rg = cluster_voxels(gpu, keep_g, 0.02, "cuda:0")
    part = lambda r, order: set(frozenset(np.flatnonzero(r[order] == x)) for x in np.unique(r[r >= 0]))
    pc, pg = part(rc, order_c), part(rg, order_g)
    assert pc == pg, (f"cpu-only sets {sorted(len(x) for x in pc - pg)}, cuda-only sets "
                      f"{sorted(len(x) for x in pg - pc)}")


@needs_cuda
def test_pipeline_cuda_matches_cpu_and_repeats(frame):
    c = Pipeline(device="cpu").detect(frame)
    g1 = Pipeline(device="cuda:0").detect(frame)
    g2 = Pipeline(device="cuda:0").detect(frame)
    assert [o.to_dict() for o in g1.objects] == [o.to_dict() for o in g2.objects]
    assert len(c.objects) == len(g1.objects)
    for a, b in zip(sorted(c.objects, key=lambda o: o.position), sorted(g1.objects, key=lambda o: o.position)):
        assert np.linalg.norm(np.subtract(a.position, b.position)) < 0.002
        assert abs(a.n_points - b.n_points) <= 0.02 * a.n_points


@needs_cuda
def test_batch_cuda_equals_cpu(samples):
    """geomdet.batch gives the same proposals on both devices: the same voxels, planes and objects, its sums being
    fixed point over the same lanes."""
    from geomdet.batch import BatchProposals
    from geomdet.cli.bench import load_frames

    frames = load_frames(samples, CameraModel.load(samples / "camera.json"))
    cpu = BatchProposals(device="cpu")(frames)
    gpu = BatchProposals(device="cuda:0")(frames)
    for a, b in zip(cpu, gpu):
        # the float32 eigensolve may round differently: normals within 1e-4 rad, offsets within 10 um
        assert np.linalg.norm(np.subtract(a.plane.normal, b.plane.normal)) < 1e-4
        assert abs(a.plane.d - b.plane.d) < 1e-5 and a.plane.n_inliers == b.plane.n_inliers
        assert [o.n_voxels for o in a.objects] == [o.n_voxels for o in b.objects]
        assert [o.box for o in a.objects] == [o.box for o in b.objects]
        for x, y in zip(a.objects, b.objects):
            np.testing.assert_allclose(x.position, y.position, atol=1e-6)


def assert_same_voxels(ours, reference):
    """FrameVoxels' cloud equals VoxelHasher's: the same voxels in the same (first-pixel) order, the same cells,
    pixel counts, pixel -> voxel map and centroids (fixed-point sums over the same pixels)."""
    np.testing.assert_array_equal(ours.grid, reference.grid)
    np.testing.assert_array_equal(ours.counts, reference.counts)
    np.testing.assert_array_equal(ours.centroids, reference.centroids)
    np.testing.assert_array_equal(ours.pixel_voxel, reference.pixel_voxel)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("stride", [1, 2])
def test_frame_voxels_equal_hasher(frame, device, stride):
    """The device path's voxel stage, launched from a captured graph, gives the host path's voxels."""
    fv = FrameVoxels(device, graphs=True)
    assert_same_voxels(fv(frame.depth, frame.camera.depth, 0.01, stride=stride),
                       VoxelHasher("cpu")(frame.depth, frame.camera.depth, 0.01, stride=stride))
    if device != "cpu":
        assert fv.graph_error is None and fv.graphs and fv.device_ms > 0


@pytest.mark.parametrize("device", DEVICES)
def test_frame_voxels_replay_takes_each_frame(samples, device):
    """Buffers and graph are reused: frames in turn each give their own voxels; new parameters (leaf, depth
    range) or a new shape are captured anew; direct launches give the same as the graph."""
    cam = CameraModel.load(samples / "camera.json")
    frames = [load_png_pair(samples / f"{n}-color.png", samples / f"{n}-depth.png", cam) for n in NAMES[:2]]
    fv, direct = FrameVoxels(device, graphs=True), FrameVoxels(device, graphs=False)
    host = VoxelHasher("cpu")
    for f, leaf, far in [(frames[0], 0.01, 3.5), (frames[1], 0.01, 3.5), (frames[0], 0.02, 3.5),
                         (frames[1], 0.02, 1.2)]:
        ref = host(f.depth, cam.depth, leaf, max_depth=far)
        assert_same_voxels(fv(f.depth, cam.depth, leaf, max_depth=far), ref)
        assert_same_voxels(direct(f.depth, cam.depth, leaf, max_depth=far), ref)
    small = np.ascontiguousarray(frames[0].depth[::2, ::2])
    i = cam.depth
    half = Intrinsics(i.width // 2, i.height // 2, i.fx / 2, i.fy / 2, i.cx / 2, i.cy / 2)
    assert_same_voxels(fv(small, half, 0.01), host(small, half, 0.01))
    assert_same_voxels(fv(frames[1].depth, cam.depth, 0.01), host(frames[1].depth, cam.depth, 0.01))
    on_device = wp.array(frames[0].depth, dtype=float, device=device)  # a frame already on the device: no upload
    assert_same_voxels(fv(on_device, cam.depth, 0.01), host(frames[0].depth, cam.depth, 0.01))
    with pytest.raises(ValueError, match="float32"):
        fv(wp.array(frames[0].depth.astype(np.float64), dtype=wp.float64, device=device), cam.depth, 0.01)


def test_frame_voxels_reject_bad_depth():
    fv = FrameVoxels("cpu")
    cam = CameraModel.load(Path(__file__).resolve().parents[1] / "geomdet" / "data" / "mosd" / "camera.json")
    with pytest.raises(ValueError, match="float metres"):
        fv(np.zeros((480, 640), np.uint16), cam.depth, 0.01)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        fv(np.zeros((2, 480, 640), np.float32), cam.depth, 0.01)
    with pytest.raises(ValueError, match="stride"):
        fv(np.zeros((480, 640), np.float32), cam.depth, 0.01, stride=0)


def match_objects(a, b):
    """Pairs of detections' objects matched by nearest centroid (each once)."""
    assert len(a.objects) == len(b.objects), f"{len(a.objects)} vs {len(b.objects)} objects"
    left = list(b.objects)
    pairs = []
    for o in a.objects:
        k = int(np.argmin([np.linalg.norm(np.subtract(o.position, x.position)) for x in left]))
        pairs.append((o, left.pop(k)))
    return pairs


def assert_same_objects(a, b, metres=0.001, pixels=1):
    """The same objects: centroids and 3D boxes within `metres`, image boxes and crops within `pixels`."""
    for x, y in match_objects(a, b):
        assert np.abs(np.subtract(x.position, y.position)).max() <= metres
        assert np.abs(np.subtract(x.box_min, y.box_min)).max() <= metres
        assert np.abs(np.subtract(x.box_max, y.box_max)).max() <= metres
        assert np.abs(np.subtract(x.box, y.box)).max() <= pixels, (x.box, y.box)
        assert np.abs(np.subtract(x.crop, y.crop)).max() <= pixels, (x.crop, y.crop)


@pytest.mark.parametrize("device", DEVICES)
def test_device_path_same_objects_as_host_path(frame, device):
    """The pipeline on the device path (on the CPU: FrameVoxels on Warp's CPU device) finds exactly the host
    path's objects: both list the voxels in the same first-pixel order, so RANSAC samples the same points."""
    host = Pipeline(device="cpu").detect(frame)
    dev = Pipeline(device=device, voxels=FrameVoxels(device)).detect(frame)
    assert host.objects, "the bundled frames all have objects"
    assert [o.n_voxels for o in dev.objects] == [o.n_voxels for o in host.objects]
    assert_same_objects(dev, host)
    if device == "cpu":
        assert [o.to_dict() for o in dev.objects] == [o.to_dict() for o in host.objects]
        np.testing.assert_array_equal(dev.labels, host.labels)


@needs_cuda
def test_cuda_device_path_equals_cpu(frame):
    """The same voxels in the same order on both devices: the GPU's objects are the CPU's."""
    cpu = Pipeline(device="cpu").detect(frame)
    pipe = Pipeline(device="cuda:0")
    gpu = pipe.detect(frame)
    assert pipe.device_ms["voxels"] > 0 and pipe.device_ms["cluster"] > 0  # both device stages ran, timed
    assert [o.n_voxels for o in gpu.objects] == [o.n_voxels for o in cpu.objects]
    assert [o.n_points for o in gpu.objects] == [o.n_points for o in cpu.objects]
    assert [o.box for o in gpu.objects] == [o.box for o in cpu.objects]
    np.testing.assert_array_equal(gpu.labels, cpu.labels)
    for x, y in zip(gpu.objects, cpu.objects):
        np.testing.assert_allclose(x.position, y.position, atol=1e-6)


@needs_cuda
def test_batch_from_host_frames_in_chunks_equals_cpu(samples):
    """A batch of host frames larger than one upload chunk (uploads overlapped with hashing) gives each frame
    the CPU's proposals, frame by frame in order."""
    from geomdet.batch import UPLOAD_CHUNK, BatchProposals
    from geomdet.cli.bench import load_frames, repeat_frames

    frames = repeat_frames(load_frames(samples, CameraModel.load(samples / "camera.json")), 2 * UPLOAD_CHUNK + 3)
    cpu = BatchProposals(device="cpu")(frames[:7])
    gpu = BatchProposals(device="cuda:0")
    for _ in range(2):  # buffers reused on the second call
        out = gpu(frames)
        assert len(out) == len(frames)
        for k, b in enumerate(out):
            a = cpu[k % 7]
            assert [o.n_voxels for o in a.objects] == [o.n_voxels for o in b.objects]
            assert [o.box for o in a.objects] == [o.box for o in b.objects]
            assert a.plane.n_inliers == b.plane.n_inliers


@needs_cuda
def test_device_path_in_threads(samples):
    """Pipelines in two threads (the service's workers) capture and replay their own graphs on their own streams:
    each frame's objects are those of one pipeline alone."""
    from concurrent.futures import ThreadPoolExecutor

    from geomdet.cli.bench import load_frames

    frames = load_frames(samples, CameraModel.load(samples / "camera.json"))
    alone = [[o.to_dict() for o in Pipeline(device="cuda:0").detect(f).objects] for f in frames]
    workers = [Pipeline(device="cuda:0") for _ in range(2)]

    def run(k):
        return [[o.to_dict() for o in workers[k].detect(f).objects] for f in frames * 3]

    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(run, range(2)))
    for r in results:
        assert r == alone * 3
    assert all(w._hasher.graph_error is None for w in workers)


SCENES = {  # the synthetic check set: box-world tables (analytic depth, 1.5 mm noise) seen from three sides
    "boxes": (Scene(boxes=[((-0.25, -0.1, 0.0), (-0.1, 0.05, 0.12)), ((0.05, -0.05, 0.0), (0.2, 0.1, 0.2))],
                    cylinders=[(0.0, 0.2, 0.04, 0.15)]), (0.0, -0.7, 0.5), (0, 0, 0)),
    "wall": (Scene(boxes=[((-0.1, -0.05, 0.0), (0.05, 0.05, 0.1))], wall_y=0.45), (0.3, -0.8, 0.6), (0, 0.1, 0)),
    "floor": (Scene(table=(0.6, 0.5), boxes=[((-0.15, -0.1, 0.0), (-0.05, 0.0, 0.15)),
                                             ((0.05, 0.0, 0.0), (0.15, 0.12, 0.1))]), (0.0, -1.9, 1.3),
              (0.0, 0.0, -0.3)),
    "row": (Scene(boxes=[((x, 0.0, 0.0), (x + 0.06, 0.06, 0.08)) for x in (-0.3, -0.15, 0.0, 0.15)]),
            (-0.3, -0.9, 0.45), (0, 0, 0)),
}


@pytest.fixture(scope="module", params=NAMES + list(SCENES))
def check_frame(request, samples):
    """The bundled frames and the synthetic check set."""
    if request.param in SCENES:
        scene, eye, target = SCENES[request.param]
        return Frame.from_arrays(render(scene, eye, target, KINECT, noise_m=0.0015), None, CameraModel(KINECT))
    cam = CameraModel.load(samples / "camera.json")
    return load_png_pair(samples / f"{request.param}-color.png", samples / f"{request.param}-depth.png", cam)


class HostStagesOn:
    """FrameVoxels' voxels handed on as a plain VoxelCloud, so that the pipeline runs its host stages on the
    device path's voxels (the same voxels in the same order)."""

    def __init__(self, device):
        self.voxels = FrameVoxels(device)

    def __call__(self, *args, **kwargs):
        v = self.voxels(*args, **kwargs)
        return VoxelCloud(v.centroids, v.counts, v.grid, v.leaf, v.slot_voxel, v.pixel_slot, v.wp_centroids,
                          v.wp_grid, v.wp_keys, v.wp_slot_voxel, v.wp_pixel_slot)


@pytest.mark.parametrize("device", DEVICES)
def test_device_stages_equal_host_stages(check_frame, device):
    """Band, reach, base candidates, components and cluster records on the device buffers (geomdet.device_stages)
    equal the host stages over the same voxels: the same masks and labels exactly, records equal to numpy's
    over each cluster's voxels (fixed-point sums: centroids within 1e-6 m, covariances within 1e-10 m^2)."""
    cfg = ProposalConfig()
    floor, top, leaf = cfg.cut_height, cfg.band.max_height, cfg.voxels.leaf_size
    v = voxelize(FrameVoxels(device), check_frame.depth, check_frame.camera.depth, cfg.voxels)
    pts = v.centroids
    ws = workspace_mask(pts, cfg.workspace)
    support = support_plane(pts, v.counts, ws, floor, top, leaf, cfg.plane, cfg.support, device)
    assert support is not None and support.qualified
    fit = support.fit
    region = table_region(support.footprint, cfg.filters)
    heights = fit.height(pts)
    keep = within_reach(pts, height_band(heights, ws, fit.inliers, floor, top), region)
    root = cluster_voxels(v, keep, cfg.cluster.tolerance, device, cfg.cluster.max_dense_cells)
    band = band_clusters(v, ws, fit, region, floor, top, cfg.bases, cfg.cluster, device)
    np.testing.assert_allclose(band.heights, heights, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(band.keep, keep)
    np.testing.assert_array_equal(band.root, root)
    np.testing.assert_array_equal(band.base, base_candidates(heights, ws, keep, floor, cfg.bases))
    clusters = components_to_clusters(root, cfg.cluster.min_voxels, cfg.cluster.max_voxels)
    assert clusters, "every check frame has objects"
    mine = band.clusters()
    assert len(mine) == len(clusters) and all(np.array_equal(a, b) for a, b in zip(mine, clusters))
    r = band.records
    for c, k in zip(clusters, r.largest_first()):
        p = pts[c].astype(np.float64)
        assert r.counts[k] == len(c) and r.first[k] == c.min()
        np.testing.assert_allclose(r.centroids[k], p.mean(axis=0), atol=1e-6, rtol=0)
        np.testing.assert_allclose(r.covariances[k], np.cov(p.T, bias=True), atol=1e-10, rtol=0)
        np.testing.assert_array_equal(r.grid_min[k], v.grid[c].min(axis=0))
        np.testing.assert_array_equal(r.grid_max[k], v.grid[c].max(axis=0))
        assert r.on_table[k] == region.on_table.contains(pts[c]).sum()
        assert r.inner[k] == region.inner.contains(pts[c]).sum()
        extent, thickness, alignment = table_extent(pts[c], fit)
        ours = record_extent(r, k, fit)
        np.testing.assert_allclose(ours[0], extent, atol=1e-6, rtol=0)
        assert abs(ours[1] - thickness) < 1e-6 and abs(ours[2] - alignment) < 1e-6
    objects, extents = filter_records(band, fit, region, cfg.filters, top, leaf)
    ref, ref_extents = filter_objects(pts, root, fit, region, cfg.cluster, cfg.filters, top, leaf)
    assert [len(o) for o in objects] == [len(o) for o in ref]
    assert all(np.array_equal(a, b) for a, b in zip(objects, ref))
    np.testing.assert_allclose(np.reshape(extents, (-1, 3)), np.reshape(ref_extents, (-1, 3)), atol=1e-6, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_band_stage_reuses_its_buffers(samples, device):
    """One BandStage over frames of fewer and more voxels (buffers reused, reset per frame, grown once) gives
    each frame what fresh buffers give."""
    from dataclasses import fields

    from geomdet.device_stages import BandStage

    cfg = ProposalConfig()
    floor, top, leaf = cfg.cut_height, cfg.band.max_height, cfg.voxels.leaf_size
    cam = CameraModel.load(samples / "camera.json")
    full = [load_png_pair(samples / f"{n}-color.png", samples / f"{n}-depth.png", cam) for n in NAMES[:3]]
    stage, voxels = BandStage(device), FrameVoxels(device)
    for f in [half_frame(full[0])] + full + [half_frame(full[1])]:
        v = voxelize(voxels, f.depth, f.camera.depth, cfg.voxels)
        ws = workspace_mask(v.centroids, cfg.workspace)
        support = support_plane(v.centroids, v.counts, ws, floor, top, leaf, cfg.plane, cfg.support, device)
        region = table_region(support.footprint, cfg.filters)
        a = stage(v, ws, support.fit, region, floor, top, cfg.bases, cfg.cluster)
        b = band_clusters(v, ws, support.fit, region, floor, top, cfg.bases, cfg.cluster, device)
        for name in ("heights", "root", "base", "cluster"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert len(a.records.counts) > 0
        for fld in fields(a.records):
            np.testing.assert_array_equal(getattr(a.records, fld.name), getattr(b.records, fld.name))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("paper", [False, True])
def test_device_stages_pipeline_equals_host_stages(check_frame, device, paper):
    """The pipeline on the device path (device stages after the support plane, the object pixels gathered from
    the depth image already on the device) gives exactly the objects and label image of its host stages over
    the same voxels; extents within 1e-6 m (fixed-point moments). Also with the paper's configuration (no
    support rule, no filters, bases, split or merge)."""
    cfg = ProposalConfig.paper() if paper else ProposalConfig()
    dev = Pipeline(cfg, device=device, voxels=FrameVoxels(device)).detect(check_frame)
    host = Pipeline(cfg, device=device, voxels=HostStagesOn(device)).detect(check_frame)
    assert host.objects or paper
    a, b = [o.to_dict() for o in dev.objects], [o.to_dict() for o in host.objects]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.pop("extent"), y.pop("extent"), atol=1e-6, rtol=0)
        np.testing.assert_allclose(x.pop("height"), y.pop("height"), atol=1e-5, rtol=0)  # rounded to 10 um
    assert a == b
    np.testing.assert_array_equal(dev.labels, host.labels)


def test_device_work_capture_excludes_frames(monkeypatch):
    """DeviceWork: a capture waits for the frames in flight and holds new ones back until it ends; a thread's
    shared work is re-entrant, cannot start a capture, and every wait ends (TimeoutError) when the device stays
    busy."""
    import threading
    import time

    from geomdet import device_path
    from geomdet.device_path import DeviceWork

    work = DeviceWork()
    order, in_frame, release = [], threading.Event(), threading.Event()

    def frame():
        with work.shared():
            with work.shared():  # re-entrant
                in_frame.set()
                release.wait(10)
                order.append("frame")

    def capture():
        with work.exclusive():
            order.append("capture")

    def late_frame():
        with work.shared():
            order.append("late frame")

    t1 = threading.Thread(target=frame)
    t1.start()
    assert in_frame.wait(10)
    t2 = threading.Thread(target=capture)
    t2.start()
    time.sleep(0.2)  # the capture now waits for the frame in flight ...
    t3 = threading.Thread(target=late_frame)
    t3.start()
    time.sleep(0.2)  # ... and a new frame waits behind the capture
    assert order == []
    release.set()
    for t in (t1, t2, t3):
        t.join(10)
        assert not t.is_alive()
    assert order == ["frame", "capture", "late frame"]
    with work.shared():
        with pytest.raises(RuntimeError, match="inside a frame"):
            with work.exclusive():
                pass
    monkeypatch.setattr(device_path, "CAPTURE_WAIT_S", 0.2)
    hold, held = threading.Event(), threading.Event()

    def holder():
        with work.shared():
            held.set()
            hold.wait(10)

    t = threading.Thread(target=holder)
    t.start()
    assert held.wait(10)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="busy"):
        with work.exclusive():
            pass
    assert time.monotonic() - t0 < 5
    hold.set()
    t.join(10)
    with work.exclusive():  # free again
        pass


@pytest.mark.parametrize("device", DEVICES)
def test_object_stage_equals_object_pixels(samples, device):
    """ObjectStage (buffers kept across frames, accumulators reset on the device, one packed download) gives
    exactly geomdet.proposals.objects.object_pixels + masks.fill_object_holes on the same voxels and clusters,
    frame after frame (more objects, then fewer, then none: nothing of an earlier frame stays)."""
    from geomdet.config import MaskConfig
    from geomdet.device_stages import ObjectStage
    from geomdet.proposals.masks import fill_object_holes
    from geomdet.proposals.objects import object_pixels

    cam = CameraModel.load(samples / "camera.json")
    fv, stage, masks = FrameVoxels(device), ObjectStage(device), MaskConfig()
    seen = []
    for name in NAMES + NAMES[:2][::-1]:
        f = load_png_pair(samples / f"{name}-color.png", samples / f"{name}-depth.png", cam)
        vox = fv(f.depth, f.camera.depth, 0.01)
        host = VoxelHasher("cpu")(f.depth, f.camera.depth, 0.01)  # the same voxels in the same order
        np.testing.assert_array_equal(vox.grid, host.grid)
        fit = segment_plane(host.centroids, device="cpu")
        keep = ~fit.inliers & (fit.height(host.centroids) > 0.015)
        clusters = components_to_clusters(cluster_voxels(host, keep, 0.02, "cpu"), 20)
        for chosen in (clusters, clusters[:1], []):
            ours = stage(vox, f.camera, chosen, 0.2, 4.0, masks, f.depth)
            ref = fill_object_holes(object_pixels(f.depth, f.camera, host, chosen, 0.2, 4.0, "cpu"), f.depth,
                                    f.camera, 0.2, 4.0, max_hole_fraction=masks.max_hole_fraction,
                                    max_behind=masks.max_behind)
            np.testing.assert_array_equal(ours.labels, ref.labels)
            np.testing.assert_array_equal(ours.counts, ref.counts)
            for field in ("centroids", "box_min", "box_max", "image_extent"):
                np.testing.assert_array_equal(getattr(ours, field), getattr(ref, field), err_msg=field)
            seen.append(len(chosen))
    assert max(seen) >= 3 and 0 in seen


@pytest.mark.parametrize("device", DEVICES)
def test_frame_voxels_buffers_change_only_inside_the_shared_work(samples, device):
    """A new frame layout frees the old buffers and makes new ones: `prepare` does it only inside the shared
    device work, so never while another thread captures (on a GPU a buffer freed beside a capture broke it:
    CUDA error 906, and one allocated went to the capturing stream). Held exclusively, the layout stays; once
    released, the new one comes and its voxels are VoxelHasher's."""
    import threading
    import time

    frame = load_png_pair(samples / "learn0-color.png", samples / "learn0-depth.png",
                          CameraModel.load(samples / "camera.json"))
    half = half_frame(frame)
    fv = FrameVoxels(device, graphs=True)
    fv(frame.depth, frame.camera.depth, 0.01)
    old, done = fv._centroids, threading.Event()

    def other_thread():
        fv.prepare(half.depth.shape, half.camera.depth, 0.01)
        done.set()

    with FrameVoxels.work.exclusive():
        t = threading.Thread(target=other_thread)
        t.start()
        time.sleep(0.3)
        assert not done.is_set() and fv._centroids is old and fv._layout[0] == frame.depth.shape
    t.join(60)
    assert done.is_set() and fv._layout[0] == half.depth.shape
    ours = fv(half.depth, half.camera.depth, 0.01)
    ref = VoxelHasher(device)(half.depth, half.camera.depth, 0.01)
    np.testing.assert_array_equal(ours.grid, ref.grid)
    np.testing.assert_array_equal(ours.counts, ref.counts)
    assert fv.graphs and fv.graph_error is None


def half_frame(f):
    """A frame at half resolution (every other depth pixel, intrinsics halved; no colour)."""
    i = f.camera.depth
    half = Intrinsics(i.width // 2, i.height // 2, i.fx / 2, i.fy / 2, (i.cx - 0.5) / 2, (i.cy - 0.5) / 2)
    return Frame.from_arrays(np.ascontiguousarray(f.depth[::2, ::2]), None, CameraModel(half))


@pytest.mark.parametrize("device", DEVICES)
def test_device_path_threads_capture_while_others_work(samples, device):
    """Pipelines in two threads whose voxel graphs are captured anew every frame (frame shapes alternate) while
    the other thread's stages run: Warp's current stream and capture state are per device, not per thread, so
    a capture must not record another thread's launches. Each frame's objects are those of a pipeline alone."""
    from concurrent.futures import ThreadPoolExecutor

    from geomdet.cli.bench import load_frames

    full = load_frames(samples, CameraModel.load(samples / "camera.json"))[:3]
    frames = [g for f in full for g in (f, half_frame(f))]
    alone = [[o.to_dict() for o in Pipeline(device=device, voxels=FrameVoxels(device, graphs=True)).detect(f).objects]
             for f in frames]
    workers = [Pipeline(device=device, voxels=FrameVoxels(device, graphs=True)) for _ in range(2)]

    def run(k):
        return [[o.to_dict() for o in workers[k].detect(f).objects] for f in frames * 2]

    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(run, range(2)))
    for r in results:
        assert r == alone * 2
    assert all(w._hasher.graph_error is None and w._hasher.graphs for w in workers)


@pytest.mark.slow
def test_bench_device_path_times_host_path_beside_it():
    """`geomdet bench --device-path` (on a GPU: --device cuda:0) runs the device path and the host path in one
    process: per-stage medians of both and their ratios, and the device times where it measures them."""
    import json
    import subprocess
    import sys

    device = "cuda:0" if CUDA else "cpu"
    model = ["--model", "default"] if CUDA else []  # on a GPU the classifier runs there too (JAX)
    p = subprocess.run([sys.executable, "-m", "geomdet.cli", "bench", "--device", device, "--device-path",
                        "--repeat", "1", "--no-open3d", "--json"] + model, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["device"] == device and r["host_cpu_ms"]["total"] > 0 and r["geomdet_ms"]["cluster"] > 0
    assert r["host_cpu_ratio"]["total"] == pytest.approx(r["host_cpu_ms"]["total"] / r["geomdet_ms"]["total"])
    if CUDA:
        assert r["device_voxels_ms"] > 0 and r["device_cluster_ms"] > 0 and r["voxel_graph"]
        assert r["device_plane_ms"] > 0 and r["classifier"] == "DeviceClassifier"
        assert r["classify_parts_ms"]["wait"] > 0 and r["host_cpu_ms"]["classify"] > 0
    else:
        assert r["device_voxels_ms"] is None and r["device_cluster_ms"] is None and r["device_plane_ms"] is None
        assert r["planes_host_refined"] == 0  # every plane's refinement ended on the device


BOXES = [[10, 20, 200, 300], [100, 100, 130, 140], [300, 200, 364, 264], [0, 0, 640, 480], [50, 60, 51, 61],
         [600, 400, 700, 500]]


def test_crop_resize_like_opencv(frame):
    """Crops cut and resized on the JAX device from a box table equal OpenCV's resize of the cut crop: area
    averaging exact up to the rounding of a sum at .5, bilinear within OpenCV's 11-bit fixed point (1 level);
    an empty box gives zeros."""
    import jax.numpy as jnp

    from geomdet.device_recognition import crop_resize
    from geomdet.recognition.preprocess import clamp_box, cut, resize

    h, w = frame.color.shape[:2]
    boxes = np.array([clamp_box(b, w, h) for b in BOXES + [[5, 5, 5, 9]]], np.int32)
    ours = np.asarray(crop_resize(jnp.asarray(frame.color), jnp.asarray(boxes), 64))
    for box, crop in zip(BOXES, ours):
        ref = resize(cut(frame.color, box), 64).astype(np.float64)
        assert np.abs(crop - ref).max() <= 1
        assert (crop != ref).mean() < 0.15
    assert not ours[-1].any()


def test_device_classifier_scores_like_onnxruntime(frame):
    """The JAX rebuild of a shipped float ONNX classifier (the small CNN; the int8 default's activations are
    quantized on the host only), fed crops resized on the device, gives onnxruntime's scores on the host path's
    crops and the same decisions (JAX's default device: the GPU where there is one)."""
    from geomdet.device_recognition import DeviceClassifier
    from geomdet.recognition import Classifier
    from geomdet.recognition.preprocess import batch, clamp_box

    host = Classifier.load("small")
    dev = DeviceClassifier(host)
    det = Pipeline(device="cpu").detect(frame)
    crops, ext = [o.crop for o in det.objects] + BOXES, [o.extent for o in det.objects] + [None] * len(BOXES)
    images, valid = batch(frame.color, crops, host.input_size)
    ref = host.scores(images[valid])
    ours, ours_valid = dev.scores(frame.color, crops)
    np.testing.assert_array_equal(ours_valid, valid)
    h, w = frame.color.shape[:2]
    sizes = np.array([np.diff(np.reshape(clamp_box(b, w, h), (2, 2)), axis=0)[0] for b in crops])[valid]
    area = np.all(sizes >= host.input_size, axis=1)  # the rest bilinear: OpenCV's 11-bit weights, 1 level apart
    assert area.sum() >= len(det.objects) and (~area).any()
    np.testing.assert_allclose(ours["probs"][area], ref["probs"][area], atol=1e-3)
    np.testing.assert_allclose(ours["probs"][~area], ref["probs"][~area], atol=1e-2)
    np.testing.assert_allclose(ours["cosine"], ref["cosine"], atol=5e-3)
    labels = lambda c: [x[0] for x in c.classify(frame.color, crops, ext)]
    assert labels(dev) == labels(host)
    dev.prefetch(frame.color)  # the image uploaded early is the one scored; another image's upload is not used
    np.testing.assert_array_equal(dev.scores(frame.color, crops)[0]["probs"], ours["probs"])
    dev.prefetch(frame.color[::-1].copy())
    np.testing.assert_array_equal(dev.scores(frame.color, crops)[0]["probs"], ours["probs"])


def test_pipeline_warmup_compiles_the_device_classifier(frame):
    """`Pipeline.warmup` compiles the device classifier's batch shapes for the frame size, so no frame of that
    size compiles (seconds on a GPU: a service whose first detects compiled answered every later query
    ``expired``)."""
    from geomdet.device_recognition import DeviceClassifier
    from geomdet.recognition import Classifier

    dev = DeviceClassifier(Classifier.load("default"))
    pipe = Pipeline(device="cpu", classifier=dev)
    pipe.warmup(frame.color.shape[:2])
    compiled = dev._packed._cache_size()
    assert compiled >= 3  # 1..16 crops: several padded batch shapes
    for n in (1, 2, 3, 5, 9, 16):
        dev.scores(frame.color, (BOXES * 16)[:n])
    assert pipe.detect(frame).objects
    assert dev._packed._cache_size() == compiled


@pytest.mark.parametrize("device", DEVICES)
def test_pipeline_warmup_runs_a_full_detect_first(samples, device):
    """After `Pipeline.warmup(camera=...)` the device path has its voxel graph for the camera's frames and the
    first real detect (classifier included) takes no longer than 3x the median of the later ones: no client's
    frame pays the graph capture, the kernel loads or the classifier's compile (on cuda:0 the first detect
    without it took seconds and put the service's time estimate over its clients' waits)."""
    import time

    from geomdet.recognition import Classifier

    cam = CameraModel.load(samples / "camera.json")
    f = load_png_pair(samples / "learn12-color.png", samples / "learn12-depth.png", cam)
    pipe = Pipeline(device=device, classifier=Classifier.load("default"), voxels=FrameVoxels(device, graphs=True))
    pipe.warmup(camera=cam)
    assert pipe._hasher._graph is not None and pipe._hasher._layout[0] == cam.depth.shape
    times, objects = [], []
    for _ in range(6):
        t0 = time.perf_counter()
        det = pipe.detect(f)
        times.append(time.perf_counter() - t0)
        objects.append([o.to_dict() for o in det.objects])
    assert objects[0] and all(o == objects[0] for o in objects)
    assert times[0] <= 3 * np.median(times[1:]), f"first {times[0] * 1e3:.1f} ms, later {np.array(times[1:]) * 1e3}"


def test_device_classifier_uses_the_models_prototypes(frame):
    """For a model with several prototypes per class (the shipped effnet), the device path's cosine is the
    nearest-prototype cosine of its own features, as on the host path, and the graph's own is kept beside it."""
    from geomdet.device_recognition import DeviceClassifier
    from geomdet.recognition import Classifier
    from geomdet.recognition.prototypes import class_cosine

    host = Classifier.load("effnet")
    assert host.prototypes is not None
    dev = DeviceClassifier(host)
    ours, valid = dev.scores(frame.color, BOXES)
    assert valid.all() and set(ours) >= {"probs", "features", "cosine", "cosine_mean"}
    want = class_cosine(ours["features"], *host.prototypes, len(host.classes))
    np.testing.assert_allclose(ours["cosine"], want, atol=1e-5)
    assert not np.allclose(ours["cosine"], ours["cosine_mean"], atol=1e-3)


def assert_same_support(ours, ref):
    """The same support exactly: plane, inliers, footprint and verdict."""
    assert (ours is None) == (ref is None)
    if ref is None:
        return
    np.testing.assert_array_equal(ours.fit.inliers, ref.fit.inliers)
    np.testing.assert_array_equal(ours.fit.normal, ref.fit.normal)
    assert ours.fit.d == ref.fit.d and ours.qualified == ref.qualified
    np.testing.assert_array_equal(ours.footprint.grid, ref.footprint.grid)
    np.testing.assert_array_equal(ours.footprint.origin, ref.footprint.origin)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("variant", ["default", "workspace", "num_refined", "paper"])
def test_device_support_plane_equals_host(check_frame, device, variant):
    """The support plane with each plane's RANSAC winner refined on the device (geomdet.device_plane) is the host
    stage's (geomdet.proposals.plane.support_plane) on the same voxels: on the bundled frames and the synthetic
    check set, with a workspace box, with several distinct hypotheses refined, and without the support rule."""
    from dataclasses import replace

    from geomdet.config import WorkspaceConfig
    from geomdet.device_plane import DevicePlanes

    cfg = {"paper": ProposalConfig.paper(), "num_refined": ProposalConfig.from_dict({"plane": {"num_refined": 4}})
           }.get(variant, ProposalConfig())
    floor, top, leaf = cfg.cut_height, cfg.band.max_height, cfg.voxels.leaf_size
    v = voxelize(FrameVoxels(device), check_frame.depth, check_frame.camera.depth, cfg.voxels)
    if variant == "workspace":  # the middle of the view across, everything along it
        lo, hi = v.centroids.min(axis=0) - 1, v.centroids.max(axis=0) + 1
        lo[0], hi[0] = np.percentile(v.centroids[:, 0], [15, 85])
        cfg = replace(cfg, workspace=WorkspaceConfig(box=(tuple(lo), tuple(hi))))
    ws = workspace_mask(v.centroids, cfg.workspace)
    assert variant != "workspace" or 0 < ws.sum() < len(ws)
    planes = DevicePlanes(device)
    for seed in (0, 3):
        ransac = replace(cfg.plane, seed=seed)
        ref = support_plane(v.centroids, v.counts, ws, floor, top, leaf, ransac, cfg.support, "cpu")
        ours = support_plane(v.centroids, v.counts, ws, floor, top, leaf, ransac, cfg.support, device,
                             planes.fitter(v.centroids, v.wp_centroids, ransac))
        assert ref is not None
        assert_same_support(ours, ref)


@pytest.mark.parametrize("device", DEVICES)
def test_device_plane_fit_equals_segment_plane(device):
    """One plane among the active rows of a synthetic cloud (a noisy tilted table, boxes on it, scattered
    points), refined on the device to convergence, is segment_plane's on those rows: the same inliers and plane
    (the host's least squares on the converged inliers); the device ran the refinement steps (more than one in
    some case; on the CPU device the host never needs to refine further); no plane from fewer than three active
    points."""
    from geomdet.config import PlaneConfig
    from geomdet.device_plane import DevicePlanes

    rng = np.random.default_rng(7)
    n = 6000
    uv = rng.uniform(-0.6, 0.6, (n, 2))
    pts = np.c_[uv, 1.2 + 0.3 * uv[:, 0] - 0.2 * uv[:, 1] + rng.normal(0, 0.004, n)]
    pts[:1500, 2] -= rng.uniform(0.02, 0.25, 1500)  # objects toward the camera
    pts[1500:2000] = rng.uniform([-1, -1, 0.5], [1, 1, 2.5], (500, 3))
    pts = pts.astype(np.float32)
    planes = DevicePlanes(device)
    wp_pts = wp.array(pts, dtype=wp.vec3, device=device)
    runs = []
    for seed, active in [(0, np.ones(n, bool)), (1, rng.random(n) < 0.5), (2, np.arange(n) >= 1000)]:
        cfg = PlaneConfig(seed=seed)
        ref = segment_plane(pts[active], cfg.distance_threshold, cfg.num_hypotheses, cfg.num_scored,
                            cfg.refine_iterations, seed, "cpu", cfg.num_refined)
        ours = planes.fit(pts, wp_pts, active, cfg, seed)
        full = np.zeros(n, bool)
        full[np.flatnonzero(active)[ref.inliers]] = True
        np.testing.assert_array_equal(ours.inliers, full)
        np.testing.assert_array_equal(ours.normal, ref.normal)
        assert ours.d == ref.d and planes.refinements >= 1
        assert device != "cpu" or not planes.host_refined  # a GPU's float32 sums may round a threshold point apart
        runs.append(planes.refinements)
    assert max(runs) >= 2
    for steps, hypotheses in ((1, 32), (2, 30)):  # the step limit (the host's inliers: the last test's); padding
        cfg = PlaneConfig(refine_iterations=steps + 1, num_hypotheses=hypotheses)
        ref = segment_plane(pts, cfg.distance_threshold, cfg.num_hypotheses, cfg.num_scored, cfg.refine_iterations,
                            cfg.seed, "cpu", cfg.num_refined)
        ours = planes.fit(pts, wp_pts, np.ones(n, bool), cfg, cfg.seed)
        np.testing.assert_array_equal(ours.inliers, ref.inliers)
        np.testing.assert_array_equal(ours.normal, ref.normal)
        assert ours.d == ref.d and planes.refinements == steps and (device != "cpu" or not planes.host_refined)
    few = np.zeros(n, bool)
    few[:2] = True
    assert planes.fit(pts, wp_pts, few, PlaneConfig(), 0) is None


def hole_scene(rng):
    """A label image of three objects with pinholes of every kind (surface pinholes, a see-through eye, pixels
    without depth, a crack between two labels, an opening to the outside, a large hole, random specks), its
    depth (metres) and the image size."""
    labels = np.zeros((240, 320), np.uint16)
    depth = np.full(labels.shape, 1.2, np.float32)
    v, u = np.mgrid[0:240, 0:320]
    depth += (0.0005 * u).astype(np.float32)
    for k, (r0, r1, c0, c1, z) in enumerate([(20, 90, 20, 110, 0.9), (20, 90, 110, 200, 0.95),
                                             (120, 220, 150, 300, 1.0)], start=1):
        labels[r0:r1, c0:c1], depth[r0:r1, c0:c1] = k, z + 0.0005 * u[r0:r1, c0:c1]
    labels[30:32, 30:33] = 0
    labels[50, 150] = 0
    depth[50, 150] += 0.015  # behind, within max_behind
    labels[60:65, 40:45], depth[60:65, 40:45] = 0, 1.25  # an eye onto the table
    labels[35, 35], depth[35, 35] = 0, 0.0  # no depth
    labels[25:35, 109:111] = 0  # a crack between labels 1 and 2
    labels[20:25, 180:190] = 0  # open to the outside
    labels[140:170, 170:200] = 0  # 900 pixels: above 1e-3 of the image
    specks = rng.random(labels.shape) < 0.01
    labels[specks] = 0
    return labels, depth


@pytest.mark.parametrize("device", DEVICES)
def test_device_holes_equal_hole_pixels(frame, device):
    """The pinholes found on the device (DeviceHoles) are geomdet.proposals.masks.hole_pixels': the same pixels
    in the same order with the same labels, on the host path's unfilled label images of the bundled frames and on a
    hand-built label image with holes of every kind (also with other limits), one instance over all of them."""
    from geomdet.device_stages import DeviceHoles
    from geomdet.proposals.masks import hole_pixels

    det = Pipeline(ProposalConfig.from_dict({"masks": {"fill_holes": False}}), device="cpu").detect(frame)
    holes = DeviceHoles(device)
    cases = [(det.labels, frame.depth, {})]
    labels, depth = hole_scene(np.random.default_rng(len(det.objects)))
    cases += [(labels, depth, {}), (labels, depth, {"max_hole_fraction": 0.02, "max_behind": 0.1}),
              (labels, depth, {"min_depth": 0.95, "max_depth": 1.1}), (np.zeros_like(labels), depth, {})]
    found = 0
    for lab, z, rule in cases:
        limits = {"min_depth": 0.0, "max_depth": np.inf, "max_hole_fraction": 1e-3, "max_behind": 0.02, **rule}
        ref = hole_pixels(lab, z, **limits)
        ours = holes(wp.array(lab, dtype=wp.uint16, device=device), wp.array(z, dtype=float, device=device),
                     limits["min_depth"], min(limits["max_depth"], 1e30), limits["max_hole_fraction"],
                     limits["max_behind"])
        for a, b in zip(ours, ref):
            np.testing.assert_array_equal(a, b)
        found += len(ref[0])
    assert found > 100
