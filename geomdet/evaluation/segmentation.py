"""Segmentation and localization (`geomdet eval-seg`) against per-pixel ground truth.

Metrics per frame (segmentation_metrics), averaged over the frames of each category and overall,
as UOIS (Xie et al., T-RO 2021; `multilabel_metrics`) reports them, so the numbers compare with published ones:
- Overlap P / R / F: proposals matched one to one to objects by the Hungarian method on the pairwise F-measure.
- Boundary P / R / F: the matched pairs' one-pixel boundaries within 0.003 of the image diagonal of each other.
- F75: the share of objects (all objects of the group) whose match has F > 0.75.
- split / merging / once: objects cut into several proposals, proposals holding most of several objects, and
  objects found as exactly one proposal (definitions in segmentation_metrics).
- Object level: a ground-truth object is found when some detection has most of its pixels on it; detections
  mostly on the table or background are false positives; several detections on one object are duplicates;
  centroid error against gt_objects.csv or NAME-gt.json.
Ground truth: mOSD NAME-label.png (0 no depth, 1..9 table, object id = label // 10 from 20 on), geomdet synth
NAME-mask.png + NAME-gt.json, and M2T2-style NAME-instances.png (0 background, 2 table, 3 robot, 101+ objects).
Every pixel of the image counts, as in UOIS.
"""
from __future__ import annotations

import csv
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

MOSD_CATEGORIES = (("boxes", 0, 16), ("stacked", 17, 24), ("occluded", 25, 32), ("cylindric", 33, 44))
BOUNDARY_TOLERANCE = 0.003
"""boundary match distance as a fraction of the image diagonal (UOIS, DAVIS)."""
FIRST_INSTANCE = 101
"""NAME-instances.png: ids from this on are objects (M2T2's real-world frames)."""


def boundary_map(mask: np.ndarray) -> np.ndarray:
    """One-pixel boundary of a binary mask (Martin et al.'s seg2bmap, as DAVIS and UOIS use it): a pixel lies on
    the boundary when it differs from its right, lower or lower-right neighbour; in the last row only the right
    one counts, in the last column only the lower one, and the bottom-right pixel never."""
    m = np.asarray(mask, dtype=bool)
    right, down, diag = np.zeros_like(m), np.zeros_like(m), np.zeros_like(m)
    right[:, :-1], down[:-1, :], diag[:-1, :-1] = m[:, 1:], m[1:, :], m[1:, 1:]
    b = (m ^ right) | (m ^ down) | (m ^ diag)
    b[-1, :] = m[-1, :] ^ right[-1, :]
    b[:, -1] = m[:, -1] ^ down[:, -1]
    b[-1, -1] = False
    return b


def boundary_tolerance_px(shape: tuple[int, int], fraction: float = BOUNDARY_TOLERANCE) -> int:
    """Boundary match distance (pixels): `fraction` of the image diagonal, rounded up (3 px at 640x480)."""
    return int(np.ceil(fraction * np.hypot(*shape)))


def _disk(radius: int) -> np.ndarray:
    y, x = np.ogrid[-radius:radius + 1, -radius:radius + 1]
    return (x * x + y * y <= radius * radius).astype(np.uint8)


def _window(masks: list[np.ndarray], shape: tuple[int, int], pad: int) -> tuple[slice, slice]:
    """The box (clamped to the image) holding every mask, grown by pad pixels: boundary maps and dilations
    computed inside it equal those of the whole image."""
    rows = np.flatnonzero(np.logical_or.reduce([m.any(axis=1) for m in masks]))
    cols = np.flatnonzero(np.logical_or.reduce([m.any(axis=0) for m in masks]))
    return (slice(max(rows[0] - pad, 0), min(rows[-1] + pad + 1, shape[0])),
            slice(max(cols[0] - pad, 0), min(cols[-1] + pad + 1, shape[1])))


def boundary_matches(pred_mask: np.ndarray, gt_mask: np.ndarray, radius: int) -> tuple[int, int]:
    """Boundary pixels of pred_mask within `radius` pixels of gt_mask's boundary, and of gt_mask's within radius
    of pred_mask's (the true positives of boundary precision and recall)."""
    win = _window([pred_mask, gt_mask], pred_mask.shape, radius + 2)
    bp, bg = boundary_map(pred_mask[win]), boundary_map(gt_mask[win])
    disk = _disk(radius)
    near_g = cv2.dilate(bg.astype(np.uint8), disk) > 0
    near_p = cv2.dilate(bp.astype(np.uint8), disk) > 0
    return int(np.count_nonzero(bp & near_g)), int(np.count_nonzero(bg & near_p))


