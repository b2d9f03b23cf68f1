"""The segmentation metrics of `geomdet eval-seg` (UOIS's multilabel_metrics) against hand-worked answers and an
independent, brute-force oracle (every matching tried, scipy.ndimage for the boundary dilation)."""
from itertools import permutations

import numpy as np
import pytest
from scipy import ndimage

from geomdet.evaluation.segmentation import boundary_map, boundary_tolerance_px, read_ground_truth, segmentation_metrics


def test_boundary_map_of_a_square_by_hand():
    m = np.zeros((6, 6), bool)
    m[1:4, 1:4] = True
    b = boundary_map(m)
    expected = np.zeros_like(m)
    expected[0, 0:4] = True  # above (differs from the pixel below or below-right)
    expected[1:4, 0] = True  # left of it
    expected[1:4, 3] = True  # its own right column
    expected[3, 1:4] = True  # its own bottom row
    assert (b == expected).all() and b.sum() == 12


def test_boundary_map_at_the_image_edge():
    m = np.zeros((4, 5), bool)
    m[2:, 3:] = True  # touches the bottom and right edges
    b = boundary_map(m)
    assert b[3, 2] and b[1, 4] and not b[2, 4] and not b[3, 3] and not b[3, 4]  # last row: right neighbour only,
    assert b.sum() == 5  # last column: the one below only; the corner never; the image edge is no boundary


def test_tolerance_is_a_fraction_of_the_diagonal():
    assert boundary_tolerance_px((480, 640)) == 3  # ceil(0.003 * 800) = ceil(2.4)
    assert boundary_tolerance_px((720, 1280)) == 5  # ceil(0.003 * 1468.6)


def two_objects():
    gt = np.zeros((40, 60), np.int32)
    gt[5:25, 5:25], gt[5:25, 30:50] = 2, 3
    return gt


def test_overlap_by_hand():
    gt = two_objects()
    pred = np.zeros_like(gt)
    pred[5:25, 5:25] = 1  # object 2 exactly
    pred[5:15, 30:50] = 7  # the top half of object 3
    m = segmentation_metrics(pred, gt)
    assert m["P"] == pytest.approx(1.0) and m["R"] == pytest.approx(600 / 800)
    assert m["F"] == pytest.approx(2 * 0.75 / 1.75)
    assert m["F75"] == pytest.approx(0.5) and m["F75_count"] == 1  # the half has F = 2/3
    assert (m["split"], m["merging"], m["once"]) == (0, 0, 1)  # the half holds no more than half of object 3


def test_one_proposal_over_two_objects_merges_them():
    gt = two_objects()
    m = segmentation_metrics(np.where(gt > 0, 9, 0), gt)
    assert m["P"] == pytest.approx(0.5) and m["R"] == pytest.approx(0.5) and m["F75"] == 0.0
    assert (m["merging"], m["split"], m["once"]) == (1, 0, 0)


def test_one_object_in_two_proposals_is_split():
    gt = two_objects()
    pred = np.where(gt == 3, 4, 0)
    pred[5:25, 5:15], pred[5:25, 15:25] = 1, 2
    m = segmentation_metrics(pred, gt)
    assert (m["split"], m["merging"], m["once"]) == (1, 0, 1)
    assert m["R"] == pytest.approx(600 / 800) and m["P"] == pytest.approx(600 / 800)


def test_perfect_and_shifted_boundaries():
    gt = np.zeros((480, 640), np.int32)
    gt[100:200, 100:300] = 2
    m = segmentation_metrics(np.where(gt > 0, 1, 0), gt)
    assert m["F"] == m["BF"] == m["BP"] == m["BR"] == 1.0
    near = np.roll(np.where(gt > 0, 1, 0), 3, axis=1)  # within the 3-pixel tolerance everywhere
    assert segmentation_metrics(near, gt)["BF"] == pytest.approx(1.0)
    far = np.roll(np.where(gt > 0, 1, 0), 10, axis=1)  # the left and right sides miss, top and bottom match
    b = segmentation_metrics(far, gt)
    assert 0.5 < b["BF"] < 1.0 and b["BP"] == pytest.approx(b["BR"], abs=0.02)


def test_edge_cases_as_uois():
    gt = two_objects()
    none = segmentation_metrics(np.zeros_like(gt), gt)
    assert (none["P"], none["R"], none["F"], none["BF"], none["F75"]) == (1.0, 0.0, 0.0, 0.0, 0.0)
    extra = segmentation_metrics(gt, np.zeros_like(gt))
    assert (extra["P"], extra["R"], extra["F"]) == (0.0, 1.0, 0.0)
    assert segmentation_metrics(np.zeros_like(gt), np.zeros_like(gt))["F"] == 1.0
    with pytest.raises(ValueError, match="ground truth"):
        segmentation_metrics(np.zeros((3, 3)), np.zeros((3, 4)))


