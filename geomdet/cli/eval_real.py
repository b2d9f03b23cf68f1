"""`geomdet eval-real`: score detection and recognition on real frames against box labels
(geomdet.evaluation.real)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..evaluation.real import MIN_IOU, shipped_labels


def add_arguments(p):
    p.add_argument("--frames", required=True, action="append",
                   help="folder of NAME-color.png / NAME-depth.png + camera.json; repeat for several sets")
    p.add_argument("--gt", required=True, action="append",
                   help="labels in the gt.json format (repeat to merge files); the project's labels of the real-dev "
                        f"frames are {shipped_labels()}")
    p.add_argument("--set", action="append",
                   help="set name in the labels for each --frames (default: the folder's name)")
    p.add_argument("--model", action="append",
                   help="classifier folder or shipped model name (repeat to compare; default: the default model)")
    p.add_argument("--config", help="JSON file of ProposalConfig overrides")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N")
    p.add_argument("--min-iou", type=float, default=MIN_IOU, help="box IoU for a match (default 0.5)")
    p.add_argument("--overlays", help="folder for SET-FRAME-MODEL.png: labels beside predictions")
    p.add_argument("--json", action="store_true", help="print one JSON object (totals, per set, per object)")


def run(args) -> int:
    from ..camera import CameraError
    from ..evaluation.real import LabelError, evaluate, format_report, load_labels
    from ..frame import FrameError
    from ..recognition.modelfile import ModelDirError
    from .detect import load_config

    try:
        if args.set is not None and len(args.set) != len(args.frames):
            raise ValueError(f"give one --set per --frames ({len(args.frames)} folders, {len(args.set)} sets)")
        labels = load_labels(args.gt)
        set_names = args.set or [Path(f).resolve().name for f in args.frames]
        for f in args.frames:
            if not Path(f).is_dir():
                raise ValueError(f"--frames {f} is not a folder")
        if not 0 < args.min_iou <= 1:
            raise ValueError(f"--min-iou must be in (0, 1], got {args.min_iou}")
        result = evaluate(args.frames, labels, set_names, args.model or ["default"], load_config(args.config),
                          args.device, args.min_iou, Path(args.overlays) if args.overlays else None)
    except (CameraError, FrameError, LabelError, ModelDirError, ValueError, OSError) as e:
        print(f"geomdet eval-real: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1) if args.json else format_report(result))
    return 0
