"""`geomdet calibrate`: calibrate a model's open-set rule on real labelled frames
(geomdet.recognition.calibrate)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..recognition.calibrate import DEFAULT_YCB, SHRINK


def add_arguments(p):
    p.add_argument("--model", required=True, help="model directory (its labels.json is rewritten, or see --out)")
    p.add_argument("--out", help="write the calibrated model here instead (model.onnx copied)")
    p.add_argument("--frames", required=True, action="append", help="real frame folder with camera.json (repeat)")
    p.add_argument("--gt", required=True, action="append", help="labels in the gt.json format (repeat)")
    p.add_argument("--set", action="append", help="set name per --frames (default: the folder's name)")
    p.add_argument("--ycb", default=str(DEFAULT_YCB), help="YCB meshes with CLASSES.md (default ../shared/data/ycb)")
    p.add_argument("--accept", type=float, default=0.9, help="share of real known-class views the size gate must "
                                                             "let through (default 0.9)")
    p.add_argument("--shrink", type=float, nargs="+", default=list(SHRINK),
                   help="largest relative shortfall of a real view's sorted sides, one value or three (largest side "
                        "first; default 0.2 0.5 0.5: a partial view sees the near half of a round object's depth, "
                        "and cuts its longest side little); one negative value: fit one value too")
    p.add_argument("--min-iou", type=float, default=0.8,
                   help="fit the size tolerance on views whose proposal box overlaps the label by this IoU (default "
                        "0.8): a proposal merged with a neighbour measures the pair, not the object")
    p.add_argument("--cosine-accept", type=float, help="also set min_cosine so this share of real known-class "
                                                       "crops reach their prototype (not raised)")
    p.add_argument("--leave-one-out", action="store_true",
                   help="also report, per set, the tolerance fitted on the other sets and scored on this one")


def run(args) -> int:
    import shutil

    from ..evaluation.real import LabelError, load_labels
    from ..recognition import modelfile
    from ..recognition.calibrate import (class_meshes, fit_tolerance, fitting_views, leave_one_out, real_views,
                                         score_rule, ycb_number)
    from ..recognition.classifier import Classifier, resolve_model_dir
    from ..recognition.enroll import ENROLLED_FILE
    from ..recognition.prototypes import PROTOTYPES_FILE
    from ..recognition.sizes import mesh_dims

    try:
        if not 0 < args.accept <= 1 or (args.cosine_accept is not None and not 0 < args.cosine_accept <= 1):
            raise ValueError("--accept and --cosine-accept must be in (0, 1]")
        if len(args.shrink) not in (1, 3):
            raise ValueError("--shrink takes one value or three")
        src = resolve_model_dir(args.model)
        info, onnx_path = modelfile.read(src)
        ycb = Path(args.ycb)
        meshes = class_meshes(ycb)
        dims = {c: [mesh_dims(ycb / m) for m in ms] for c, ms in meshes.items() if c in info.classes}
        by_number = {ycb_number(m): c for c, ms in meshes.items() for m in ms}
        number_dims = {ycb_number(m): mesh_dims(ycb / m) for ms in meshes.values() for m in ms}
        labels = load_labels(args.gt)
        set_names = args.set or [Path(f).resolve().name for f in args.frames]
        views = real_views(args.frames, labels, set_names, str(src))
    except (LabelError, modelfile.ModelDirError, ValueError, OSError) as e:
        print(f"geomdet calibrate: error: {e}", file=sys.stderr)
        return 2
    shrink_arg = None if min(args.shrink) < 0 else (tuple(args.shrink) if len(args.shrink) == 3 else args.shrink[0])
    try:
        known = [v for v in views if v["class"] in info.classes]
        shrink, grow = fit_tolerance(known, number_dims, by_number, args.accept, shrink_arg, args.min_iou)
    except ValueError as e:
        print(f"geomdet calibrate: error: {e}", file=sys.stderr)
        return 2
    rule = modelfile.OpenSetRule(info.open_set.min_prob, info.open_set.min_cosine, info.open_set.extent_margin,
                                 info.open_set.extents, info.open_set.class_cosine, dims, (shrink, grow))
    cls_index = {c: i for i, c in enumerate(info.classes)}
    if args.cosine_accept is not None and views and views[0]["cosine"] is not None:
        own = np.array([v["cosine"][cls_index[v["class"]]] for v in views if v["class"] in cls_index])
        level = float(np.quantile(own, 1.0 - args.cosine_accept))
        rule = modelfile.OpenSetRule(rule.min_prob, min(rule.min_cosine, level), rule.extent_margin, rule.extents,
                                     rule.class_cosine, dims, (shrink, grow))
    fit_views = len(fitting_views(known, by_number, args.min_iou))
    scored = score_rule(views, info.classes, rule, dims)
    report = {"fit_views": fit_views, "min_iou": args.min_iou, "shrink": shrink, "grow": round(grow, 4),
              "size_false_reject": scored["size_false_reject"], "rule_false_reject": scored["rule_false_reject"],
              "named_right": scored["named_right"], "known_views": scored["known_views"],
              "nonclass_flagged": f"{scored['nonclass_flagged']}/{scored['nonclass_views']}",
              "min_cosine": round(rule.min_cosine, 4)}
    if args.leave_one_out:
        report["leave_one_out"] = leave_one_out(views, {s: labels[s] for s in set_names if s in labels},
                                                info.classes, rule, dims, number_dims, by_number, args.accept,
                                                shrink_arg, args.min_iou)
    out = Path(args.out) if args.out else src
    new = modelfile.ModelInfo(info.arch, info.classes, info.input_size, info.border, info.mean, info.std, rule,
                              info.model_file, {**info.training, "real_calibration": report})
    out.mkdir(parents=True, exist_ok=True)
    if out.resolve() != src.resolve():
        shutil.copy(onnx_path, out / info.model_file)
        for extra in (PROTOTYPES_FILE, ENROLLED_FILE):  # what the model directory's rule also reads
            if (src / extra).is_file():
                shutil.copy(src / extra, out / extra)
    (out / modelfile.LABELS_FILE).write_text(json.dumps(new.to_dict(), indent=1) + "\n")
    Classifier.load(out)  # the written directory must load
    print(json.dumps(report, indent=1))
    return 0
