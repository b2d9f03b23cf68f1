"""Each proposal stage against an independent oracle: numpy's np.unique, Open3D's segment_plane and DBSCAN,
and a brute-force connected-components search."""
import numpy as np
import pytest

from geomdet import CameraModel, load_png_pair
from geomdet.config import PlaneConfig, SupportConfig
from geomdet.proposals.cluster import cluster_voxels, components_to_clusters
from geomdet.proposals.plane import (PlaneFit, candidate, find_support, fit_plane_lstsq, largest_patch, nearest, row_ends,
                                     segment_plane, toward_camera)
from geomdet.proposals.voxels import VoxelHasher, deproject
from oracles import assert_same_plane, brute_force_components, open3d_plane, partition, unique_oracle
from scenes import KINECT, Scene, look_at, render


@pytest.fixture(scope="module")
def frame(samples):
    cam = CameraModel.load(samples / "camera.json")
    return load_png_pair(samples / "learn0-color.png", samples / "learn0-depth.png", cam)


def sort_by_grid(grid, *arrays):
    order = np.lexsort(grid.T[::-1])
    return (grid[order],) + tuple(a[order] for a in arrays)


@pytest.mark.parametrize("stride", [1, 2, 3])
@pytest.mark.parametrize("leaf", [0.01, 0.025])
def test_voxels_equal_np_unique(frame, stride, leaf):
    vox = VoxelHasher()(frame.depth, frame.camera.depth, leaf, 0.2, 4.0, stride)
    pts = deproject(frame.depth, frame.camera.depth)
    mask = (frame.depth >= 0.2) & (frame.depth <= 4.0)
    sampled = np.zeros_like(mask)
    sampled[::stride, ::stride] = True
    grid, counts, centroids = unique_oracle(pts[mask & sampled], leaf)
    assert len(vox) == len(grid)
    g, c, cen = sort_by_grid(vox.grid.astype(np.int64), vox.counts, vox.centroids)
    np.testing.assert_array_equal(g, grid)
    np.testing.assert_array_equal(c, counts)
    np.testing.assert_allclose(cen, centroids, atol=1e-6)
    # the voxel -> pixel map sends every sampled valid pixel to the voxel that holds its point
    pv = vox.pixel_voxel
    assert np.array_equal(pv >= 0, mask & sampled)
    cells = np.floor(pts[pv >= 0] * np.float32(1.0 / leaf)).astype(np.int64)
    np.testing.assert_array_equal(vox.grid[pv[pv >= 0]], cells)


def test_voxel_table_grows_when_full(frame):
    small = VoxelHasher(capacity=1024)
    vox = small(frame.depth, frame.camera.depth, 0.01)
    ref = VoxelHasher()(frame.depth, frame.camera.depth, 0.01)
    assert len(vox) == len(ref) > 1024
    np.testing.assert_array_equal(np.sort(vox.counts), np.sort(ref.counts))


@pytest.mark.parametrize("stride", [1, 2])
def test_sorted_compaction_gives_the_same_voxels(frame, stride):
    """The GPU sorts voxels by first pixel (its threads fill the table in a racy order, 16 pixels a run); run on
    the CPU, that path gives the CPU's voxels (ranked by insertion, one row a run) in the same order, bit for
    bit: centroids, counts, cells and every pixel's voxel."""
    cpu = VoxelHasher()(frame.depth, frame.camera.depth, 0.01, stride=stride)
    hasher = VoxelHasher()
    hasher._sort, hasher._run = True, 16  # the CUDA path
    gpu = hasher(frame.depth, frame.camera.depth, 0.01, stride=stride)
    np.testing.assert_array_equal(gpu.grid, cpu.grid)
    np.testing.assert_array_equal(gpu.counts, cpu.counts)
    np.testing.assert_array_equal(gpu.centroids, cpu.centroids)
    np.testing.assert_array_equal(gpu.pixel_voxel, cpu.pixel_voxel)


