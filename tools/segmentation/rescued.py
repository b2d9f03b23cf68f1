"""The pieces `piece_with_crease` rescues (small without their crease share, not with it), scored against the
ground truth, with the two measures that decide whether they stay apart (run from the repository root).

usage: python tools/segmentation/rescued.py FRAMES [FRAMES ...]

For each rescued piece: its set, frame, voxels (core / with its share), the CIE76 delta E of its median colour
against the piece it would join and every piece next to it (the least of these), its verdict (`object` when most
of its pixels, its crease share included, belong to one ground-truth object and hold most of that object's
pixels; `fragment` otherwise: a part of an object, or of nothing), and the fraction of its outline bordering other pieces (`outline_shared`). Prints both measures'
percentiles per kind, to choose SplitConfig.piece_contrast and max_shared_outline on the ground truth rather than
on the pipeline's scores.
"""
import sys
from pathlib import Path

import numpy as np

import geomdet.proposals.split as split
from geomdet import CameraModel
from geomdet.cli.eval_seg import find_upwards
from geomdet.config import ProposalConfig
from geomdet.evaluation.segmentation import read_ground_truth
from geomdet.frame import find_frames, load_png_pair
from geomdet.pipeline import Pipeline

CONFIG = {"split": {"piece_with_crease": True, "piece_contrast": 1e-9, "max_shared_outline": 1.0,
                    "min_roundness": 0.0}}  # every rescued piece recorded, (nearly) all kept


def main() -> None:
    records = []
    original = split.keep_separate

    def recording(label, core, sized, saved, shared, max_shared, lab=None, contrast=0.0, adjacent=None,
                  centroids=None, min_roundness=0.0):
        for piece in np.flatnonzero(saved).tolist():
            own = core == piece
            into = label[own]
            into = into[into >= 0]
            if len(into) == 0:
                continue
            target = int(np.bincount(into).argmax())
            a = lab(np.flatnonzero(own))
            a = a[np.isfinite(a).all(axis=1)]
            de = np.nan
            for q in {target} | {q for p, q in (adjacent or ()) if p == piece and q != piece}:
                b = lab(np.flatnonzero(core == q))
                b = b[np.isfinite(b).all(axis=1)]
                if len(a) and len(b):
                    de = np.nanmin([de, float(np.linalg.norm(np.median(a, axis=0) - np.median(b, axis=0)))])
            records.append({"piece": np.flatnonzero(own), "share": np.flatnonzero((sized == piece) & (label == target)),
                            "target": np.flatnonzero(label == target), "de": de,
                            "shared": float(shared[piece]) if shared is not None else np.nan})
        return original(label, core, sized, saved, shared, max_shared, lab, contrast, adjacent, centroids,
                        min_roundness)

    split.keep_separate = recording
    pipe = Pipeline(ProposalConfig.from_dict(CONFIG))
    rows = []
    for folder in map(Path, sys.argv[1:]):
        camera = CameraModel.load(find_upwards(folder, "camera.json"))
        for name, color, depth in find_frames(folder):
            records.clear()
            frame = load_png_pair(color, depth, camera)
            pipe.detect(frame)
            gt, _ = read_ground_truth(folder, name)
            if not records:
                continue
            pixel_voxel = LAST["pixel_voxel"]
            seen = pixel_voxel >= 0  # the hashed pixels: those the voxels hold
            for r in records:
                mine = seen & np.isin(pixel_voxel, np.concatenate([r["piece"], r["share"]]))
                ids = gt[mine]
                ids = ids[ids > 0]
                verdict = "fragment"
                if len(ids):
                    obj = int(np.bincount(ids).argmax())
                    whole = np.count_nonzero(seen & (gt == obj))
                    if np.count_nonzero(ids == obj) > 0.5 * len(ids) and np.count_nonzero(ids == obj) > 0.5 * whole:
                        verdict = "object"  # mostly one object, and most of it
                rows.append((folder.name, name, len(r["piece"]), len(r["share"]), r["de"], verdict, r["shared"]))
    for row in rows:
        print(*row)
    for kind in ("object", "fragment"):
        for column, what in ((4, "delta E"), (6, "outline shared")):
            x = np.array([r[column] for r in rows if r[5] == kind and np.isfinite(r[column])])
            if len(x):
                print(kind, len(x), what, "percentiles 10/25/50/75/90:", np.round(np.percentile(x, [10, 25, 50, 75, 90]), 2))


LAST = {}

if __name__ == "__main__":
    import geomdet.pipeline as pipeline

    real_voxelize = pipeline.voxelize

    def voxelize(*args, **kwargs):
        cloud = real_voxelize(*args, **kwargs)
        LAST["pixel_voxel"] = cloud.pixel_voxel
        return cloud

    pipeline.voxelize = voxelize
    main()