def oracle(pred, gt, threshold=0.75):
    """multilabel_metrics written out pair by pair over whole images, every one-to-one matching tried."""
    radius = int(np.ceil(0.003 * np.sqrt(gt.shape[0] ** 2 + gt.shape[1] ** 2)))
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    disk = xx ** 2 + yy ** 2 <= radius ** 2

    def bmap(m):
        b = np.zeros_like(m)
        h, w = m.shape
        for r in range(h):
            for c in range(w):
                if r == h - 1 and c == w - 1:
                    continue
                nb = [m[r, c + 1]] if r == h - 1 else [m[r + 1, c]] if c == w - 1 else \
                    [m[r, c + 1], m[r + 1, c], m[r + 1, c + 1]]
                b[r, c] = any(m[r, c] != x for x in nb)
        return b

    gl, pl = [g for g in np.unique(gt) if g], [p for p in np.unique(pred) if p]
    F = np.zeros((len(gl), len(pl)))
    tp = np.zeros_like(F)
    bnd = np.zeros((len(gl), len(pl), 2))
    for i, g in enumerate(gl):
        for j, p in enumerate(pl):
            gm, pm = gt == g, pred == p
            tp[i, j] = (gm & pm).sum()
            pr, rc = tp[i, j] / pm.sum(), tp[i, j] / gm.sum()
            F[i, j] = 2 * pr * rc / (pr + rc) if tp[i, j] else 0.0
            gb, pb = bmap(gm), bmap(pm)
            bnd[i, j] = (pb & ndimage.binary_dilation(gb, disk)).sum(), (gb & ndimage.binary_dilation(pb, disk)).sum()
    best = max(permutations(range(len(pl)), len(gl)), key=lambda js: sum(F[i, j] for i, j in enumerate(js)))
    idx = (np.arange(len(gl)), np.array(best))
    P, R = tp[idx].sum() / (pred > 0).sum(), tp[idx].sum() / (gt > 0).sum()
    bp = bnd[idx][:, 0].sum() / sum(bmap(pred == p).sum() for p in pl)
    br = bnd[idx][:, 1].sum() / sum(bmap(gt == g).sum() for g in gl)
    return {"P": P, "R": R, "F": 2 * P * R / (P + R), "BP": bp, "BR": br, "BF": 2 * bp * br / (bp + br),
            "F75_count": int((F[idx] > threshold).sum())}


@pytest.mark.parametrize("seed", range(6))
def test_against_the_brute_force_oracle(seed):
    """Rectangles for objects; proposals shifted, grown, cut in two or merged with a neighbour."""
    rng = np.random.default_rng(seed)
    gt = np.zeros((90, 120), np.int32)
    pred = np.zeros_like(gt)
    cells = [(r, c) for r in range(3) for c in range(4)]
    chosen = rng.choice(len(cells), size=4, replace=False)
    for k, cell in enumerate(chosen):
        r, c = cells[cell]
        r0, c0 = 30 * r + rng.integers(1, 6), 30 * c + rng.integers(1, 6)
        h, w = rng.integers(12, 24, size=2)
        gt[r0:r0 + h, c0:c0 + w] = 2 + k
        dr, dc = rng.integers(-4, 5, size=2)
        pr0, pc0 = max(r0 + dr, 0), max(c0 + dc, 0)
        pred[pr0:pr0 + h + rng.integers(-3, 4), pc0:pc0 + w + rng.integers(-3, 4)] = 1 + k
    cut = pred == 1
    cols = np.flatnonzero(cut.any(axis=0))
    pred[:, cols[len(cols) // 2]:][cut[:, cols[len(cols) // 2]:]] = 9  # proposal 1 cut in two
    pred[(gt == 4) & (pred == 0)] = 3  # proposal 3 also covers what it missed of object 4
    got, want = segmentation_metrics(pred, gt), oracle(pred, gt)
    for k in ("P", "R", "F", "BP", "BR", "BF"):
        assert got[k] == pytest.approx(want[k], abs=1e-12), k
    assert got["F75_count"] == want["F75_count"]


def test_instances_png_reads_objects_only(tmp_path):
    import cv2

    inst = np.zeros((10, 12), np.uint16)
    inst[:, :] = 2  # table
    inst[0:3, 0:3] = 3  # robot
    inst[4:8, 4:8], inst[1:3, 8:11] = 101, 102
    cv2.imwrite(str(tmp_path / "00-instances.png"), inst)
    ids, centroids = read_ground_truth(tmp_path, "00")
    assert set(np.unique(ids).tolist()) == {0, 101, 102} and centroids == {}
    assert (ids == 101).sum() == 16
    with pytest.raises(FileNotFoundError, match="01-instances.png"):
        read_ground_truth(tmp_path, "01")
