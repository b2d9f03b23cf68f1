"""`geomdet eval-seg`: segmentation and localization against per-pixel ground truth
(geomdet.evaluation.segmentation)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..evaluation.segmentation import evaluate


def add_arguments(p):
    p.add_argument("--frames", required=True, help="folder of NAME-color.png / NAME-depth.png")
    p.add_argument("--gt", help="folder of NAME-label.png (mOSD), NAME-mask.png + NAME-gt.json (geomdet synth) or "
                                "NAME-instances.png (M2T2); "
                                "default: --frames. mOSD's gt_objects.csv is looked for beside it or one level up")
    p.add_argument("--camera", help="camera.json (default: in --frames or its parent)")
    p.add_argument("--config", help="JSON file of ProposalConfig overrides")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N")
    p.add_argument("--model", default="none",
                   help="classifier for the stages that use recognition (geomdet.recognition.glue): default, effnet, "
                        "a model folder, or none (default: none, geometry only)")
    p.add_argument("--no-baseline", action="store_true",
                   help="skip the second run with the paper's plain clustering (split and merge off)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--overlay", help="folder for NAME-seg.png: the proposals (left) beside the ground truth "
                                     "(right), each mask tinted, on the colour image")


def find_upwards(folder: Path, name: str) -> Path | None:
    for d in (folder, folder.parent):
        if (d / name).exists():
            return d / name
    return None


def print_summary(title: str, summary: dict) -> None:
    print(title)
    print(f"{'category':10s} {'frames':>6s} {'P':>6s} {'R':>6s} {'F':>6s} {'BP':>6s} {'BR':>6s} {'BF':>6s} "
          f"{'F>.75':>6s} {'objects':>7s} {'props':>5s} {'once':>5s} {'split':>5s} {'merge':>5s} {'found':>5s} "
          f"{'FP':>4s} {'dup':>4s} {'cen.med cm':>10s} {'ms':>6s}")
    for g, s in summary.items():
        cen = f"{s['centroid_median_cm']:10.2f}" if s["centroid_median_cm"] is not None else f"{'-':>10s}"
        print(f"{g:10s} {s['frames']:6d} {s['P']:6.3f} {s['R']:6.3f} {s['F']:6.3f} {s['BP']:6.3f} {s['BR']:6.3f} "
              f"{s['BF']:6.3f} {s['F75']:6.3f} {s['objects']:7d} {s['proposals']:5d} {s['once']:5d} {s['split']:5d} "
              f"{s['merging']:5d} {s['found']:5d} {s['false_positives']:4d} {s['duplicates']:4d} {cen} "
              f"{s['median_ms']:6.1f}")


def run(args) -> int:
    from dataclasses import replace

    from ..camera import CameraError, CameraModel
    from ..frame import FrameError
    from ..pipeline import Pipeline
    from .detect import load_classifier, load_config

    frames = Path(args.frames)
    gt = Path(args.gt) if args.gt else frames
    try:
        cam_path = Path(args.camera) if args.camera else find_upwards(frames, "camera.json")
        if cam_path is None:
            raise ValueError(f"no camera.json in {frames} or its parent; pass --camera")
        camera = CameraModel.load(cam_path)
        cfg = load_config(args.config)
        classifier = load_classifier(args.model)
        runs = {"geomdet": cfg}
        if (cfg.split.enabled or cfg.merge.enabled) and not args.no_baseline:
            runs["paper clustering (split and merge off)"] = replace(
                cfg, split=replace(cfg.split, enabled=False), merge=replace(cfg.merge, enabled=False))
        overlay = Path(args.overlay) if args.overlay else None
        if overlay is not None:
            overlay.mkdir(parents=True, exist_ok=True)
        results = {}
        for name, c in runs.items():
            pipe = Pipeline(c, device=args.device, classifier=classifier)
            pipe.warmup()
            results[name] = evaluate(pipe, frames, gt, camera, find_upwards(gt, "gt_objects.csv"),
                                     progress=not args.json,
                                     overlay=overlay if name == "geomdet" else None)["summary"]
    except (CameraError, FrameError, ValueError, OSError) as e:
        print(f"geomdet eval-seg: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(results["geomdet"] if len(results) == 1 else results))
        return 0
    for name, summary in results.items():
        print_summary(f"{name}:", summary)
    return 0