def noisy_plane(rng, normal, d, n=20000, noise=0.003, outliers=0.4):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [1, 0, 0] if abs(normal[0]) < 0.9 else [0, 1, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s = rng.uniform(-0.6, 0.6, size=(n, 2))
    p = -d * normal + s[:, :1] * a + s[:, 1:] * b + rng.normal(0, noise, (n, 1)) * normal
    k = int(outliers * n)
    p[:k] = rng.uniform(p.min(0) - 0.2, p.max(0) + 0.3, size=(k, 3))
    return p.astype(np.float32)


@pytest.mark.parametrize("seed, hypotheses", [(0, 256), (1, 256), (2, 256), (3, 37)])
def test_plane_matches_open3d_on_generated_clouds(seed, hypotheses):
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=3)
    normal[2] = -abs(normal[2]) - 1.0
    pts = noisy_plane(rng, normal, 0.9)
    ours = segment_plane(pts, 0.015, num_hypotheses=hypotheses, seed=seed)
    assert_same_plane(ours, open3d_plane(pts, 0.015))
    assert ours.d > 0  # the camera (origin) is on the positive side


@pytest.mark.parametrize("hypotheses", [1, 6, 256])
def test_ransac_scores_equal_numpy_counts(hypotheses):
    """Every hypothesis is a plane through three of the points (zero where they are degenerate), and its score is
    the number of points within the threshold of it (numpy), -1 if degenerate; the padding stays degenerate."""
    import warp as wp

    from geomdet.kernels import ransac as kr

    rng = np.random.default_rng(hypotheses)
    pts = (rng.normal(size=(700, 3)) * [1.0, 1.0, 0.05]).astype(np.float32)
    pts[:350] = pts[0]  # half the points coincide: a triplet with two of them is degenerate
    blocks = -(-hypotheses // kr.PLANES_PER_THREAD)
    planes = wp.zeros(blocks * kr.PLANES_PER_THREAD, dtype=wp.vec4, device="cpu")
    scores = wp.empty(blocks * kr.PLANES_PER_THREAD, dtype=wp.int32, device="cpu")
    wp.launch(kr.score_planes, dim=blocks, inputs=[wp.array(pts, dtype=wp.vec3), 7, hypotheses, 0.02],
              outputs=[planes, scores], device="cpu")
    q = planes.numpy().astype(np.float64)
    degenerate = ~np.any(q[:, :3] != 0.0, axis=1)
    dist = np.abs(pts.astype(np.float64) @ q[:, :3].T + q[:, 3])
    np.testing.assert_array_equal(scores.numpy(), np.where(degenerate, -1, (dist <= 0.02).sum(axis=0)))
    assert degenerate[hypotheses:].all()
    real = np.flatnonzero(~degenerate)
    np.testing.assert_allclose(np.linalg.norm(q[real, :3], axis=1), 1.0, atol=1e-5)
    assert ((dist[:, real] < 1e-4).sum(axis=0) >= 3).all()  # through three of the points
    if hypotheses == 256:
        assert 0 < len(real) < hypotheses


def test_plane_matches_open3d_on_real_voxels(frame):
    vox = VoxelHasher()(frame.depth, frame.camera.depth, 0.01)
    assert_same_plane(segment_plane(vox.centroids, 0.015), open3d_plane(vox.centroids, 0.015))


def test_plane_is_deterministic_for_a_seed(frame):
    vox = VoxelHasher()(frame.depth, frame.camera.depth, 0.01)
    a, b = segment_plane(vox.centroids, seed=7), segment_plane(vox.centroids, seed=7)
    np.testing.assert_array_equal(a.normal, b.normal)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_plane_degenerate_inputs():
    assert segment_plane(np.zeros((2, 3), np.float32)) is None
    assert segment_plane(np.zeros((500, 3), np.float32)) is None  # all points coincide
    line = np.stack([np.linspace(0, 1, 500)] * 3, 1).astype(np.float32)
    assert segment_plane(line) is None


def test_footprint_is_the_hull_of_the_inliers_not_of_the_bridge():
    """A small face (20 x 30 cm) whose edge meets a long strip claimed by an earlier plane: the strip may connect
    patches but must not widen the footprint (the face of a box would pass for a table)."""
    g = np.arange(0.0, 0.2, 0.01)
    face = np.stack(np.meshgrid(g, np.arange(0.0, 0.3, 0.01)), -1).reshape(-1, 2)
    strip = np.stack(np.meshgrid(np.arange(-0.5, 0.7, 0.01), [-0.01, 0.0]), -1).reshape(-1, 2)
    uv = np.concatenate([face, strip])
    pts = np.c_[uv, np.full(len(uv), 1.0)].astype(np.float32)
    own = np.r_[np.ones(len(face), bool), np.zeros(len(strip), bool)]
    fit, footprint = largest_patch(pts, PlaneFit(np.array([0.0, 0.0, -1.0]), 1.0, own), 0.02, bridge=~own)
    np.testing.assert_array_equal(fit.inliers, own)
    area = footprint.grid.sum() * 0.02 ** 2
    assert 0.2 * 0.3 * 0.8 < area < 0.2 * 0.3 * 1.5  # the face's hull (in 2 cm cells), not the strip's 1.2 m
    assert footprint.contains(pts[own]).all()


@pytest.mark.parametrize("seed", range(5))
def test_row_ends_span_the_hull_of_all_cells(seed):
    """The footprint's hull from each row's end cells fills exactly what the hull of every set cell fills."""
    import cv2

    grid = (np.random.default_rng(seed).random((40, 60)) < 0.05).astype(np.uint8)
    grid[20, 30] = 1
    ours, theirs = np.zeros_like(grid), np.zeros_like(grid)
    cv2.fillConvexPoly(ours, cv2.convexHull(row_ends(grid)), 1)
    cv2.fillConvexPoly(theirs, cv2.convexHull(cv2.findNonZero(grid)), 1)
    np.testing.assert_array_equal(ours, theirs)


def table_above_floor(objects: int, bases_per_object: int, table_at: float = 1.2, legs: bool = True) -> np.ndarray:
    """Camera looking straight down (+z): a floor at 2.0 m with four table legs (0.45 m, bases on the floor;
    hidden without `legs`), a table top at `table_at` metres, and on it `objects` tall cylinders (r 4 cm, 25 cm)
    whose sides are sampled every 1 cm but of whose bottom 3.5 cm only `bases_per_object` points are seen (steep
    views hide them)."""
    g = np.arange(-1.0, 1.0, 0.01)
    x, y = np.meshgrid(g, g[30:-30])
    top = (np.abs(x) <= 0.4) & (np.abs(y) <= 0.3)
    pts = [np.stack([x[~top], y[~top], np.full((~top).sum(), 2.0)], 1),
           np.stack([x[top], y[top], np.full(top.sum(), table_at)], 1)]
    ring = np.linspace(0, 2 * np.pi, 26)[:-1]
    for lx, ly in [(-0.6, -0.45), (0.6, -0.45), (-0.6, 0.45), (0.6, 0.45)][:4 if legs else 0]:  # 3 cm posts
        for h in np.arange(0.0, 0.45, 0.01):
            pts.append(np.stack([lx + 0.03 * np.cos(ring), ly + 0.03 * np.sin(ring), np.full(25, 2.0 - h)], 1))
    for cx, cy in [(-0.2, -0.15), (0.2, -0.15), (-0.2, 0.15), (0.2, 0.15)][:objects]:
        for h in np.arange(0.035, 0.25, 0.01):
            pts.append(np.stack([cx + 0.04 * np.cos(ring), cy + 0.04 * np.sin(ring), np.full(25, table_at - h)], 1))
        a = ring[:bases_per_object]
        pts.append(np.stack([cx + 0.04 * np.cos(a), cy + 0.04 * np.sin(a), np.full(len(a), table_at - 0.02)], 1))
    return np.concatenate(pts).astype(np.float32)


@pytest.mark.parametrize("objects, bases, table_at, support_at", [
    (4, 8, 1.2, 1.2),  # 32 base points under ~2200 load points: below the 2 % a plane alone needs
    (4, 0, 1.2, 1.2),  # no base seen at all
    (0, 0, 1.2, 2.0),  # nothing on the table: the floor, with the legs on it
])
def test_table_above_floor_needs_no_bases(objects, bases, table_at, support_at):
    """A table parallel to a supported floor, nearer the camera by more than the height band, wins as soon as
    objects stand over it, however few of their bases are seen."""
    pts = table_above_floor(objects, bases, table_at)
    support, qualified = find_support(pts, np.ones(len(pts), np.int32), 0.015, 0.5, 0.01, SupportConfig(), PlaneConfig())
    assert qualified
    assert support.fit.d == pytest.approx(support_at, abs=0.005)
    assert support.fit.normal @ [0, 0, -1] > 0.999


@pytest.mark.parametrize("objects, qualifies", [(1, True), (0, False)])
def test_table_above_unsupported_floor(objects, qualifies):
    """With nothing qualifying (one object showing no base, the floor's legs hidden), a loaded plane parallel to
    a farther one by more than the height band is the support; an empty table is not."""
    pts = table_above_floor(objects, 0, legs=False)
    support, qualified = find_support(pts, np.ones(len(pts), np.int32), 0.015, 0.5, 0.01, SupportConfig(), PlaneConfig())
    assert qualified is qualifies
    if qualifies:
        assert support.fit.d == pytest.approx(1.2, abs=0.005)


def test_a_tilted_floor_patch_past_the_table_edge_is_not_nearer():
    """Looking down (+z) at a table 1.2 m away; past its edge a small floor patch, all of it 1.9-2.1 m away, fits a
    plane tilted 31 degrees whose offset d (1.12 m) is smaller than the table's. The table is nearer where the
    surfaces are; the offset alone would pick the floor patch."""
    g = np.arange(-0.4, 0.4, 0.01)
    x, y = np.meshgrid(g, g[10:-10])
    table = np.stack([x.ravel(), y.ravel(), np.full(x.size, 1.2)], 1)
    fx, fy = np.meshgrid(np.arange(1.0, 1.3, 0.01), np.arange(-0.2, 0.2, 0.01))
    floor = np.stack([fx.ravel(), fy.ravel(), 0.6 * fx.ravel() + 1.31], 1)
    pts = np.concatenate([table, floor]).astype(np.float32)
    cands = []
    for sel in (np.arange(len(pts)) < len(table), np.arange(len(pts)) >= len(table)):
        n, d = fit_plane_lstsq(pts[sel])
        n, d = toward_camera(n, d)
        cands.append(candidate(pts, np.ones(len(pts), np.int32), PlaneFit(n, d, sel), 0.015, 0.5, 0.02, 0.01,
                               SupportConfig().base_band))
    table_c, floor_c = cands
    assert floor_c.fit.d < 1.15 < 1.19 < table_c.fit.d  # the offsets disagree with the geometry
    tol = SupportConfig().base_band
    assert nearest([floor_c, table_c], pts, tol) is table_c
    assert nearest([table_c, floor_c], pts, tol) is table_c


def test_posecnn_frame_with_a_floor_patch_keeps_its_table():
    """posecnn-nv 000002 (real RealSense frame): the floor past the table's far edge fits a tilted plane with a
    smaller offset than the table; the support is the table, and the objects on it are found."""
    from pathlib import Path

    from geomdet.pipeline import Pipeline

    real = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-dev" / "posecnn-nv"
    if not (real / "000002-depth.png").exists():
        pytest.skip(f"real-dev frames not found at {real}")
    cam = CameraModel.load(real / "camera.json")
    frame = load_png_pair(real / "000002-color.png", real / "000002-depth.png", cam)
    det = Pipeline().detect(frame)
    K = cam.depth
    v, u = np.mgrid[400:470:4, 20:120:4]  # bare table in the near left corner of the image
    z = frame.depth[v, u]
    ok = z > 0
    p = np.stack([(u[ok] - K.cx) / K.fx * z[ok], (v[ok] - K.cy) / K.fy * z[ok], z[ok]], 1)
    assert np.median(np.abs(p @ np.asarray(det.plane.normal) + det.plane.d)) < 0.01
    assert len(det.objects) >= 3


def box_scene_voxels(gaps_m=0.06):
    """Voxels of four separated boxes on a table seen by a Kinect from 1 m, and which voxels lie above the
    table top (world z > 1.5 cm, from the known camera pose)."""
    boxes = [((-0.3, -0.1, 0.0), (-0.2, 0.05, 0.12)), ((-0.2 + gaps_m, -0.1, 0.0), (0.0, 0.0, 0.2)),
             ((0.1, 0.05, 0.0), (0.25, 0.2, 0.08)), ((0.0, -0.3, 0.0), (0.05, -0.25, 0.3))]
    eye, target = (0.0, -0.8, 0.6), (0.0, 0.0, 0.0)
    depth = render(Scene(boxes=boxes), eye=eye, target=target, intr=KINECT)
    vox = VoxelHasher()(depth, KINECT, 0.01)
    R, c = look_at(eye, target)
    world = vox.centroids.astype(np.float64) @ R.T + c
    return vox, world[:, 2] > 0.015, len(boxes)


@pytest.mark.parametrize("tolerance", [0.01, 0.02, 0.035])
def test_clusters_equal_brute_force_components(frame, tolerance):
    vox = VoxelHasher()(frame.depth, frame.camera.depth, 0.01)
    fit = segment_plane(vox.centroids, 0.015)
    keep = ~fit.inliers & (fit.height(vox.centroids) > 0.015)
    root = cluster_voxels(vox, keep, tolerance)
    reach = int(np.ceil(tolerance / vox.leaf - 1e-9))
    idx, ref = brute_force_components(vox.centroids, vox.grid, keep, tolerance, reach)
    assert np.array_equal(np.flatnonzero(root >= 0), idx)
    assert partition(zip(idx, root[idx])) == partition(zip(idx, ref))


def test_hash_and_dense_neighbour_lookup_agree(frame):
    vox = VoxelHasher()(frame.depth, frame.camera.depth, 0.01)
    fit = segment_plane(vox.centroids, 0.015)
    keep = ~fit.inliers & (fit.height(vox.centroids) > 0.015)
    np.testing.assert_array_equal(cluster_voxels(vox, keep, 0.02), cluster_voxels(vox, keep, 0.02, max_dense_cells=0))


@pytest.mark.slow
def test_clusters_equal_open3d_dbscan_on_separated_objects():
    import open3d as o3d

    vox, keep, n_boxes = box_scene_voxels()
    root = cluster_voxels(vox, keep, 0.02)
    clusters = components_to_clusters(root, min_voxels=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vox.centroids[keep].astype(np.float64)))
    labels = np.asarray(pcd.cluster_dbscan(0.02, 1))
    idx = np.flatnonzero(keep)
    assert partition(zip(idx, labels)) == sorted(map(frozenset, (set(c.tolist()) for c in clusters)), key=min)
    assert len([c for c in clusters if len(c) >= 20]) == n_boxes


def test_components_size_filter():
    root = np.array([-1, 1, 1, 1, 4, 4, 6, -1], np.int32)
    assert [c.tolist() for c in components_to_clusters(root, 2)] == [[1, 2, 3], [4, 5]]
    assert [c.tolist() for c in components_to_clusters(root, 1, 2)] == [[4, 5], [6]]
    assert components_to_clusters(np.full(5, -1, np.int32)) == []
