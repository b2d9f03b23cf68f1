"""Independent oracles and ground truth shared by the test modules: numpy's np.unique voxels, Open3D's RANSAC
plane, brute-force connected components (k-d tree + scipy), mOSD's ground-truth files and box-world checks."""
import csv

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from scenes import look_at

TOUCH_GAP_M = 0.025  # objects closer than this (3D, from the ground-truth labels) count as touching


def mosd_ground_truth(mosd):
    gt = {}
    for r in csv.DictReader(open(mosd / "gt_objects.csv")):
        gt.setdefault(r["file"].split("/")[-1][:-4], []).append(r)
    return gt


def separated_single_part_frames(mosd, gt, camera):
    """Learn frames whose objects are each one segment and lie > TOUCH_GAP_M apart, judged from the ground-truth
    label image (independent of the pipeline)."""
    out = []
    for name, rows in sorted(gt.items(), key=lambda kv: int(kv[0][5:])):
        if any(" " in r["part_labels"] for r in rows):
            continue
        lab = cv2.imread(str(mosd / "learn" / f"{name}-label.png"), cv2.IMREAD_ANYDEPTH)
        dep = cv2.imread(str(mosd / "learn" / f"{name}-depth.png"), cv2.IMREAD_ANYDEPTH) * camera.depth_scale
        v, u = np.nonzero(lab >= 20)
        pts = camera.depth.deproject(np.stack([u, v], 1), dep[v, u])
        ids = lab[v, u] // 10
        trees = {o: cKDTree(pts[ids == o]) for o in np.unique(ids)}
        gaps = [trees[a].query(pts[ids == b])[0].min() for a in trees for b in trees if a < b]
        if min(gaps) > TOUCH_GAP_M:
            out.append(name)
    return out


def unique_oracle(points, leaf):
    """Voxel keys, pixel counts and float64 centroids by np.unique over floor(p * (1 / leaf))."""
    keys = np.floor(points * np.float32(1.0 / leaf)).astype(np.int64)
    grid, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(grid), 3))
    np.add.at(sums, inverse.ravel(), points.astype(np.float64))
    return grid, counts, sums / counts[:, None]


def open3d_plane(points, threshold):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    model, _ = pcd.segment_plane(threshold, 3, 2000, probability=1.0)
    n, d = np.asarray(model[:3]), model[3]
    s = np.linalg.norm(n)
    n, d = n / s, d / s
    return (n, d) if d >= 0 else (-n, -d)


def assert_same_plane(ours, theirs):
    n, d = theirs
    angle = np.degrees(np.arccos(np.clip(abs(ours.normal @ n), -1, 1)))
    assert angle < 1.0, f"normals differ by {angle:.2f} degrees"
    assert abs(ours.d - d) < 0.003, f"offsets differ by {abs(ours.d - d) * 1000:.1f} mm"


def brute_force_components(centroids, grid, keep, tolerance, reach):
    """Reference: pairs of kept voxels within `tolerance` metres and `reach` cells, via a k-d tree."""
    idx = np.flatnonzero(keep)
    tree = cKDTree(centroids[idx])
    pairs = tree.query_pairs(tolerance, output_type="ndarray")
    near = np.abs(grid[idx[pairs[:, 0]]] - grid[idx[pairs[:, 1]]]).max(axis=1) <= reach
    pairs = pairs[near]
    n = len(idx)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return idx, labels


def partition(labels_per_index):
    groups = {}
    for i, l in labels_per_index:
        groups.setdefault(int(l), set()).add(int(i))
    return sorted(map(frozenset, groups.values()), key=min)


BOXES = [((-0.3, -0.1, 0.0), (-0.2, 0.0, 0.12)), ((-0.05, -0.1, 0.0), (0.05, 0.0, 0.2)),
         ((0.15, 0.05, 0.0), (0.3, 0.2, 0.08)), ((0.0, 0.15, 0.0), (0.06, 0.21, 0.25))]


def assert_boxes_found(det, boxes, eye, target):
    """One detection per box, each centroid inside its box (camera frame), none extra."""
    assert len(det.objects) == len(boxes), f"{len(det.objects)} detections for {len(boxes)} boxes"
    R, c = look_at(eye, target)
    world = [np.asarray(o.position) @ R.T + c for o in det.objects]
    for lo, hi in boxes:
        inside = [np.all(w >= np.array(lo) - 0.005) and np.all(w <= np.array(hi) + 0.005) for w in world]
        assert sum(inside) == 1, f"box {lo}-{hi}: {sum(inside)} detections inside"
