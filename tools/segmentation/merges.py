"""Why each merge happens: the step of the split where two ground-truth objects of one merged proposal end up in
one piece (run from the repository root).

usage: python tools/segmentation/merges.py FRAMES [CONFIG.json]

For every proposal holding most of two or more objects (tools/segmentation/failures.py's "merged"), each object's
voxels (the hashed pixels' majority ground-truth id) are followed through geomdet.proposals.split.split_clusters:
  never cut     the pieces (the kept voxels less creases and depth-edge voxels, linked) already join them; then
                `contact`: their voxels within the cluster tolerance of each other, and how many of those lie in
                a concave patch (`_crease_patches`), i.e. do not cut
  dissolved     they were pieces apart, but one was small by its crease-free core (< min_piece) and was dissolved
                into the other (and `keep_separate` did not restore it)
  rejoined      `rejoin_unrelated` joined their pieces (no depth edge had one in front of the other)
  other         a later step (voxels no piece reached, joining the cluster's largest piece)
Prints one line per merged pair and the counts per cause.
"""
import argparse
import collections
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import geomdet.pipeline as pipeline
import geomdet.proposals.split as split
from geomdet import CameraModel
from geomdet.cli.detect import load_config
from geomdet.cli.eval_seg import find_upwards
from geomdet.evaluation.segmentation import read_ground_truth
from geomdet.frame import find_frames, load_png_pair

STEPS = {}


def record(name):
    """Wrap geomdet.proposals.split.`name` so that its (first) array result is kept in STEPS[name] (a list)."""
    original = getattr(split, name)

    def wrapped(*args, **kwargs):
        out = original(*args, **kwargs)
        STEPS.setdefault(name, []).append((args, np.array(out) if isinstance(out, np.ndarray) else out))
        return out

    setattr(split, name, wrapped)


def voxel_objects(voxels, gt: np.ndarray) -> np.ndarray:
    """Majority ground-truth id of each voxel's hashed pixels (-1 where none)."""
    pv = voxels.pixel_voxel
    on = pv >= 0
    code, count = np.unique(pv[on].astype(np.int64) * 100000 + gt[on], return_counts=True)
    best, owner = np.zeros(len(voxels)), np.full(len(voxels), -1)
    for c, k in zip(code.tolist(), count.tolist()):
        v, g = divmod(c, 100000)
        if k > best[v]:
            best[v], owner[v] = k, g
    return owner


def apart(label: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the labelled voxels of a and of b share no label."""
    la, lb = label[a], label[b]
    return np.intersect1d(la[la >= 0], lb[lb >= 0]).size == 0


def cause(owner, ids, tolerance, keep) -> list[str]:
    links = STEPS.get("link_components", [])
    if not links:
        return ["not split (too small, or no crease and no edge)"]
    mask, pieces = links[-1][0][1], links[-1][1]  # the last labelling before the growth: the pieces
    voxels = links[-1][0][0]
    patch = STEPS["_crease_patches"][-1][1] if "_crease_patches" in STEPS else np.zeros(len(owner), dtype=bool)
    grown = [o for _, o in STEPS.get("grow_labels", [])]
    rejoined = [o for _, o in STEPS.get("rejoin_unrelated", [])]
    out = []
    for i, x in enumerate(ids):
        for y in ids[i + 1:]:
            a, b = np.flatnonzero((owner == x) & keep), np.flatnonzero((owner == y) & keep)
            if len(a) == 0 or len(b) == 0:
                continue
            if not apart(pieces, a, b):
                near = cKDTree(voxels.centroids[a]).query_ball_point(voxels.centroids[b], tolerance)
                touch = np.unique(np.array([v for j, lst in enumerate(near) if lst for v in [b[j], *a[lst]]], dtype=np.int64))
                out.append(f"{x}-{y} never cut (contact {len(touch)} voxels, {int(patch[touch].sum())} in a patch)")
            elif grown and not apart(grown[-1], a, b):
                out.append(f"{x}-{y} dissolved")
            elif rejoined and not apart(rejoined[-1], a, b):
                out.append(f"{x}-{y} rejoined")
            else:
                out.append(f"{x}-{y} other")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("frames")
    ap.add_argument("config", nargs="?")
    args = ap.parse_args()
    for name in ("link_components", "grow_labels", "rejoin_unrelated", "_crease_patches"):
        record(name)
    folder = Path(args.frames)
    camera = CameraModel.load(find_upwards(folder, "camera.json"))
    pipe = pipeline.Pipeline(load_config(args.config))
    tolerance = pipe.config.cluster.tolerance
    captured = {}
    real_split = pipeline.split_objects

    def capturing(voxels, objects, extents, root, *a, **k):
        captured["voxels"], captured["keep"] = voxels, root >= 0
        STEPS.clear()
        return real_split(voxels, objects, extents, root, *a, **k)

    pipeline.split_objects = capturing
    counts = collections.Counter()
    for name, color, depth in find_frames(folder):
        captured.clear()
        STEPS.clear()
        det = pipe.detect(load_png_pair(color, depth, camera))
        if "voxels" not in captured:
            continue
        ids_image, _ = read_ground_truth(folder, name)
        gt = np.where(ids_image >= 2, ids_image, 0)
        owner = voxel_objects(captured["voxels"], gt)
        for p in [int(p) for p in np.unique(det.labels) if p > 0]:
            mine = det.labels == p
            held = [int(g) for g in np.unique(gt[mine]) if g > 0
                    and np.count_nonzero(mine & (gt == g)) > 0.5 * np.count_nonzero(gt == g)]
            if len(held) >= 2:
                for line in cause(owner, held, tolerance, captured["keep"]):
                    print(name, line)
                    counts[line.split(" ", 1)[1].split(" (")[0]] += 1
    for k, v in sorted(counts.items()):
        print(f"{k:12s} {v:4d}")


if __name__ == "__main__":
    main()
