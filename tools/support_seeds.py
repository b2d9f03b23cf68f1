"""Support-plane stability over RANSAC seeds on real-dev (../shared/data, read in place): proposal recall per set
and seed (eval-real's matching, classifier `default`), and their mean and minimum.

Usage: python tools/support_seeds.py [--seeds 0-5] [--refined K] [--sets m2t2,...] [DATA]
"""
import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import warp as wp

wp.config.quiet = True
from geomdet.config import ProposalConfig
from geomdet.evaluation.real import evaluate, load_labels, shipped_labels

ap = argparse.ArgumentParser()
ap.add_argument("data", nargs="?", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
ap.add_argument("--seeds", default="0-5")
ap.add_argument("--refined", type=int, help="PlaneConfig.num_refined (default: the config's)")
ap.add_argument("--sets", default="posecnn-nv,m2t2,graspnet,single")
args = ap.parse_args()
a, b = (int(x) for x in args.seeds.split("-"))
R = Path(args.data) / "real-dev"
sets = args.sets.split(",")
labels = load_labels([R / "posecnn-nv" / "gt.json", Path("geomdet/data/real-labels/real-dev.json")])
rows = []
for seed in range(a, b + 1):
    base = ProposalConfig()
    cfg = dataclasses.replace(base, plane=dataclasses.replace(
        base.plane, seed=seed, num_refined=args.refined or base.plane.num_refined))
    out = evaluate([R / s for s in sets], labels, sets, ["default"], cfg, progress=False)
    m = out["models"]["default"]
    tot = m["total"]
    rows.append((seed, tot, {s: m["sets"][s] for s in sets}))
    print(f"seed {seed}: total found {tot.get('found')}/{tot.get('objects')}  " +
          "  ".join(f"{s} {m['sets'][s].get('found')}/{m['sets'][s].get('objects')}" for s in sets), flush=True)
found = [r[1].get("found") for r in rows]
print(f"mean {np.mean(found):.1f} min {min(found)} max {max(found)} over seeds {a}-{b}")
