"""Interleaved A/B timing of classifiers on the same real crops: one process, every model and thread count in turn
each round, medians and ratios to the first model at the same thread count, the load average printed.

    python tools/quantize_bench.py --frames ../shared/data/real-dev/posecnn-nv --frame 000000 \
        --model small=small --model effnet=effnet --model int8=models/effnet-int8 --threads 1 2 --rounds 300

The crops are the frame's proposals (`Pipeline.detect`, each box grown by the model's border), the first --crops
of them (repeated in order when the frame has fewer), timed through `Classifier.classify` (cut, resize, the one
onnxruntime call, the open-set rule with the objects' extents). Also the CPU time of the calling thread: with one
onnxruntime thread the graph runs on it, so on a machine shared with other jobs this stays near the idle
single-thread cost where wall time does not (with two, the pool's second thread is not counted).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geomdet.camera import CameraModel
from geomdet.frame import find_frames, load_png_pair
from geomdet.pipeline import Pipeline
from geomdet.proposals.objects import grow_boxes
from geomdet.recognition import Classifier


def frame_crops(frames: Path, name: str, n: int):
    """(RGB image, [(box, extent)] * n) of the proposals of frame ``name`` in ``frames``."""
    camera = CameraModel.load(frames / "camera.json")
    pairs = {f[0]: f for f in find_frames(frames)}
    if name not in pairs:
        raise SystemExit(f"no frame {name!r} in {frames} (frames: {', '.join(sorted(pairs))})")
    frame = load_png_pair(pairs[name][1], pairs[name][2], camera)
    pipe = Pipeline()
    pipe.warmup()
    objs = pipe.detect(frame).objects
    if not objs:
        raise SystemExit(f"frame {name} has no proposals")
    objs = [objs[i % len(objs)] for i in range(n)]
    return frame.color, objs, camera, len(pipe.detect(frame).objects)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=Path, required=True, help="folder of NAME-color.png / NAME-depth.png")
    ap.add_argument("--frame", required=True, help="NAME of the frame whose proposals are classified")
    ap.add_argument("--model", action="append", required=True, help="NAME=DIR (or a shipped model's name)")
    ap.add_argument("--threads", type=int, nargs="+", default=[2], help="onnxruntime intra-op threads")
    ap.add_argument("--crops", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    color, objs, camera, found = frame_crops(a.frames, a.frame, a.crops)
    runs = {}
    for spec in a.model:
        name, _, path = spec.partition("=")
        for t in a.threads:
            clf = Classifier.load(path or name, threads=t)
            boxes = grow_boxes(np.array([o.box for o in objs], np.int64), clf.border, camera.color.width,
                               camera.color.height).tolist()
            runs[(name, t)] = (clf, boxes, [o.extent for o in objs])
    load_before = os.getloadavg()
    for clf, boxes, ext in runs.values():
        for _ in range(a.warmup):
            clf.classify(color, boxes, extents=ext)
    times = {k: [] for k in runs}
    cpu = {k: [] for k in runs}
    for _ in tqdm(range(a.rounds), desc="rounds", file=sys.stderr):
        for k, (clf, boxes, ext) in runs.items():
            c0, t0 = time.thread_time(), time.perf_counter()
            clf.classify(color, boxes, extents=ext)
            times[k].append((time.perf_counter() - t0) * 1e3)
            cpu[k].append((time.thread_time() - c0) * 1e3)
    load_after = os.getloadavg()
    base = a.model[0].partition("=")[0]
    rows = [{"model": n, "threads": t, "median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)),
             "ratio_to_" + base: float(np.median(v) / np.median(times[(base, t)])),
             "cpu_ms_median": float(np.median(cpu[(n, t)]))} for (n, t), v in times.items()]
    out = {"frame": f"{a.frames.name}/{a.frame}", "proposals": found, "crops": a.crops, "rounds": a.rounds,
           "load_average_before": [round(x, 2) for x in load_before],
           "load_average_after": [round(x, 2) for x in load_after], "rows": rows}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{a.crops} crops of {out['frame']} ({found} proposals), {a.rounds} interleaved rounds; load average "
          f"before {out['load_average_before']}, after {out['load_average_after']}")
    print(f"| model | threads | median ms | p90 ms | ratio to {base} | calling thread CPU ms (median) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['model']} | {r['threads']} | {r['median_ms']:.2f} | {r['p90_ms']:.2f} | "
              f"{r['ratio_to_' + base]:.2f} | {r['cpu_ms_median']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
