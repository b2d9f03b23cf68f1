"""Benchmark the support-plane stage on real frames (../shared/data, read in place): median ms of
geomdet.proposals.plane.find_support per frame with the robust RANSAC (defaults: num_refined 16, refinement to
convergence) against the sample's best hypothesis refined once (num_refined 1, refine_iterations 1), same process.

Usage: python tools/bench_plane.py [DATA] [--repeat 3]
"""
import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import warp as wp

wp.config.quiet = True
import geomdet.proposals.plane as P
from geomdet import CameraModel, load_png_pair
from geomdet.config import ProposalConfig
from geomdet.pipeline import Pipeline

ap = argparse.ArgumentParser()
ap.add_argument("data", nargs="?", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
ap.add_argument("--repeat", type=int, default=3)
args = ap.parse_args()
captured = []
orig = P.find_support


def spy(*a, **k):
    captured.append((a, k))
    return orig(*a, **k)


P.find_support = spy
frames = []
for s in ["mosd/learn", "real-dev/posecnn-nv", "real-dev/m2t2", "real-dev/graspnet"]:
    d = Path(args.data) / s
    cam = CameraModel.load(d / "camera.json" if (d / "camera.json").exists() else d.parent / "camera.json")
    for col in sorted(d.glob("*-color.png"))[:6]:
        frames.append(load_png_pair(col, d / col.name.replace("-color", "-depth"), cam))
pipe = Pipeline()
for f in frames:
    pipe.detect(f)
P.find_support = orig
base = ProposalConfig().plane
old = dataclasses.replace(base, num_refined=1, refine_iterations=1)
times = {"old (1 hypothesis, 1 refinement)": [], "new (16 distinct, to convergence)": []}
for _ in range(args.repeat):
    for a, k in captured:
        for name, cfg in zip(times, (old, base)):
            a2 = list(a[:8])  # without the captured plane fitter, which holds the pipeline's own PlaneConfig
            a2[6] = cfg
            t = time.perf_counter()
            orig(*a2, **k)
            times[name].append((time.perf_counter() - t) * 1000)
med = {n: float(np.median(v)) for n, v in times.items()}
for n, m in med.items():
    print(f"{n}: median {m:.1f} ms per frame over {len(times[n])} runs of {len(captured)} frames")
a, b = med.values()
print(f"ratio new/old {b / a:.2f}")
