"""Interleaved A/B on the 7 bundled mOSD frames (run from the repository root): the split and merge stage times
of the default pipeline against the crease split at 10 cm (the earlier max_crease_width), frame by frame in one
process, and the hole filling's own time."""
import os
import time

import numpy as np

from geomdet import CameraModel, load_png_pair
from geomdet.frame import find_frames
from geomdet.proposals.masks import hole_pixels
from geomdet.pipeline import Pipeline, ProposalConfig

cam = CameraModel.load("geomdet/data/mosd/camera.json")
frames = [load_png_pair(c, d, cam) for _, c, d in find_frames("geomdet/data/mosd")]
new, old = Pipeline(), Pipeline(ProposalConfig.from_dict({"split": {"max_crease_width": 0.1}}))
new.warmup()
res = {"split (20 cm)": [], "split (10 cm)": [], "merge": [], "split+merge": [], "fill": [], "total": []}
for rep in range(int(os.environ.get("REPS", 10))):
    for f in frames:
        for pipe in (new, old) if rep % 2 else (old, new):
            det = pipe.detect(f)
            if pipe is old:
                res["split (10 cm)"].append(det.timing_ms["split"])
                continue
            res["split (20 cm)"].append(det.timing_ms["split"])
            res["merge"].append(det.timing_ms.get("merge", 0.0))
            res["split+merge"].append(det.timing_ms["split"] + det.timing_ms.get("merge", 0.0))
            res["total"].append(det.timing_ms["total"])
            t = time.perf_counter()
            hole_pixels(det.labels, f.depth, 0.2, 4.0)
            res["fill"].append((time.perf_counter() - t) * 1e3)
for k, v in res.items():
    print(f"{k:14s} median {np.median(v):6.2f} ms  (n={len(v)})")
print("split 20 cm / 10 cm, median of per-frame ratios:",
      round(float(np.median(np.array(res["split (20 cm)"]) / np.array(res["split (10 cm)"]))), 3))
print("load average", os.getloadavg())
