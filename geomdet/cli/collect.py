"""`geomdet collect`: store labelled crops of one known object from frames, zenoh or synthetic renders
(geomdet.recognition.collect)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..recognition.collect import collect, folder_frames, synth_frames, zenoh_frames


def add_arguments(p) -> None:
    p.add_argument("--label", required=True, help="class name of the one object in view (folder name in DATASET)")
    p.add_argument("--source", required=True, help="frame folder, zenoh:KEY (key expression or camera id), or "
                                                   "synth:[MESH_DIR] (render single-object scenes of the class; "
                                                   "default meshes $GEOMDET_YCB or ../shared/data/ycb)")
    p.add_argument("--out", required=True, help="dataset folder (DATASET/CLASS/NNNN.png + metadata.jsonl)")
    p.add_argument("--count", type=int, default=None, help="stop after N crops (default: every frame; synth: "
                                                           "160, from at most 3N renders)")
    p.add_argument("--camera", default=None, help="camera.json (default: SRC/camera.json; zenoh: from the frames)")
    p.add_argument("--border", type=float, default=None, help="crop border ratio (default: the run-time 0.4)")
    p.add_argument("--seed", type=int, default=0, help="synth: scene stream seed (default %(default)s)")
    p.add_argument("--timeout", type=float, default=30.0, help="zenoh: stop after this many seconds without a "
                                                               "frame (default %(default)s)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh: endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh: endpoint to listen on (repeatable)")
    p.add_argument("--device", default="cpu", help="Warp device for the proposals (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from ..config import CropConfig, ProposalConfig
    from ..frame import find_frames

    if args.label == "" or "/" in args.label or args.label.startswith("."):
        print(f"geomdet collect: bad class name {args.label!r}", file=sys.stderr)
        return 2
    config = ProposalConfig(crops=CropConfig(border=args.border)) if args.border is not None else ProposalConfig()
    src = args.source
    try:
        if src.startswith("synth:"):
            n = args.count or 160
            meshes = src[len("synth:"):] or None
            stats = collect(synth_frames(args.label, 3 * n, args.seed, meshes, args.device), args.label, args.out,
                            f"synth:{args.label}:seed{args.seed}", config, n, args.device, not args.no_progress)
        elif src.startswith("zenoh:"):
            frames = zenoh_frames(src[len("zenoh:"):], args.camera, args.timeout, args.connect, args.listen)
            stats = collect(frames, args.label, args.out, src, config, args.count, args.device, not args.no_progress)
        else:
            total = len(find_frames(src))
            stats = collect(folder_frames(src, args.camera), args.label, args.out, str(src), config, args.count,
                            args.device, not args.no_progress, total=total)
    except (OSError, ValueError, RuntimeError) as e:  # SynthError, FrameError, CameraError are ValueErrors
        print(f"geomdet collect: {e}", file=sys.stderr)
        return 2
    print(f"{args.label}: {stats.summary()} -> {Path(args.out) / args.label}")
    return 0 if stats.saved else 1
