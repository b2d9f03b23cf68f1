"""The same kernels on CUDA give the CPU's answers (runs only where Warp sees a CUDA device)."""
import numpy as np
import pytest
import warp as wp

from geomdet import CameraModel, load_png_pair
from geomdet.proposals.cluster import cluster_voxels
from geomdet.pipeline import Pipeline
from geomdet.proposals.plane import segment_plane
from geomdet.proposals.voxels import VoxelHasher

wp.init()
pytestmark = pytest.mark.skipif(not wp.get_cuda_device_count(), reason="no CUDA device")
NAMES = ["learn0", "learn12", "learn20", "learn36", "learn42"]


@pytest.fixture(scope="module", params=NAMES)
def frame(request, samples):
    cam = CameraModel.load(samples / "camera.json")
    n = request.param
    return load_png_pair(samples / f"{n}-color.png", samples / f"{n}-depth.png", cam)


def by_key(v):
    order = np.lexsort(v.grid.T[::-1])
    return v.grid[order], v.counts[order], v.centroids[order]


@pytest.mark.parametrize("stride", [1, 2])
def test_voxels_cuda_equal_cpu(frame, stride):
    a = by_key(VoxelHasher("cpu")(frame.depth, frame.camera.depth, 0.01, stride=stride))
    b = by_key(VoxelHasher("cuda:0")(frame.depth, frame.camera.depth, 0.01, stride=stride))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_allclose(a[2], b[2], atol=1e-6)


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


def test_pipeline_cuda_matches_cpu_and_repeats(frame):
    c = Pipeline(device="cpu").detect(frame)
    g1 = Pipeline(device="cuda:0").detect(frame)
    g2 = Pipeline(device="cuda:0").detect(frame)
    assert [o.to_dict() for o in g1.objects] == [o.to_dict() for o in g2.objects]
    assert len(c.objects) == len(g1.objects)
    for a, b in zip(sorted(c.objects, key=lambda o: o.position), sorted(g1.objects, key=lambda o: o.position)):
        assert np.linalg.norm(np.subtract(a.position, b.position)) < 0.002
        assert abs(a.n_points - b.n_points) <= 0.02 * a.n_points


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
