"""Sort the segmentation failures of a frame folder by cause (run from the repository root).

usage: python tools/segmentation/failures.py FRAMES [CONFIG.json] [--model NAME]

For every frame: the pipeline's proposals against the ground truth (geomdet.evaluation.segmentation's
definitions of piece / holds / merging). Each failure gets one cause:
  merged side by side   a proposal holding most of two or more objects whose bases all stand on the table
  merged, base raised   ... where one object's lowest visible point stands more than 2 cm above the table
                        (it rests on another, or its foot is hidden behind a nearer object)
  pieces                an object cut into two or more pieces
  missed                an object no proposal holds more than half of and none is a piece of (support, size)
  extra                 a proposal that is mostly no object (robot, gripper, floor, table)
Prints the counts per cause and the frames and object ids of each, so the overlays can be looked up.
"""
import argparse
import collections
from pathlib import Path

import numpy as np

from geomdet import CameraModel
from geomdet.cli.detect import load_classifier, load_config
from geomdet.cli.eval_seg import find_upwards
from geomdet.evaluation.segmentation import read_ground_truth
from geomdet.frame import find_frames, load_png_pair
from geomdet.pipeline import Pipeline

STACKED_BASE = 0.02
"""an object whose lowest visible point stands this far (metres) above the table rests on another."""


def base_height(depth: np.ndarray, mask: np.ndarray, camera: CameraModel, normal: np.ndarray, d: float) -> float:
    """Height (metres) above the table n.p + d = 0 of the lowest 5 % of an object's pixels with depth."""
    v, u = np.nonzero(mask & (depth > 0))
    if len(v) == 0:
        return np.nan
    p = camera.depth.deproject(np.stack([u, v], axis=1), depth[v, u].astype(np.float64))
    return float(np.percentile(p @ normal + d, 5))


def frame_failures(name: str, det, gt: np.ndarray, depth: np.ndarray, camera: CameraModel) -> list[tuple]:
    pred = det.labels
    pids = [int(p) for p in np.unique(pred) if p > 0]
    gids = [int(g) for g in np.unique(gt) if g > 0]
    inter = np.zeros((len(pids), len(gids)))
    for a, p in enumerate(pids):
        m = pred == p
        for b, g in enumerate(gids):
            inter[a, b] = np.count_nonzero(m & (gt == g))
    psize = np.array([np.count_nonzero(pred == p) for p in pids], float)
    gsize = np.array([np.count_nonzero(gt == g) for g in gids], float)
    out = []
    if not pids:
        return [("missed", name, g) for g in gids]
    piece = inter / psize[:, None] > 0.5
    holds = inter / gsize[None, :] > 0.5
    normal, d = np.asarray(det.plane.normal), float(det.plane.d)
    for a in range(len(pids)):
        held = np.flatnonzero(holds[a])
        if len(held) >= 2:
            bases = [base_height(depth, gt == gids[b], camera, normal, d) for b in held]
            kind = "merged, base raised" if np.nanmax(bases) > STACKED_BASE else "merged side by side"
            out.append((kind, name, tuple(gids[b] for b in held)))
        if not piece[a].any() and inter[a].sum() < 0.5 * psize[a]:
            out.append(("extra", name, pids[a]))
    for b in range(len(gids)):
        if piece[:, b].sum() >= 2:
            out.append(("pieces", name, gids[b]))
        if not piece[:, b].any() and not holds[:, b].any():
            out.append(("missed", name, gids[b]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("frames")
    ap.add_argument("config", nargs="?")
    ap.add_argument("--model", default="none")
    args = ap.parse_args()
    folder = Path(args.frames)
    camera = CameraModel.load(find_upwards(folder, "camera.json"))
    pipe = Pipeline(load_config(args.config), classifier=load_classifier(args.model))
    pipe.warmup()
    found = []
    for name, color, depth in find_frames(folder):
        frame = load_png_pair(color, depth, camera)
        det = pipe.detect(frame)
        ids, _ = read_ground_truth(folder, name)
        gt = np.where(ids >= 2, ids, 0)
        found += frame_failures(name, det, gt, frame.depth, camera)
    by = collections.defaultdict(list)
    for kind, name, what in found:
        by[kind].append(f"{name}:{what}")
    for kind in ("merged side by side", "merged, base raised", "pieces", "missed", "extra"):
        print(f"{kind:20s} {len(by[kind]):4d}  {' '.join(by[kind])}")


if __name__ == "__main__":
    main()
