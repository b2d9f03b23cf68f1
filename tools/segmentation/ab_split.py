"""Interleaved A/B on the 7 bundled mOSD frames: split+merge stage times of the default pipeline, the crease
split at 10 vs 20 cm, and the hole filling."""
import time, os, numpy as np
import geomdet.split as sp
from geomdet import CameraModel, load_png_pair
from geomdet.frame import find_frames
from geomdet.pipeline import Pipeline, ProposalConfig
from geomdet.masks import hole_pixels
cam = CameraModel.load("geomdet/data/mosd/camera.json")
frames = [load_png_pair(c, d, cam) for _, c, d in find_frames("geomdet/data/mosd")]
pipe = Pipeline(); pipe.warmup()
orig = sp.split_clusters.__defaults__
def with_width(w):
    d = list(orig); names = sp.split_clusters.__code__.co_varnames[:sp.split_clusters.__code__.co_argcount]
    d[names.index("max_crease_width") - (len(names) - len(orig))] = w
    sp.split_clusters.__defaults__ = tuple(d)
res = {"split 0.2": [], "split 0.1": [], "merge": [], "split+merge": [], "fill": [], "total": []}
for rep in range(int(os.environ.get("REPS", 10))):
    for f in frames:
        for w in (0.2, 0.1) if rep % 2 else (0.1, 0.2):
            with_width(w)
            det = pipe.detect(f)
            res[f"split {w}"].append(det.timing_ms["split"])
            if w == 0.2:
                res["merge"].append(det.timing_ms.get("merge", 0.0))
                res["split+merge"].append(det.timing_ms["split"] + det.timing_ms.get("merge", 0.0))
                res["total"].append(det.timing_ms["total"])
                t = time.perf_counter(); hole_pixels(det.labels, f.depth, 0.2, 4.0); res["fill"].append((time.perf_counter() - t) * 1e3)
with_width(0.2)
for k, v in res.items():
    print(f"{k:12s} median {np.median(v):6.2f} ms  (n={len(v)})")
print("ratio split 0.2/0.1 per frame, median:", np.median(np.array(res["split 0.2"]) / np.array(res["split 0.1"])))
print("load average", os.getloadavg())
