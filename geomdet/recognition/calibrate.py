"""`geomdet calibrate`: calibrate a model's open-set rule on real labelled frames.

The size gate learnt from renders holds exact, upright extents; real depth measures objects partly, smeared and
lying on any face (docs/recognition.md, "Real crops"). This command runs the proposals on real frames with box
labels (the gt.json format of ``geomdet eval-real``), takes the matched objects of a known class whose YCB mesh
is at hand, and writes into the model's labels.json:

- ``open_set.dims``: each class's physical dimensions, from its meshes (``sizes.mesh_dims``);
- ``open_set.size_tolerance``: (shrink, grow): ``--shrink`` (by default 0.2 of the longest side, half of the
  others: partial views) and the growth
  that lets ``--accept`` of those real views fit their class (``sizes.calibrate``), of the views whose proposal is the object alone (box IoU >= ``--min-iou``);
- with ``--cosine-accept Q``, ``open_set.min_cosine``: the level that Q of the real known-class crops reach
  against their own class's prototype (never raised above the current one).

It prints the false-reject rate of the new rule on every matched known-class view (size gate alone, and the
whole rule), how many of them it names right and how many matched objects of no class it flags. With
``--leave-one-out`` it also fits the tolerance on every set but one and scores the held-out set
(``leave_one_out``): the honest estimate, since the in-sample numbers are measured on the views they were fitted on.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

DEFAULT_YCB = Path(__file__).resolve().parents[3] / "shared" / "data" / "ycb"
SHRINK = (0.2, 0.5, 0.5)  # per sorted side: the longest side of a partial view is cut little, the others to half


def class_meshes(ycb: Path) -> dict[str, list[str]]:
    """class -> its mesh folders, from the table in ``ycb/CLASSES.md``."""
    text = (ycb / "CLASSES.md").read_text()
    out = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and re.fullmatch(r"[a-z_]+", cells[0]) and cells[0] != "class":
            out[cells[0]] = [m.strip() for m in cells[1].split(",") if m.strip()]
    if not out:
        raise ValueError(f"{ycb / 'CLASSES.md'} holds no class table")
    return out


def ycb_number(name) -> str | None:
    """'006_mustard_bottle' or '065-a_cups' -> '006' / '065'; None for no YCB object."""
    m = re.match(r"(\d{3})", str(name or ""))
    return m.group(1) if m else None


def real_views(frames, labels, set_names, model: str, config=None) -> list[dict]:
    """Matched real objects with their crops' scores: class, ycb, extent (metres), probs and cosine rows."""
    from ..camera import CameraModel
    from ..evaluation.real import Prediction, score_frame
    from ..frame import find_frames, load_png_pair
    from ..proposals.objects import grow_boxes
    from ..pipeline import Pipeline
    from .classifier import Classifier
    from .preprocess import batch

    clf = Classifier.load(model)
    pipe = Pipeline(config)
    views = []
    for fdir, set_name in zip(frames, set_names):
        camera = CameraModel.load(Path(fdir) / "camera.json")
        for name, color, depth in find_frames(fdir):
            if name not in labels.get(set_name, {}):
                continue
            frame = load_png_pair(color, depth, camera)
            det = pipe.detect(frame)
            preds = [Prediction(o.box, "object", 0.0, o.extent) for o in det.objects]
            fs = score_frame(name, labels[set_name][name], preds)
            boxes = np.array([o["pred_box"] for o in fs.objects if o["pred_box"] is not None]).reshape(-1, 4)
            if not len(boxes):
                continue
            crops = grow_boxes(boxes, clf.border, camera.color.width, camera.color.height)
            images, _ = batch(frame.color, crops.tolist(), clf.input_size)
            res = clf.scores(images)
            k = 0
            for o in fs.objects:
                if o["pred_box"] is None:
                    continue
                views.append({"frame": f"{set_name}/{name}", "class": o["class"], "ycb": o["ycb"],
                              "extent": o["extent"], "iou": o["iou"], "probs": res["probs"][k],
                              "cosine": res["cosine"][k] if "cosine" in res else None})
                k += 1
    return views


def fitting_views(views, class_of_number: dict, min_iou: float) -> list[dict]:
    """The real views the size gate is fitted on: objects whose mesh is their class's and whose proposal is the
    object alone (box IoU >= min_iou)."""
    return [v for v in views if class_of_number.get(ycb_number(v["ycb"])) == v["class"] and v["iou"] >= min_iou]


def fit_tolerance(views, dims_by_number: dict, class_of_number: dict, accept: float, shrink, min_iou: float):
    """(shrink, grow) of the size gate from the `fitting_views` of known-class views; shrink None: fitted too.
    Raises ValueError without such views."""
    from .sizes import calibrate

    fit = fitting_views(views, class_of_number, min_iou)
    if not fit:
        raise ValueError("no matched known-class object with a mesh in these frames")
    return calibrate([v["extent"] for v in fit], [dims_by_number[ycb_number(v["ycb"])] for v in fit], accept,
                     shrink)


def score_rule(views, classes, rule, dims: dict) -> dict:
    """The open-set rule on matched real views: size-gate and whole-rule false rejects of the known-class views,
    how many of them it names right, how many matched objects of no class it flags unknown."""
    from .classifier import decide
    from .sizes import fits

    every = [v for v in views if v["class"] in classes]
    tol = rule.size_tolerance

    def said(v):
        return decide(list(classes), rule, v["probs"][None], None if v["cosine"] is None else v["cosine"][None],
                      [v["extent"]])[0]

    size_ok = [any(fits(v["extent"], d, *tol) for d in dims[v["class"]]) for v in every if v["class"] in dims]
    named = [said(v) for v in every]
    nonclass = [v for v in views if v["class"] == "unknown"]
    return {"known_views": len(every),
            "size_false_reject": round(1 - float(np.mean(size_ok)), 4) if size_ok else None,
            "rule_false_reject": round(float(np.mean([not k for _, _, k in named])), 4) if named else None,
            "named_right": int(sum(lab == v["class"] for (lab, _, _), v in zip(named, every))),
            "nonclass_views": len(nonclass), "nonclass_flagged": int(sum(not said(v)[2] for v in nonclass))}


def leave_one_out(views, labels: dict, classes, rule, dims: dict, dims_by_number: dict, class_of_number: dict,
                  accept: float, shrink, min_iou: float) -> dict:
    """Per set: the size tolerance fitted on the other sets' views, scored on this set's (``score_rule``), plus
    end to end over its labelled objects (a missed object counts as wrong): {set: report}, and "all": the sums."""
    from dataclasses import replace

    out, total = {}, {}
    for held in sorted({v["frame"].split("/")[0] for v in views} | set(labels)):
        train = [v for v in views if v["frame"].split("/")[0] != held]
        test = [v for v in views if v["frame"].split("/")[0] == held]
        objs = [o for rows in labels.get(held, {}).values() for o in rows if not o.ignore]
        rep = {"known_objects": sum(o.cls in classes for o in objs),
               "nonclass_objects": sum(o.cls == "unknown" for o in objs)}
        try:
            tol = fit_tolerance(train, dims_by_number, class_of_number, accept, shrink, min_iou)
        except ValueError as e:
            rep["error"] = str(e)
            out[held] = rep
            continue
        rep.update({"grow": round(tol[1], 4), **score_rule(test, classes, replace(rule, size_tolerance=tol), dims)})
        out[held] = rep
        for k in ("known_objects", "nonclass_objects", "known_views", "named_right", "nonclass_views",
                  "nonclass_flagged"):
            total[k] = total.get(k, 0) + rep[k]
    out["all"] = total
    return out
