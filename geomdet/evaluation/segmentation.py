"""Segmentation and localization (`geomdet eval-seg`) against per-pixel ground truth (mOSD label images).

Metrics per frame, averaged per category and overall:
- Overlap precision / recall / F-measure of UOIS-Net (Xie et al., T-RO 2021): predicted masks are matched to
  ground-truth masks by the Hungarian method on pairwise F-measure; P = sum of matched overlaps / predicted
  pixels, R = matched overlaps / ground-truth pixels; and the share of objects matched with F >= 0.75.
- Object level: a ground-truth object is found when some detection has most of its pixels on it; detections
  mostly on the table or background are false positives; several detections on one object are duplicates;
  centroid error against gt_objects.csv.
Only pixels with a valid label (label != 0) count. Object id = label // 10 (mOSD: 1..9 table, 20+ objects).
Frames rendered by `geomdet synth` (NAME-mask.png, NAME-gt.json) are read as well.
"""
from __future__ import annotations

import csv
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MOSD_CATEGORIES = (("boxes", 0, 16), ("stacked", 17, 24), ("occluded", 25, 32), ("cylindric", 33, 44))


def overlap_prf(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """UOIS overlap metrics of instance images pred and gt (0 = none) over the valid pixels."""
    from scipy.optimize import linear_sum_assignment

    p, g = pred[valid].astype(np.int64), gt[valid].astype(np.int64)
    pids, gids = np.unique(p[p > 0]), np.unique(g[g > 0])
    if len(gids) == 0:
        return {"P": 1.0 if len(pids) == 0 else 0.0, "R": 1.0, "F": 1.0 if len(pids) == 0 else 0.0,
                "F75": 1.0, "n_gt": 0}
    if len(pids) == 0:
        return {"P": 0.0, "R": 0.0, "F": 0.0, "F75": 0.0, "n_gt": len(gids)}
    pi = np.searchsorted(pids, p)
    gi = np.searchsorted(gids, g)
    both = (p > 0) & (g > 0)
    inter = np.zeros((len(pids), len(gids)))
    np.add.at(inter, (pi[both], gi[both]), 1)
    psize = np.bincount(pi[p > 0], minlength=len(pids)).astype(float)
    gsize = np.bincount(gi[g > 0], minlength=len(gids)).astype(float)
    prec = inter / psize[:, None]
    rec = inter / gsize[None, :]
    f = np.where(inter > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0.0)
    rows, cols = linear_sum_assignment(-f)
    matched = inter[rows, cols].sum()
    P, R = matched / psize.sum(), matched / gsize.sum()
    F = 2 * P * R / (P + R) if P + R > 0 else 0.0
    per_object = np.zeros(len(gids))
    per_object[cols] = f[rows, cols]
    return {"P": float(P), "R": float(R), "F": float(F), "F75": float((per_object >= 0.75).mean()),
            "n_gt": len(gids)}


@dataclass
class ObjectScore:
    """Object-level localization counts of one frame."""

    n_gt: int = 0
    found: int = 0
    false_positives: int = 0
    duplicates: int = 0
    centroid_errors_m: list = field(default_factory=list)


def object_scores(det, gt_ids: np.ndarray, gt_centroids: dict) -> ObjectScore:
    """Match detections to ground-truth objects by majority pixel vote on the depth grid."""
    s = ObjectScore(n_gt=len(gt_centroids))
    hits: dict[int, list[int]] = {}
    for k in range(len(det.objects)):
        vals, counts = np.unique(gt_ids[det.labels == k + 1], return_counts=True)
        best = int(vals[np.argmax(counts)]) if len(vals) else 0
        if best in gt_centroids:
            hits.setdefault(best, []).append(k)
        else:
            s.false_positives += 1
    for oid, ks in hits.items():
        s.found += 1
        s.duplicates += len(ks) - 1
        s.centroid_errors_m.append(float(np.linalg.norm(np.asarray(det.objects[ks[0]].position) - gt_centroids[oid])))
    return s


def read_gt_centroids(path: Path | None) -> dict[str, dict[int, np.ndarray]]:
    """gt_objects.csv -> {frame name: {object id: centroid (metres)}}."""
    out: dict[str, dict[int, np.ndarray]] = {}
    if path is None or not path.exists():
        return out
    for r in csv.DictReader(open(path)):
        name = Path(r["file"]).stem
        out.setdefault(name, {})[int(r["object_id"])] = np.array([float(r["cx"]), float(r["cy"]), float(r["cz"])])
    return out


def has_gt_json(folder: Path, name: str) -> bool:
    return (folder / f"{name}-gt.json").exists()


def read_ground_truth(folder: Path, name: str, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Object ids per depth pixel, the valid pixels, and object centroids (metres) when the files give them.

    mOSD: NAME-label.png (0 invalid, 1..9 table, object id = label // 10 for labels >= 20).
    geomdet synth: NAME-mask.png (0 none, k = object k) with NAME-gt.json (centroid_visible); valid = depth > 0.
    """
    import cv2

    label_path, mask_path = folder / f"{name}-label.png", folder / f"{name}-mask.png"
    label = cv2.imread(str(label_path), cv2.IMREAD_ANYDEPTH) if label_path.exists() else None
    if label is not None:
        return (label // 10).astype(np.int64), label > 0, {}
    mask = cv2.imread(str(mask_path), cv2.IMREAD_ANYDEPTH) if mask_path.exists() else None
    if mask is None:
        raise FileNotFoundError(f"no ground truth for {name}: neither {name}-label.png nor {name}-mask.png in {folder}")
    ids = np.where(mask > 0, mask.astype(np.int64) + 1, 0)  # ids >= 2 are objects, as in mOSD
    gtc = {}
    if has_gt_json(folder, name):
        for o in json.loads((folder / f"{name}-gt.json").read_text())["objects"]:
            gtc[int(o["id"]) + 1] = np.asarray(o["centroid_visible"], dtype=float)
    return ids, depth > 0, gtc


def category(name: str) -> str:
    m = re.search(r"(\d+)$", name)
    if name.startswith("learn") and m:
        i = int(m.group(1))
        for cat, lo, hi in MOSD_CATEGORIES:
            if lo <= i <= hi:
                return cat
    return "all"


def evaluate(pipe, frames_dir: Path, gt_dir: Path, camera, gt_csv: Path | None, progress: bool = True) -> dict:
    """Run the pipeline over a folder and score it; returns per-frame and aggregated metrics."""
    from tqdm import tqdm

    from ..frame import find_frames, load_png_pair

    centroids = read_gt_centroids(gt_csv)
    rows = []
    for name, color, depth in tqdm(find_frames(frames_dir), desc="eval-seg", unit="frame", file=sys.stderr,
                                   disable=not progress):
        frame = load_png_pair(color, depth, camera)
        det = pipe.detect(frame)
        ids, valid, gtc = read_ground_truth(gt_dir, name, frame.depth)
        gtc = gtc or centroids.get(name) or {int(i): np.zeros(3) for i in np.unique(ids[ids >= 2])}
        m = overlap_prf(det.labels, np.where(np.isin(ids, list(gtc)), ids, 0), valid)
        o = object_scores(det, ids, gtc)
        rows.append({"frame": name, "category": category(name), **m, "n_detected": len(det.objects),
                     "found": o.found, "false_positives": o.false_positives, "duplicates": o.duplicates,
                     "centroid_errors_m": o.centroid_errors_m if (name in centroids or has_gt_json(gt_dir, name))
                     else [],
                     "ms": det.timing_ms["total"]})
    return {"frames": rows, "summary": summarize(rows)}


def summarize(rows: list[dict]) -> dict:
    groups = {"overall": rows}
    for r in rows:
        if r["category"] != "all":
            groups.setdefault(r["category"], []).append(r)
    out = {}
    for g, rs in groups.items():
        errs = [e for r in rs for e in r["centroid_errors_m"]]
        n_gt = sum(r["n_gt"] for r in rs)
        out[g] = {"frames": len(rs), "P": float(np.mean([r["P"] for r in rs])),
                  "R": float(np.mean([r["R"] for r in rs])), "F": float(np.mean([r["F"] for r in rs])),
                  "F75": float(sum(r["F75"] * r["n_gt"] for r in rs) / max(n_gt, 1)), "objects": n_gt,
                  "found": sum(r["found"] for r in rs), "false_positives": sum(r["false_positives"] for r in rs),
                  "duplicates": sum(r["duplicates"] for r in rs),
                  "centroid_median_cm": float(np.median(errs) * 100) if errs else None,
                  "centroid_max_cm": float(np.max(errs) * 100) if errs else None,
                  "median_ms": float(np.median([r["ms"] for r in rs]))}
    return out
