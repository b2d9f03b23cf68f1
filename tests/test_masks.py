"""Pinholes of the label image (geomdet.proposals.masks) on hand-built label and depth images, and the measurements of the
pixels that fill them."""
import numpy as np

from geomdet import CameraModel, Intrinsics
from geomdet.proposals.masks import fill_object_holes, hole_pixels
from geomdet.proposals.objects import ObjectPixels


def scene():
    labels = np.zeros((120, 160), np.uint16)
    depth = np.full(labels.shape, 1.2, np.float32)  # the table behind
    labels[20:60, 20:70], depth[20:60, 20:70] = 1, 0.9
    labels[20:60, 70:120], depth[20:60, 70:120] = 2, 0.95
    return labels, depth


def filled(labels, depth, **rule):
    out = labels.copy()
    r, q, k = hole_pixels(labels, depth, **rule)
    out[r, q] = k
    return out


def test_pinholes_at_the_surface_are_filled():
    labels, depth = scene()
    holes = labels.copy()
    holes[30:32, 30:33] = 0  # depth at the object's surface, voxels of no object
    holes[40, 90] = 0
    holes[50, 100] = 0
    depth[50, 100] = 0.965  # 1.5 cm behind its neighbours: still the surface
    assert (filled(holes, depth) == labels).all()


def test_holes_that_see_through_have_no_depth_gaps_and_open_regions_stay():
    labels, depth = scene()
    holes = labels.copy()
    holes[45:50, 40:45] = 0  # a handle's eye: the table 30 cm behind shows through
    depth[45:50, 40:45] = 1.2
    holes[30, 30] = 0  # no depth: no point to add
    depth[30, 30] = 0.0
    holes[25:35, 69:71] = 0  # a crack between the two objects: bordered by two labels
    holes[20:25, 100:110] = 0  # open to the outside
    assert (filled(holes, depth) == holes).all()
    assert (filled(holes, depth, max_depth=0.5) == holes).all()


def test_large_holes_stay():
    labels, depth = scene()
    holes = labels.copy()
    holes[25:55, 25:60] = 0  # 1050 pixels, more than 1e-3 of the image (19.2)
    assert (filled(holes, depth) == holes).all()
    assert (filled(holes, depth, max_hole_fraction=0.06) == labels).all()
    assert len(hole_pixels(np.zeros_like(holes), depth)[0]) == 0


def test_filled_pixels_are_measured_with_their_object():
    """Counts, centroids, 3D boxes and colour-image extents equal those computed from every pixel of the filled
    mask (numpy over the final label image)."""
    labels, depth = scene()
    v, u = np.mgrid[0:120, 0:160]
    depth = (depth + 0.001 * u).astype(np.float32)  # a slope, so that every pixel's point differs
    intr = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    cam = CameraModel(intr, color=intr, depth_to_color=np.array([[1, 0, 0, 0.025], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))

    def measure(lab):
        out = []
        for k in (1, 2):
            r, q = np.nonzero(lab == k)
            p = intr.deproject(np.stack([q, r], 1), depth[r, q].astype(np.float64))
            uv = cam.project_to_color(p)
            out.append((len(r), p.mean(0), p.min(0), p.max(0), [*uv.min(0), *uv.max(0)]))
        return out

    holes = labels.copy()
    holes[30:32, 30:33] = 0
    holes[40:43, 90] = 0
    holes[21, 21] = 0  # next to the box's corner, still enclosed
    before = measure(holes)
    stats = ObjectPixels(labels=holes, counts=np.array([b[0] for b in before]),
                         centroids=np.array([b[1] for b in before]), box_min=np.array([b[2] for b in before]),
                         box_max=np.array([b[3] for b in before]), image_extent=np.array([b[4] for b in before]))
    out = fill_object_holes(stats, depth, cam, 0.2, 4.0)
    assert (out.labels == labels).all() and (stats.labels == holes).all(), "filled, the input unchanged"
    for k, (n, mean, lo, hi, ext) in enumerate(measure(labels)):
        assert out.counts[k] == n
        np.testing.assert_allclose(out.centroids[k], mean, atol=1e-9)
        np.testing.assert_allclose(out.box_min[k], lo, atol=1e-9)
        np.testing.assert_allclose(out.box_max[k], hi, atol=1e-9)
        np.testing.assert_allclose(out.image_extent[k], ext, atol=1e-9)
