"""`geomdet detect --bag PATH --out OUTDIR`: every colour/depth pair of a bag through the pipeline.

Writes OUTDIR/camera.json (from CameraInfo), and per frame OUTDIR/frameNNNNNN.json (the DESIGN.md detect JSON
plus ``stamp`` and ``color_stamp``, seconds) and OUTDIR/frameNNNNNN-labels.png; ``--overlay DIR`` adds pictures.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from geomdet.camera import CameraModel
from geomdet.frame import Frame

from .bag import BagSource


def run_bag(args, pipeline_factory, write_labels, write_overlay, viewer=None) -> int:
    """Run detect over ``args.bag``; ``pipeline_factory()`` builds the warmed-up pipeline. Errors propagate (the
    caller prints them)."""
    from tqdm import tqdm

    if args.out is None:
        raise ValueError("--bag needs --out OUTDIR")
    camera = CameraModel.load(args.camera) if args.camera else None
    with BagSource(args.bag, args.color_topic, args.depth_topic, args.info_topic, camera, args.tolerance) as bag:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "camera.json").write_text(json.dumps(bag.camera.to_dict(), indent=1) + "\n")
        overlays = Path(args.overlay) if args.overlay else None
        if overlays is not None:
            overlays.mkdir(parents=True, exist_ok=True)
        pipe = pipeline_factory()
        bar = tqdm(bag, total=len(bag), desc="detect bag", unit="frame", file=sys.stderr)
        for i, f in enumerate(bar):
            frame = Frame.from_arrays(f.depth, f.color, bag.camera)
            det = pipe.detect(frame)
            body = {**det.to_dict(), "stamp": round(f.stamp, 9),
                    "color_stamp": None if f.color_stamp is None else round(f.color_stamp, 9)}
            (out / f"{f.name}.json").write_text(json.dumps(body, indent=1) + "\n")
            write_labels(out / f"{f.name}-labels.png", det)
            if overlays is not None:
                write_overlay(overlays / f"{f.name}-overlay.png", frame.color, det, bag.camera)
            if viewer is not None:
                viewer.log_frame(frame, det, seq=i, stamp=f.stamp)
        bar.close()
        print(f"geomdet detect: {args.bag}: {bag.stats.summary(bag.tolerance_s)}; wrote {out}", file=sys.stderr)
    return 0
