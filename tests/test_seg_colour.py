"""The crease-share rule's tests of a rescued piece (geomdet.proposals.split: voxel_lab, adjacent_labels,
outline_shared, keep_separate)."""
import types

import cv2
import numpy as np
import warp as wp
from scipy.spatial import cKDTree

from geomdet.proposals.split import adjacent_labels, keep_separate, outline_shared, voxel_lab


class Flat:
    """A colour camera seeing point (x, y, z) at pixel (x, y)."""

    def project_to_color(self, points):
        return np.asarray(points, dtype=np.float64)[:, :2]


def test_voxel_lab_matches_opencv_and_marks_points_outside_the_image():
    rgb = np.random.default_rng(0).integers(0, 256, (4, 60, 3)).astype(np.uint8)
    v, u = np.mgrid[0:4, 0:60]
    points = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    expected = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab).reshape(-1, 3)
    got = voxel_lab(points, rgb, Flat())
    assert np.abs(got - expected).max() < 0.5  # OpenCV's float conversion rounds its constants differently
    outside = voxel_lab(np.array([[-1.0, 0.0, 1.0], [60.0, 0.0, 1.0], [0.0, 4.0, 1.0]]), rgb, Flat())
    assert np.isnan(outside).all()


def test_adjacent_labels_are_the_face_neighbours_of_the_flagged_labels():
    rng = np.random.default_rng(1)
    cells = np.unique(rng.integers(0, 6, (150, 3)), axis=0)  # a sparse 6 x 6 x 6 block of occupied cells
    label = rng.integers(-1, 5, len(cells))
    origin = (10, -3, 40)
    grid = cells + np.array(origin)
    dense = np.full((6, 6, 6), -1, dtype=np.int32)
    dense[tuple(cells.T)] = np.arange(len(cells))
    voxels = types.SimpleNamespace(grid=grid.astype(np.int32))
    of = np.zeros(len(cells), dtype=bool)
    of[[1, 3]] = True
    got = adjacent_labels(label, voxels, origin, wp.array(dense, dtype=wp.int32, device="cpu"), of)
    expected = set()
    for i, j in cKDTree(cells).query_pairs(1.01):  # face neighbours: one cell apart
        a, b = label[i], label[j]
        if a >= 0 and b >= 0 and a != b:
            expected |= {(a, b)} if of[a] else set()
            expected |= {(b, a)} if of[b] else set()
    assert got == expected and expected


def test_a_small_piece_stays_apart_only_if_its_colour_differs_from_every_piece_it_touches():
    # voxels 0-9: piece 0 (large, red); 10-19: piece 10 (large, blue); 20-24: piece 20 (small, green, beside 0);
    # 25-29: piece 25 (small, red like piece 0, beside 10 and 0). After dissolving, both small ones went to 10.
    core = np.repeat([0, 10, 20, 25], [10, 10, 5, 5])
    label = core.copy()
    label[20:30] = 10
    share = core.copy()
    lab = np.zeros((30, 3))
    lab[0:10] = (50, 60, 40)  # red
    lab[10:20] = (40, 20, -60)  # blue
    lab[20:25] = (80, -60, 60)  # green
    lab[25:30] = (52, 58, 41)  # red again: delta E 3 from piece 0
    saved = np.zeros(30, dtype=bool)
    saved[[20, 25]] = True
    adjacent = {(20, 0), (20, 10), (25, 10), (25, 0)}
    out = keep_separate(label, core, share, saved, None, 0.0, lambda index: lab[index], 25.0, adjacent)
    assert (out[20:25] == 20).all(), "green beside red and blue is an object of its own"
    assert (out[25:30] == 10).all(), "red beside the red piece is a strip of it: it stays dissolved"
    assert (out[:20] == core[:20]).all()
    # with no neighbour but the one it went to, the red strip differs from blue and stays apart
    out = keep_separate(label, core, share, saved, None, 0.0, lambda index: lab[index], 25.0, set())
    assert (out[25:30] == 25).all()
    # the outline test alone: the red strip mostly bordered by the table stands apart, the green one does not
    shared = np.full(30, np.nan)
    shared[20], shared[25] = 0.6, 0.1
    out = keep_separate(label, core, share, saved, shared, 0.25)
    assert (out[20:25] == 10).all() and (out[25:30] == 25).all()
    # either test suffices
    out = keep_separate(label, core, share, saved, shared, 0.25, lambda index: lab[index], 25.0, adjacent)
    assert (out[20:25] == 20).all() and (out[25:30] == 25).all()


def test_outline_shared_counts_the_pixel_pairs_leaving_a_piece_that_land_on_another():
    # a 6 x 8 grid of hashed pixels (stride 1), one voxel per pixel: piece 7 a 2 x 2 block at rows 1-2, columns
    # 1-2, piece 30 filling columns 3-5 of rows 0-4, the rest table (voxels of no piece) or no depth (row 5)
    h, w = 6, 8
    voxel = np.arange(h * w).reshape(h, w)
    label = np.full(h * w, -1)
    label[voxel[1:3, 1:3].ravel()] = 7
    label[voxel[0:5, 3:6].ravel()] = 30
    slot = voxel.copy()
    slot[5] = -1  # no depth
    voxels = types.SimpleNamespace(pixel_slot=slot, slot_voxel=np.arange(h * w))
    got = outline_shared(label, np.array([7, 30]), voxels, 1)
    assert got[7] == 2 / 8  # 8 pairs leave the block, the 2 on its right side into piece 30
    # piece 30: 5 pairs on its left and 5 on its right (rows 0-4), 3 below it into row 5 (no depth), none above
    # (the image's edge); 2 of them, on its left, land on piece 7
    assert got[30] == 2 / 13
    assert np.isnan(got[0]) and np.isnan(got[8])


def test_the_outline_test_holds_only_for_round_pieces():
    # pieces 0 (large) and 10, 20 (small, both mostly bordered by the table): 10 a round blob, 20 a thin rod (a
    # banana's tip); both would join piece 0
    rng = np.random.default_rng(2)
    blob = rng.normal(0.0, 0.02, (10, 3))
    rod = np.stack([np.linspace(0.0, 0.1, 10), rng.normal(0.0, 0.002, 10), rng.normal(0.0, 0.002, 10)], axis=1)
    centroids = np.concatenate([rng.normal(0.3, 0.05, (10, 3)), blob, rod]).astype(np.float32)
    core = np.repeat([0, 10, 20], 10)
    label = np.zeros(30, dtype=np.int64)
    saved = np.zeros(30, dtype=bool)
    saved[[10, 20]] = True
    shared = np.full(30, np.nan)
    shared[10] = shared[20] = 0.1
    out = keep_separate(label, core, core.copy(), saved, shared, 0.25, centroids=centroids, min_roundness=0.5)
    assert (out[10:20] == 10).all(), "the round piece stands apart"
    assert (out[20:30] == 0).all(), "the rod stays with its object"
    out = keep_separate(label, core, core.copy(), saved, shared, 0.25, centroids=centroids, min_roundness=0.0)
    assert (out[20:30] == 20).all(), "without the roundness condition the rod stands apart too"
