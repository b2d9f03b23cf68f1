"""A frame's voxels and objects do not depend on the frames a pipeline saw before, nor on the device or path:
the voxels come in one canonical order (that of each voxel's first pixel in raster order) on every device,
whatever the hash table's size, and RANSAC, which samples voxels by index, then sees the same list."""
import numpy as np
import pytest
import warp as wp

from geomdet import CameraModel, load_png_pair
from geomdet.device_path import FrameVoxels
from geomdet.pipeline import Pipeline
from geomdet.proposals.voxels import VoxelHasher

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])
NAMES = ["learn0", "learn12", "learn20", "learn36", "learn42"]


@pytest.fixture(scope="module")
def frames(samples):
    cam = CameraModel.load(samples / "camera.json")
    return [load_png_pair(samples / f"{n}-color.png", samples / f"{n}-depth.png", cam) for n in NAMES]


def first_pixels(cloud):
    """Per voxel the raster index (v * W + u) of its first pixel, and its pixel count, from the pixel -> voxel
    map alone (numpy)."""
    pv = cloud.pixel_voxel.ravel()
    valid = np.flatnonzero(pv >= 0)
    first = np.full(len(cloud), np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first, pv[valid], valid)
    return first, np.bincount(pv[valid], minlength=len(cloud))


def assert_identical_voxels(a, b):
    np.testing.assert_array_equal(a.grid, b.grid)
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.centroids, b.centroids)
    np.testing.assert_array_equal(a.pixel_voxel, b.pixel_voxel)


def make_voxels(kind, device):
    return VoxelHasher(device) if kind == "hasher" else FrameVoxels(device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["hasher", "frame"])
@pytest.mark.parametrize("stride", [1, 2])
def test_voxels_in_first_pixel_order(frames, device, kind, stride):
    """Voxels are listed by their first pixel in raster order, every pixel of a voxel is counted in it."""
    voxels = make_voxels(kind, device)
    for f in frames[:3]:
        cloud = voxels(f.depth, f.camera.depth, 0.01, stride=stride)
        first, per_voxel = first_pixels(cloud)
        assert len(cloud) > 1000
        assert np.all(np.diff(first) > 0), "voxels out of first-pixel order"
        np.testing.assert_array_equal(per_voxel, cloud.counts)


@pytest.mark.parametrize("device", DEVICES)
def test_voxels_do_not_depend_on_the_table(frames, device):
    """The same frame gives the same voxel list from a fresh hasher, one with a table 64 times larger, one that
    grew on a frame of noise before, and the device path's fixed-size table."""
    f = frames[0]
    fresh = VoxelHasher(device)(f.depth, f.camera.depth, 0.01)
    big = VoxelHasher(device, capacity=1 << 21)(f.depth, f.camera.depth, 0.01)
    assert_identical_voxels(big, fresh)
    grown = VoxelHasher(device)
    noise = np.random.default_rng(18).uniform(0.3, 3.0, f.depth.shape).astype(np.float32)
    assert len(grown(noise, f.camera.depth, 0.01)) > 100_000
    assert_identical_voxels(grown(f.depth, f.camera.depth, 0.01), fresh)
    assert_identical_voxels(FrameVoxels(device)(f.depth, f.camera.depth, 0.01), fresh)


def detection_record(det):
    return [o.to_dict() for o in det.objects], det.labels


def assert_identical_detections(a, b):
    objects_a, labels_a = detection_record(a)
    objects_b, labels_b = detection_record(b)
    assert objects_a == objects_b
    np.testing.assert_array_equal(labels_a, labels_b)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["hasher", "frame"])
def test_objects_do_not_depend_on_history(frames, device, kind):
    """A pipeline that saw other frames first (among them a frame of noise that grows the host path's voxel
    table) gives each frame exactly the objects and label image of a fresh pipeline."""
    noise = np.random.default_rng(18).uniform(0.3, 3.0, frames[0].depth.shape).astype(np.float32)
    voxels = make_voxels(kind, device)
    seasoned = Pipeline(device=device, voxels=voxels)
    voxels(noise, frames[0].camera.depth, 0.01)
    for f in frames[::-1]:
        seasoned.detect(f)
    for f in frames:
        assert_identical_detections(seasoned.detect(f), Pipeline(device=device, voxels=make_voxels(kind, device)
                                                                 ).detect(f))


@pytest.mark.parametrize("device", DEVICES)
def test_host_path_equals_device_path(frames, device):
    """The host path (VoxelHasher, host stages) and the device path (FrameVoxels, device stages) give exactly
    the same objects and label image on the bundled frames."""
    host = Pipeline(device=device, voxels=VoxelHasher(device))
    dev = Pipeline(device=device, voxels=FrameVoxels(device))
    for f in frames:
        a, b = host.detect(f), dev.detect(f)
        assert a.objects
        assert_identical_detections(a, b)


@pytest.mark.skipif(len(DEVICES) == 1, reason="no CUDA device")
def test_cuda_voxels_and_objects_equal_cpu(frames):
    """On a GPU, where the insertion races, both voxel stages give the CPU's voxel list to the bit (the same
    order, fixed-point sums converted pixel by pixel), so the pipeline finds the CPU's objects."""
    for stride in (1, 2):
        for f in frames:
            ref = VoxelHasher("cpu")(f.depth, f.camera.depth, 0.01, stride=stride)
            assert_identical_voxels(VoxelHasher("cuda:0")(f.depth, f.camera.depth, 0.01, stride=stride), ref)
            assert_identical_voxels(FrameVoxels("cuda:0")(f.depth, f.camera.depth, 0.01, stride=stride), ref)
    cpu, gpu = Pipeline(device="cpu"), Pipeline(device="cuda:0")
    for f in frames:
        a, b = cpu.detect(f), gpu.detect(f)
        assert [o.n_voxels for o in a.objects] == [o.n_voxels for o in b.objects]
        assert [o.box for o in a.objects] == [o.box for o in b.objects]
        for x, y in zip(a.objects, b.objects):
            np.testing.assert_allclose(x.position, y.position, atol=1e-5)
