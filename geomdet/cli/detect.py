"""`geomdet detect`: run the pipeline on one frame or a folder of frames and write the DESIGN.md JSON."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..camera import CameraError, CameraModel
from ..frame import FrameError, find_frames, load_png_pair
from ..result import Detection


def add_arguments(p):
    p.add_argument("--color", help="colour image (PNG/JPEG, on the colour camera's grid)")
    p.add_argument("--depth", help="depth PNG, uint16 in camera.json's depth_scale units")
    p.add_argument("--frames", help="folder of NAME-color.png / NAME-depth.png pairs (use with --out)")
    p.add_argument("--out", help="output folder for --frames: NAME.json and NAME-labels.png")
    p.add_argument("--bag", help="ROS bag (rosbag2 folder / .mcap / .db3, ROS 1 .bag) to read frames from (with --out)")
    p.add_argument("--camera", help="camera.json (see DESIGN.md); with --bag, overrides the bag's CameraInfo")
    p.add_argument("--model", default="default",
                   help="classifier folder (ONNX + labels.json), or the name of a shipped model: 'default' (the "
                        "default: EfficientNet-Lite0 in int8), 'effnet' (the same network in float) or 'small' (the "
                        "paper's small CNN); 'none' for geometry only (every "
                        "object labelled 'object')")
    p.add_argument("--config", help="JSON file of ProposalConfig parameters overriding the defaults (nested or flat keys, see geomdet/config.py)")
    p.add_argument("--json", help="write the result here instead of printing it")
    p.add_argument("--labels", help="write the instance-label PNG (uint16, depth grid, k = objects[k-1])")
    p.add_argument("--overlay", help="write the colour image with boxes, ids and heights (PNG); with --frames, a "
                                     "folder for NAME-overlay.png")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:N (default cpu)")
    from geomdet.io import bag, rerun_view

    bag.add_arguments(p)
    rerun_view.add_arguments(p)


def load_config(path: str | None):
    """ProposalConfig from a JSON file of overrides (or the defaults)."""
    from ..config import ProposalConfig

    if path is None:
        return ProposalConfig()
    try:
        return ProposalConfig.from_dict(json.loads(Path(path).read_text()))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read config {path}: {e}") from None


def load_classifier(model: str | None):
    """The classifier for --model (None or 'none': no classifier)."""
    if model is None or model == "none":
        return None
    from ..recognition import Classifier, default_model_dir

    return Classifier.load(default_model_dir() if model == "default" else model)  # also resolves shipped names


def write_labels(path: str | Path, det: Detection) -> None:
    """Instance-label PNG: uint16 on the depth grid, 0 = none, k = objects[k-1]."""
    import cv2

    if not cv2.imwrite(str(path), det.labels.astype(np.uint16)):
        raise OSError(f"cannot write {path}")


def draw_overlay(color: np.ndarray | None, det: Detection, camera: CameraModel) -> np.ndarray:
    """Colour image (RGB) with each object's tight box, crop box, index, label and height above the table."""
    import cv2

    h, w = camera.color.shape
    img = color.copy() if color is not None else np.full((h, w, 3), 64, np.uint8)
    palette = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                        [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]], np.uint8)
    if camera.registered and det.labels is not None and det.labels.any():
        m = det.labels > 0
        tint = palette[(det.labels[m].astype(int) - 1) % len(palette)]
        img[m] = (0.55 * img[m] + 0.45 * tint).astype(np.uint8)
    for k, o in enumerate(det.objects):
        c = tuple(int(x) for x in palette[k % len(palette)])
        u0, v0, u1, v1 = o.box
        cv2.rectangle(img, (u0, v0), (u1 - 1, v1 - 1), c, 2)
        cu0, cv0, cu1, cv1 = o.crop
        cv2.rectangle(img, (cu0, cv0), (cu1 - 1, cv1 - 1), c, 1)
        text = f"{k + 1} {o.label} {o.extent[2] * 100:.0f}cm"
        if o.known:
            text += f" {o.score:.2f}"
        cv2.putText(img, text, (u0, max(v0 - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, (u0, max(v0 - 6, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, c, 1, cv2.LINE_AA)
    return img


def write_overlay(path: str | Path, color, det: Detection, camera: CameraModel) -> None:
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(draw_overlay(color, det, camera), cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def run(args) -> int:
    from geomdet.io.bag import BagError
    from geomdet.io.rerun_view import ViewerError, open_viewer
    from ..pipeline import Pipeline

    def make_pipeline():
        pipe = Pipeline(load_config(args.config), device=args.device, classifier=load_classifier(args.model))
        pipe.warmup()
        return pipe

    viewer = None
    try:
        viewer = open_viewer(args, "geomdet detect")
        if args.bag is not None:
            from geomdet.io.bag_detect import run_bag

            return run_bag(args, make_pipeline, write_labels, write_overlay, viewer)
        if args.camera is None:
            raise ValueError("--camera camera.json is required (except with --bag)")
        if args.frames is None and (args.color is None or args.depth is None):
            raise ValueError("give --color and --depth for one frame, or --frames DIR --out OUTDIR")
        if args.frames is not None and args.out is None:
            raise ValueError("--frames needs --out OUTDIR")
        camera = CameraModel.load(args.camera)
        pipe = make_pipeline()
        if args.frames is None:
            frame = load_png_pair(args.color, args.depth, camera)
            det = pipe.detect(frame)
            if viewer is not None:
                viewer.log_frame(frame, det, seq=0)
            text = json.dumps(det.to_dict(), indent=1)
            if args.json:
                Path(args.json).write_text(text + "\n")
            else:
                print(text)
            if args.labels:
                write_labels(args.labels, det)
            if args.overlay:
                write_overlay(args.overlay, frame.color, det, camera)
            return 0
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        overlays = Path(args.overlay) if args.overlay else None
        if overlays is not None:
            overlays.mkdir(parents=True, exist_ok=True)
        frames = find_frames(args.frames)
        from tqdm import tqdm

        for i, (name, color, depth) in enumerate(tqdm(frames, desc="detect", unit="frame", file=sys.stderr)):
            frame = load_png_pair(color, depth, camera)
            det = pipe.detect(frame)
            if viewer is not None:
                viewer.log_frame(frame, det, seq=i)
            (out / f"{name}.json").write_text(json.dumps(det.to_dict(), indent=1) + "\n")
            write_labels(out / f"{name}-labels.png", det)
            if overlays is not None:
                write_overlay(overlays / f"{name}-overlay.png", frame.color, det, camera)
        return 0
    except (CameraError, FrameError, BagError, ViewerError, ValueError, OSError) as e:
        print(f"geomdet detect: error: {e}", file=sys.stderr)
        return 2
    finally:
        if viewer is not None:
            viewer.close()
