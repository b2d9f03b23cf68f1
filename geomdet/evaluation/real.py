"""`geomdet eval-real`: detection + recognition on real frames scored against box labels.

Labels are the gt.json format of real-dev's README: ``{"SET": {"FRAME": [{"class": CLASS or "unknown",
"box": [u0, v0, u1, v1], "ycb": ...}]}}``, boxes in colour pixels with continuous edges. Two optional keys are
read too: ``"ignore": true`` (an object no tabletop detector should report, e.g. one held in the gripper: a
prediction on it is neither a hit nor a false positive) and ``"note"``.

Each frame's predictions are matched to its labelled boxes by the Hungarian method on box IoU, a pair counting
only at IoU >= 0.5. An object is *found* when matched; a known-class object is *named right* when matched and
given its class; an object of no class is *flagged* when matched and labelled unknown (a missed object counts as
wrong for both). A prediction matching no labelled box is a false positive.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

UNKNOWN = "unknown"
MISSED = "(missed)"
MIN_IOU = 0.5
LABELS_DIR = Path(__file__).resolve().parent.parent / "data" / "real-labels"


class LabelError(ValueError):
    """A labels file is unreadable or not in the gt.json format."""


@dataclass(frozen=True)
class Label:
    """One labelled object: class (or "unknown"), tight box [u0, v0, u1, v1] in colour pixels."""

    cls: str
    box: tuple[float, float, float, float]
    ycb: str | None = None
    ignore: bool = False


def shipped_labels() -> Path:
    """The project's labels of the real-dev frames that came without (geomdet/data/real-labels/real-dev.json)."""
    return LABELS_DIR / "real-dev.json"


def load_labels(paths) -> dict[str, dict[str, list[Label]]]:
    """Read and merge gt.json files: {set: {frame: [Label]}}. A frame labelled in two files is an error."""
    out: dict[str, dict[str, list[Label]]] = {}
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise LabelError(f"cannot read labels {path}: {e}") from None
        if not isinstance(data, dict):
            raise LabelError(f"{path}: expected {{SET: {{FRAME: [objects]}}}}, got {type(data).__name__}")
        for set_name, frames in data.items():
            if not isinstance(frames, dict):
                raise LabelError(f"{path}: set {set_name!r} must map frame names to object lists")
            dst = out.setdefault(set_name, {})
            for frame, rows in frames.items():
                if frame in dst:
                    raise LabelError(f"{path}: frame {set_name}/{frame} is labelled in two files")
                dst[frame] = [_label(path, set_name, frame, r) for r in rows]
    return out


def _label(path, set_name, frame, row) -> Label:
    where = f"{path}: {set_name}/{frame}"
    if not isinstance(row, dict) or "class" not in row or "box" not in row:
        raise LabelError(f"{where}: every object needs 'class' and 'box', got {row!r}")
    box = row["box"]
    if (not isinstance(box, (list, tuple)) or len(box) != 4 or not all(isinstance(x, (int, float)) for x in box)
            or box[2] <= box[0] or box[3] <= box[1]):
        raise LabelError(f"{where}: box must be [u0, v0, u1, v1] with u1 > u0 and v1 > v0, got {box!r}")
    return Label(str(row["class"]), tuple(float(x) for x in box), row.get("ycb"), bool(row.get("ignore", False)))


def box_iou(a, b) -> np.ndarray:
    """(N, M) intersection over union of [u0, v0, u1, v1] boxes (continuous edges, pixels)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def match(gt_boxes, pred_boxes, min_iou: float = MIN_IOU) -> list[tuple[int, int, float]]:
    """Hungarian matching maximising total IoU; pairs below min_iou are dropped. [(gt index, pred index, iou)]."""
    from scipy.optimize import linear_sum_assignment

    iou = box_iou(gt_boxes, pred_boxes)
    if iou.size == 0:
        return []
    rows, cols = linear_sum_assignment(-np.where(iou >= min_iou, iou, 0.0))
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if iou[r, c] >= min_iou]


@dataclass
class Prediction:
    """One detected object as scored: tight box (colour pixels), label, score, table-frame extent (metres)."""

    box: list
    label: str
    score: float = 0.0
    extent: list | None = None


@dataclass
class FrameScore:
    """Outcome of one frame: per labelled object (class, predicted label or MISSED, IoU) and false positives."""

    name: str
    objects: list = field(default_factory=list)
    false_positives: list = field(default_factory=list)


def score_frame(name: str, labels: list[Label], preds: list[Prediction], min_iou: float = MIN_IOU) -> FrameScore:
    """Match one frame's predictions to its labels (ignored labels absorb predictions and count for nothing)."""
    pairs = {g: (p, iou) for g, p, iou in match([l.box for l in labels], [p.box for p in preds], min_iou)}
    used = {p for p, _ in pairs.values()}
    fs = FrameScore(name)
    for g, lab in enumerate(labels):
        if lab.ignore:
            continue
        if g in pairs:
            p, iou = pairs[g]
            fs.objects.append({"class": lab.cls, "ycb": lab.ycb, "box": list(lab.box), "predicted": preds[p].label,
                               "score": round(float(preds[p].score), 4), "iou": round(iou, 3),
                               "pred_box": [int(x) for x in preds[p].box],
                               "extent": None if preds[p].extent is None else [round(float(x), 4)
                                                                               for x in preds[p].extent]})
        else:
            fs.objects.append({"class": lab.cls, "ycb": lab.ycb, "box": list(lab.box), "predicted": MISSED,
                               "score": 0.0, "iou": 0.0, "pred_box": None, "extent": None})
    for p, pred in enumerate(preds):
        if p not in used:
            fs.false_positives.append({"box": [int(x) for x in pred.box], "label": pred.label,
                                       "score": round(float(pred.score), 4)})
    return fs


