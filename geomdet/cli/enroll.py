"""`geomdet enroll`: add an object as a class from its own views, without retraining
(geomdet.recognition.enroll)."""
from __future__ import annotations

import sys
import time


def add_arguments(p) -> None:
    p.add_argument("--label", required=True, help="name of the new class")
    p.add_argument("--source", required=True, help="frame folder (NAME-color.png / NAME-depth.png + camera.json) or "
                                                   "zenoh:KEY (key expression or camera id)")
    p.add_argument("--model", required=True, help="model directory to enrol into (enrolled.json is written there); "
                                                   "a shipped model's name is resolved but must be writable")
    p.add_argument("--match", default="*", help="frame folder: only frames whose NAME matches this glob")
    p.add_argument("--count", type=int, default=20, help="stop after this many views (default 20)")
    p.add_argument("--min-cosine", type=float, help="cosine an object must reach (default: the model's min_cosine)")
    p.add_argument("--camera", help="camera.json (default: SRC/camera.json; zenoh: from the frames)")
    p.add_argument("--timeout", type=float, default=30.0, help="zenoh: stop after this many seconds without a frame")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    p.add_argument("--device", default="cpu", help="Warp device for the proposals")


def run(args) -> int:
    import fnmatch
    import itertools

    from ..pipeline import Pipeline
    from ..recognition.classifier import Classifier, resolve_model_dir
    from ..recognition.collect import folder_frames, zenoh_frames
    from ..recognition.enroll import enroll, views, write_enrolled
    from ..recognition.modelfile import UNKNOWN, ModelDirError

    t0 = time.perf_counter()
    try:
        if not args.label or "/" in args.label or args.label == UNKNOWN:
            raise ValueError(f"bad class name {args.label!r}")
        if args.count < 1:
            raise ValueError("--count must be >= 1")
        model_dir = resolve_model_dir(args.model)
        clf = Classifier.load(model_dir)
        if args.source.startswith("zenoh:"):
            frames = zenoh_frames(args.source[len("zenoh:"):], args.camera, args.timeout, args.connect, args.listen)
        else:
            frames = (f for f in folder_frames(args.source, args.camera)
                      if fnmatch.fnmatch(f[0].split("/")[-1], args.match))
        pipe = Pipeline(device=args.device)
        got, skipped = views(itertools.islice(frames, 10 * args.count), pipe, clf.border)
        record = enroll(clf, got[:args.count], args.label, args.min_cosine)
        record.update(source=str(args.source), created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        path = write_enrolled(model_dir, args.label, record)
    except (ModelDirError, ValueError, OSError, RuntimeError) as e:
        print(f"geomdet enroll: error: {e}", file=sys.stderr)
        return 2
    skip = ", ".join(f"{n} {k}" for k, n in skipped.items()) or "none"
    print(f"{args.label}: {record['views']} views (skipped: {skip}), prototype of {len(record['prototype'])} "
          f"features, min_cosine {record['min_cosine']:.3f} -> {path} in {time.perf_counter() - t0:.1f} s")
    return 0