def segmentation_metrics(pred: np.ndarray, gt: np.ndarray, threshold: float = 0.75,
                         boundary_tolerance: float = BOUNDARY_TOLERANCE) -> dict:
    """Overlap and boundary precision / recall / F-measure of instance images `pred` and `gt` (same shape;
    0 = no object, any other value one object), as UOIS's multilabel_metrics defines them (Xie et al., after
    Dave et al. 2019), plus split and merge counts.

    The F-measure of every (object, proposal) pair's masks is computed and the pairs are matched one to one by
    the Hungarian method, maximising the summed F. Overlap P = matched overlap pixels / all proposal pixels,
    R = matched overlap pixels / all object pixels. Boundary P = boundary pixels of the matched proposals within
    the tolerance (`boundary_tolerance` of the image diagonal) of their object's boundary / all proposal boundary
    pixels, R likewise from the objects' side. F75: objects whose match has F > threshold (UOIS's count),
    as a share of the objects. A proposal is a piece of the object holding more than half of its pixels; an
    object is split when it has two or more pieces; a proposal merges objects when it holds more than half of
    each of two or more; an object is found once when it has exactly one piece, holding more than half of it,
    and that piece merges no other object."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction is {pred.shape[1]}x{pred.shape[0]} but ground truth {gt.shape[1]}x{gt.shape[0]}")
    pids, pi = np.unique(pred, return_inverse=True)
    gids, gi = np.unique(gt, return_inverse=True)
    pi, gi = pi.reshape(pred.shape), gi.reshape(gt.shape)
    counts = {"n_gt": int(np.count_nonzero(gids)), "n_pred": int(np.count_nonzero(pids)), "F75_count": 0,
              "split": 0, "merging": 0, "once": 0}
    if counts["n_gt"] == 0 or counts["n_pred"] == 0:  # UOIS's edge cases
        nothing = counts["n_gt"] == 0 and counts["n_pred"] == 0
        p, r = (1.0, 0.0) if counts["n_pred"] == 0 else (0.0, 1.0)
        p, r = (1.0, 1.0) if nothing else (p, r)
        f = 1.0 if nothing else 0.0
        return {"P": p, "R": r, "F": f, "BP": p, "BR": r, "BF": f, "F75": 1.0 if nothing else 0.0, **counts}
    inter = np.bincount((pi * len(gids) + gi).ravel(), minlength=len(pids) * len(gids)).reshape(len(pids), len(gids))
    inter = inter[pids != 0][:, gids != 0].astype(np.float64)
    pmask, gmask = pids != 0, gids != 0
    psize = np.bincount(pi.ravel(), minlength=len(pids))[pmask].astype(np.float64)
    gsize = np.bincount(gi.ravel(), minlength=len(gids))[gmask].astype(np.float64)
    prec, rec = inter / psize[:, None], inter / gsize[None, :]
    f = np.where(inter > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-300), 0.0)
    rows, cols = linear_sum_assignment(f, maximize=True)
    P, R = inter[rows, cols].sum() / psize.sum(), inter[rows, cols].sum() / gsize.sum()
    radius = boundary_tolerance_px(gt.shape, boundary_tolerance)
    pvals, gvals = pids[pmask], gids[gmask]
    bp_den = sum(int(np.count_nonzero(boundary_map(pred == v))) for v in pvals)
    br_den = sum(int(np.count_nonzero(boundary_map(gt == v))) for v in gvals)
    bp_tp = br_tp = 0
    for r, c in zip(rows.tolist(), cols.tolist()):
        tp_p, tp_g = boundary_matches(pred == pvals[r], gt == gvals[c], radius)
        bp_tp, br_tp = bp_tp + tp_p, br_tp + tp_g
    BP, BR = bp_tp / bp_den, br_tp / br_den
    piece = prec > 0.5  # proposal r lies mostly on object c
    holds = rec > 0.5   # proposal r holds most of object c
    pieces = piece.sum(axis=0)
    merging = holds.sum(axis=1) >= 2
    once = (pieces == 1) & (piece & holds & ~merging[:, None]).any(axis=0)
    counts.update(F75_count=int((f[rows, cols] > threshold).sum()), split=int((pieces >= 2).sum()),
                  merging=int(merging.sum()), once=int(once.sum()))
    return {"P": float(P), "R": float(R), "F": float(2 * P * R / (P + R)) if P + R > 0 else 0.0,
            "BP": float(BP), "BR": float(BR), "BF": float(2 * BP * BR / (BP + BR)) if BP + BR > 0 else 0.0,
            "F75": counts["F75_count"] / counts["n_gt"], **counts}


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


def read_ground_truth(folder: Path, name: str) -> tuple[np.ndarray, dict]:
    """Object ids per depth pixel (0 none) and object centroids (metres) when the files give them.

    mOSD: NAME-label.png (0 invalid, 1..9 table, object id = label // 10 for labels >= 20).
    geomdet synth: NAME-mask.png (0 none, k = object k) with NAME-gt.json (centroid_visible).
    M2T2: NAME-instances.png (ids from FIRST_INSTANCE on are objects; the table, robot and background are not).
    """
    label_path, mask_path = folder / f"{name}-label.png", folder / f"{name}-mask.png"
    label = cv2.imread(str(label_path), cv2.IMREAD_ANYDEPTH) if label_path.exists() else None
    if label is not None:
        return (label // 10).astype(np.int64), {}
    instance_path = folder / f"{name}-instances.png"
    instances = cv2.imread(str(instance_path), cv2.IMREAD_ANYDEPTH) if instance_path.exists() else None
    if instances is not None:
        return np.where(instances >= FIRST_INSTANCE, instances, 0).astype(np.int64), {}
    mask = cv2.imread(str(mask_path), cv2.IMREAD_ANYDEPTH) if mask_path.exists() else None
    if mask is None:
        raise FileNotFoundError(f"no ground truth for {name}: none of {name}-label.png, {name}-mask.png, "
                                f"{name}-instances.png in {folder}")
    ids = np.where(mask > 0, mask.astype(np.int64) + 1, 0)  # ids >= 2 are objects, as in mOSD
    gtc = {}
    if has_gt_json(folder, name):
        for o in json.loads((folder / f"{name}-gt.json").read_text())["objects"]:
            gtc[int(o["id"]) + 1] = np.asarray(o["centroid_visible"], dtype=float)
    return ids, gtc


def draw_segmentation(background: np.ndarray, pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The proposals (left) beside the ground truth (right): each mask tinted in its own colour with its boundary
    drawn, on `background` (RGB on the masks' grid). RGB uint8, twice the width."""
    rng = np.random.default_rng(0)
    palette = rng.integers(60, 256, size=(4096, 3), dtype=np.uint8)
    panels = []
    for ids in (pred, gt):
        img = (0.5 * background).astype(np.uint8)
        for v in np.unique(ids[ids > 0]):
            m = ids == v
            img[m] = (0.5 * img[m] + 0.5 * palette[int(v) % len(palette)]).astype(np.uint8)
            img[boundary_map(m)] = palette[int(v) % len(palette)]
        panels.append(img)
    return np.concatenate(panels, axis=1)


def category(name: str) -> str:
    m = re.search(r"(\d+)$", name)
    if name.startswith("learn") and m:
        i = int(m.group(1))
        for cat, lo, hi in MOSD_CATEGORIES:
            if lo <= i <= hi:
                return cat
    return "all"


def evaluate(pipe, frames_dir: Path, gt_dir: Path, camera, gt_csv: Path | None, progress: bool = True,
             overlay: Path | None = None) -> dict:
    """Run the pipeline over a folder and score it; returns per-frame and aggregated metrics. `overlay`: a
    folder for the NAME-seg.png pictures (draw_segmentation)."""
    from tqdm import tqdm

    from ..frame import find_frames, load_png_pair

    centroids = read_gt_centroids(gt_csv)
    rows = []
    for name, color, depth in tqdm(find_frames(frames_dir), desc="eval-seg", unit="frame", file=sys.stderr,
                                   disable=not progress):
        frame = load_png_pair(color, depth, camera)
        det = pipe.detect(frame)
        ids, gtc = read_ground_truth(gt_dir, name)
        gtc = gtc or centroids.get(name) or {int(i): np.zeros(3) for i in np.unique(ids[ids >= 2])}
        gt_ids = np.where(np.isin(ids, list(gtc)), ids, 0)
        m = segmentation_metrics(det.labels, gt_ids)
        if overlay is not None:
            same_grid = frame.color is not None and frame.color.shape[:2] == gt_ids.shape
            grey = np.repeat((255 * np.clip(frame.depth / max(float(frame.depth.max()), 1e-6), 0, 1)).astype(
                np.uint8)[:, :, None], 3, axis=2)
            picture = draw_segmentation(frame.color if same_grid else grey, det.labels, gt_ids)
            cv2.imwrite(str(overlay / f"{name}-seg.png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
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
        out[g] = {"frames": len(rs), **{k: float(np.mean([r[k] for r in rs])) for k in ("P", "R", "F", "BP", "BR", "BF")},
                  "F75": float(sum(r["F75_count"] for r in rs) / max(n_gt, 1)), "objects": n_gt,
                  "proposals": sum(r["n_pred"] for r in rs), "split": sum(r["split"] for r in rs),
                  "merging": sum(r["merging"] for r in rs), "once": sum(r["once"] for r in rs),
                  "found": sum(r["found"] for r in rs), "false_positives": sum(r["false_positives"] for r in rs),
                  "duplicates": sum(r["duplicates"] for r in rs),
                  "centroid_median_cm": float(np.median(errs) * 100) if errs else None,
                  "centroid_max_cm": float(np.max(errs) * 100) if errs else None,
                  "median_ms": float(np.median([r["ms"] for r in rs]))}
    return out
