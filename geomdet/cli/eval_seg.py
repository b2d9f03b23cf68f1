"""`geomdet eval-seg`: segmentation and localization against per-pixel ground truth
(geomdet.evaluation.segmentation)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..evaluation.segmentation import evaluate


def add_arguments(p):
    p.add_argument("--frames", required=True, help="folder of NAME-color.png / NAME-depth.png")
    p.add_argument("--gt", help="folder of NAME-label.png (mOSD) or NAME-mask.png + NAME-gt.json (geomdet synth); "
                                "default: --frames. mOSD's gt_objects.csv is looked for beside it or one level up")
    p.add_argument("--camera", help="camera.json (default: in --frames or its parent)")
    p.add_argument("--config", help="JSON file of ProposalConfig overrides")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N")
    p.add_argument("--no-baseline", action="store_true",
                   help="skip the second run with the paper's plain clustering (split and merge off)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def find_upwards(folder: Path, name: str) -> Path | None:
    for d in (folder, folder.parent):
        if (d / name).exists():
            return d / name
    return None


def print_summary(title: str, summary: dict) -> None:
    print(title)
    print(f"{'category':10s} {'frames':>6s} {'P':>6s} {'R':>6s} {'F':>6s} {'F>=.75':>7s} {'objects':>7s} "
          f"{'found':>6s} {'FP':>4s} {'dup':>4s} {'cen.med cm':>10s} {'ms':>6s}")
    for g, s in summary.items():
        cen = f"{s['centroid_median_cm']:10.2f}" if s["centroid_median_cm"] is not None else f"{'-':>10s}"
        print(f"{g:10s} {s['frames']:6d} {s['P']:6.3f} {s['R']:6.3f} {s['F']:6.3f} {s['F75']:7.3f} "
              f"{s['objects']:7d} {s['found']:6d} {s['false_positives']:4d} {s['duplicates']:4d} {cen} "
              f"{s['median_ms']:6.1f}")


def run(args) -> int:
    from dataclasses import replace

    from ..camera import CameraError, CameraModel
    from ..frame import FrameError
    from ..pipeline import Pipeline
    from .detect import load_config

    frames = Path(args.frames)
    gt = Path(args.gt) if args.gt else frames
    try:
        cam_path = Path(args.camera) if args.camera else find_upwards(frames, "camera.json")
        if cam_path is None:
            raise ValueError(f"no camera.json in {frames} or its parent; pass --camera")
        camera = CameraModel.load(cam_path)
        cfg = load_config(args.config)
        runs = {"geomdet": cfg}
        if (cfg.split.enabled or cfg.merge.enabled) and not args.no_baseline:
            runs["paper clustering (split and merge off)"] = replace(
                cfg, split=replace(cfg.split, enabled=False), merge=replace(cfg.merge, enabled=False))
        results = {}
        for name, c in runs.items():
            pipe = Pipeline(c, device=args.device)
            pipe.warmup()
            results[name] = evaluate(pipe, frames, gt, camera, find_upwards(gt, "gt_objects.csv"),
                                     progress=not args.json)["summary"]
    except (CameraError, FrameError, ValueError, OSError) as e:
        print(f"geomdet eval-seg: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(results["geomdet"] if len(results) == 1 else results))
        return 0
    for name, summary in results.items():
        print_summary(f"{name}:", summary)
    return 0
