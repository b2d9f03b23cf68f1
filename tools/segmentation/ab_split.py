"""Interleaved A/B of the split and merge stage times (run from the repository root): the default pipeline
against one with the ProposalConfig overrides in B (a JSON string; default: without the concave-patch rule,
{"split": {"patch_reach": 0}}), frame by frame in one process. FRAMES: a folder of NAME-color.png /
NAME-depth.png (default: the 7 bundled mOSD frames); REPS: passes over them (default 10). Prints medians, the
median of per-frame ratios and the load average."""
import json
import os
from pathlib import Path

import numpy as np

from geomdet import CameraModel, load_png_pair
from geomdet.frame import find_frames
from geomdet.pipeline import Pipeline, ProposalConfig

folder = Path(os.environ.get("FRAMES", "geomdet/data/mosd"))
cam = CameraModel.load(folder / "camera.json")
frames = [load_png_pair(c, d, cam) for _, c, d in find_frames(folder)]
other = json.loads(os.environ.get("B", '{"split": {"patch_reach": 0}}'))
new, old = Pipeline(), Pipeline(ProposalConfig.from_dict(other))
new.warmup()
load_before = os.getloadavg()
res = {"split (default)": [], "split (B)": [], "merge": [], "split+merge": [], "total": []}
for rep in range(int(os.environ.get("REPS", 10))):
    for f in frames:
        for pipe in (new, old) if rep % 2 else (old, new):
            det = pipe.detect(f)
            if pipe is old:
                res["split (B)"].append(det.timing_ms.get("split", 0.0))
                continue
            res["split (default)"].append(det.timing_ms.get("split", 0.0))
            res["merge"].append(det.timing_ms.get("merge", 0.0))
            res["split+merge"].append(det.timing_ms.get("split", 0.0) + det.timing_ms.get("merge", 0.0))
            res["total"].append(det.timing_ms["total"])
for k, v in res.items():
    print(f"{k:18s} median {np.median(v):6.2f} ms  (n={len(v)})")
ratio = np.array(res["split (default)"]) / np.maximum(np.array(res["split (B)"]), 1e-6)
print(f"split default / B ({json.dumps(other)}), median of per-frame ratios:", round(float(np.median(ratio)), 3))
print("load average before", load_before, "after", os.getloadavg())