def summarise(frames: list[FrameScore]) -> dict:
    """Totals over frames: recall, known named right, unknown flagged, false positives, confusion table."""
    objs = [o for f in frames for o in f.objects]
    known = [o for o in objs if o["class"] != UNKNOWN]
    unknown = [o for o in objs if o["class"] == UNKNOWN]
    found = [o for o in objs if o["predicted"] != MISSED]
    fps = [fp for f in frames for fp in f.false_positives]
    confusion: dict[str, dict[str, int]] = {}
    for o in objs:
        row = confusion.setdefault(o["class"], {})
        row[o["predicted"]] = row.get(o["predicted"], 0) + 1

    def share(n, d):
        return round(n / d, 4) if d else None

    right = sum(o["predicted"] == o["class"] for o in known)
    flagged = sum(o["predicted"] == UNKNOWN for o in unknown)
    return {"frames": len(frames), "objects": len(objs), "found": len(found), "recall": share(len(found), len(objs)),
            "known": len(known), "known_right": right, "known_right_rate": share(right, len(known)),
            "known_found": sum(o["predicted"] != MISSED for o in known),
            "known_rejected": sum(o["predicted"] == UNKNOWN for o in known),
            "unknown": len(unknown), "unknown_flagged": flagged, "unknown_flagged_rate": share(flagged, len(unknown)),
            "unknown_found": sum(o["predicted"] != MISSED for o in unknown),
            "false_positives": len(fps), "false_positives_per_frame": share(len(fps), len(frames)),
            "false_positives_named": sum(fp["label"] != UNKNOWN for fp in fps),
            "false_positives_by_frame": {f.name: len(f.false_positives) for f in frames},
            "confusion": confusion}


def draw_panels(color: np.ndarray, labels: list[Label], fs: FrameScore, preds: list[Prediction],
                title: str) -> np.ndarray:
    """Two panels side by side (RGB): the labels (left) and the predictions (right), green = named right,
    orange = found but misnamed, red = missed (left) or false positive (right), grey = ignored label."""
    import cv2

    green, orange, red, grey, white = (40, 200, 40), (255, 150, 0), (230, 30, 30), (150, 150, 150), (255, 255, 255)
    left, right = color.copy(), color.copy()
    scale = max(0.4, color.shape[1] / 1600)
    outcome = iter(fs.objects)
    fp_boxes = {tuple(fp["box"]) for fp in fs.false_positives}

    def put(img, text, u, v, c):
        org = (int(u), int(max(v - 4, 12)))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, c, 1, cv2.LINE_AA)

    for lab in labels:
        u0, v0, u1, v1 = (int(round(x)) for x in lab.box)
        if lab.ignore:
            cv2.rectangle(left, (u0, v0), (u1 - 1, v1 - 1), grey, 1)
            put(left, f"{lab.cls} (ignored)", u0, v0, grey)
            continue
        o = next(outcome)
        c = green if o["predicted"] == o["class"] else red if o["predicted"] == MISSED else orange
        cv2.rectangle(left, (u0, v0), (u1 - 1, v1 - 1), c, 2)
        put(left, o["class"], u0, v0, c)
    for pred in preds:
        u0, v0, u1, v1 = (int(x) for x in pred.box)
        hit = next((o for o in fs.objects if o["pred_box"] == [u0, v0, u1, v1]), None)
        if tuple(pred.box) in fp_boxes or hit is None:
            c = red if tuple(pred.box) in fp_boxes else grey
        else:
            c = green if hit["predicted"] == hit["class"] else orange
        cv2.rectangle(right, (u0, v0), (u1 - 1, v1 - 1), c, 2)
        put(right, f"{pred.label} {pred.score:.2f}", u0, v0, c)
    put(left, f"labels: {title}", 8, 24, white)
    put(right, "predictions (green right, orange misnamed, red missed / false positive)", 8, 24, white)
    return np.hstack([left, np.full((color.shape[0], 6, 3), 255, np.uint8), right])


def _model_name(model: str) -> str:
    return Path(model).name if Path(model).exists() else model


def evaluate(frame_dirs, labels: dict, set_names, models, config=None, device: str = "cpu",
             min_iou: float = MIN_IOU, overlays: Path | None = None, progress: bool = True) -> dict:
    """Run the proposals once per frame and each classifier on their crops; score against the labels.
    Returns {"models": {name: {"total": summary, "sets": {set: summary}, "frames": [...]}}, "unlabelled": [...]}."""
    import cv2
    from tqdm import tqdm

    from ..camera import CameraModel
    from ..frame import find_frames, load_png_pair
    from ..proposals.objects import grow_boxes
    from ..pipeline import Pipeline
    from ..recognition import Classifier

    classifiers = {_model_name(m): Classifier.load(m) for m in models}
    pipe = Pipeline(config, device=device)
    pipe.warmup()
    scores = {name: {} for name in classifiers}
    unlabelled = []
    for fdir, set_name in zip(frame_dirs, set_names):
        fdir = Path(fdir)
        if set_name not in labels:
            raise LabelError(f"no set {set_name!r} in the labels (sets: {', '.join(sorted(labels)) or 'none'}); "
                             "name it with --set")
        camera = CameraModel.load(fdir / "camera.json")
        frames = find_frames(fdir)
        todo = [f for f in frames if f[0] in labels[set_name]]
        unlabelled += [f"{set_name}/{f[0]}" for f in frames if f[0] not in labels[set_name]]
        missing = sorted(set(labels[set_name]) - {f[0] for f in frames})
        if missing:
            raise LabelError(f"labelled frames of {set_name!r} not found in {fdir}: {', '.join(missing)}")
        for name, color_path, depth_path in tqdm(todo, desc=f"eval-real {set_name}", unit="frame", file=sys.stderr,
                                                 disable=not progress):
            frame = load_png_pair(color_path, depth_path, camera)
            det = pipe.detect(frame)
            boxes = np.array([o.box for o in det.objects], np.int64).reshape(-1, 4)
            for model, clf in classifiers.items():
                crops = grow_boxes(boxes, clf.border, camera.color.width, camera.color.height).tolist()
                named = clf.classify(frame.color, crops, extents=[o.extent for o in det.objects]) if crops else []
                preds = [Prediction(o.box, label, score, o.extent) for o, (label, score, _) in zip(det.objects, named)]
                fs = score_frame(f"{set_name}/{name}", labels[set_name][name], preds, min_iou)
                scores[model].setdefault(set_name, []).append(fs)
                if overlays is not None:
                    overlays.mkdir(parents=True, exist_ok=True)
                    img = draw_panels(frame.color, labels[set_name][name], fs, preds, f"{set_name}/{name}")
                    path = overlays / f"{set_name}-{name}-{model}.png"
                    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                        raise OSError(f"cannot write {path}")
    out = {"models": {}, "unlabelled": unlabelled}
    for model, sets in scores.items():
        every = [f for fs in sets.values() for f in fs]
        out["models"][model] = {"total": summarise(every), "sets": {s: summarise(fs) for s, fs in sets.items()},
                                "frames": [{"frame": f.name, "objects": f.objects,
                                            "false_positives": f.false_positives} for f in every]}
    return out


def format_report(result: dict) -> str:
    """Plain-text tables: per model and set, then each model's confusion table."""
    lines = []
    head = (f"{'model':<10} {'set':<12} {'frames':>6} {'recall':>12} {'known right':>13} {'unknown flagged':>16} "
            f"{'false pos.':>11}")
    lines.append(head)
    for model, res in result["models"].items():
        for set_name, s in list(res["sets"].items()) + [("all", res["total"])]:
            lines.append(f"{model:<10} {set_name:<12} {s['frames']:>6} {s['found']:>4}/{s['objects']:<3} "
                         f"{_pct(s['recall'])} {s['known_right']:>4}/{s['known']:<3}{_pct(s['known_right_rate'])} "
                         f"{s['unknown_flagged']:>5}/{s['unknown']:<3}{_pct(s['unknown_flagged_rate'])} "
                         f"{s['false_positives']:>4} ({s['false_positives_named']} named)")
    for model, res in result["models"].items():
        conf = res["total"]["confusion"]
        cols = sorted({c for row in conf.values() for c in row}, key=lambda c: (c == MISSED, c == UNKNOWN, c))
        lines.append("")
        lines.append(f"confusion ({model}): rows = labelled class, columns = predicted")
        lines.append(f"{'':<14}" + "".join(f"{c[:9]:>10}" for c in cols))
        for cls in sorted(conf, key=lambda c: (c == UNKNOWN, c)):
            lines.append(f"{cls:<14}" + "".join(f"{conf[cls].get(c, 0) or '.':>10}" for c in cols))
    if result["unlabelled"]:
        lines.append("")
        lines.append(f"not scored (no labels): {', '.join(result['unlabelled'])}")
    return "\n".join(lines)


def _pct(x) -> str:
    return "      -" if x is None else f"{100 * x:6.1f}%"
