"""After classification (beyond the paper): rejoin the pieces of one recognised object.

The crease split cuts an object with concave parts of its own (a toy airplane's wing roots) exactly as it cuts
two touching objects, and an occluder can hide the middle of such an object; geometry alone cannot tell these
pieces from separate objects. Recognition can: two proposals whose 3D boxes lie within `max_gap` metres of each
other, one named a known class and the other named unknown or the same class, are one object when the crop of
both together is named that class, the size check of the open-set rule passing for their joint table-frame
extent. A fragment (fewer than `max_fragment` of its neighbour's pixels) is too small a crop for a doubtful name
to count: named another class with a score under `confident`, or lying mostly (more than `inside` of its 3D
box's volume) within its neighbour's 3D box (a wing or a propeller in front of the airplane's body), it joins its
neighbour by the same test. A fragment confidently named another class than its neighbour and beside it is an
object of its own (an apple resting against the toy airplane, whose joint crop the airplane dominates) and stays
apart. The joined object is measured from both
proposals' pixels, as the objects stage measures one.
"""
from __future__ import annotations

import numpy as np

from ..camera import CameraModel
from ..config import GlueConfig
from ..proposals.objects import grow_boxes, table_extent
from ..proposals.plane import PlaneFit
from ..result import DetectedObject, Detection


def box_gap(a: DetectedObject, b: DetectedObject) -> float:
    """Distance (metres) between the axis-aligned 3D boxes of two objects, 0 where they overlap."""
    lo = np.maximum(np.subtract(a.box_min, b.box_max), np.subtract(b.box_min, a.box_max))
    return float(np.linalg.norm(np.maximum(lo, 0.0)))


def joined(det: Detection, group: list[int], depth: np.ndarray, camera: CameraModel, border: float,
           name: tuple[str, float, bool]) -> tuple[DetectedObject, np.ndarray]:
    """The object made of the objects `group` (indices into det.objects), named `name`, and its pixel mask."""
    parts = [det.objects[k] for k in group]
    mask = np.isin(det.labels, [k + 1 for k in group])
    v, u = np.nonzero(mask)
    points = camera.depth.deproject(np.stack([u, v], axis=1), depth[v, u].astype(np.float64))
    n = np.array([p.n_points for p in parts], dtype=np.float64)
    position = (np.array([p.position for p in parts]) * n[:, None]).sum(axis=0) / n.sum()
    box = [min(p.box[0] for p in parts), min(p.box[1] for p in parts), max(p.box[2] for p in parts),
           max(p.box[3] for p in parts)]
    crop = grow_boxes(np.array([box]), border, camera.color.width, camera.color.height)[0].tolist()
    plane = PlaneFit(np.asarray(det.plane.normal), det.plane.d, np.zeros(0, bool))
    label, score, known = name
    obj = DetectedObject(box=box, crop=crop, position=position.tolist(),
                         box_min=np.min([p.box_min for p in parts], axis=0).tolist(),
                         box_max=np.max([p.box_max for p in parts], axis=0).tolist(),
                         extent=table_extent(points[::4], plane)[0].tolist(), n_points=int(n.sum()),
                         n_voxels=sum(p.n_voxels for p in parts), label=label, score=float(score), known=bool(known))
    return obj, mask


def box_inside(a: DetectedObject, b: DetectedObject) -> float:
    """Share of b's axis-aligned 3D box volume that lies within a's box (0 for a flat box)."""
    lo, hi = np.maximum(a.box_min, b.box_min), np.minimum(a.box_max, b.box_max)
    volume = float(np.prod(np.subtract(b.box_max, b.box_min)))
    return float(np.prod(np.maximum(hi - lo, 0.0))) / volume if volume > 0 else 0.0


def glue_recognised(det: Detection, frame, classifier, border: float, max_gap: float = GlueConfig.max_gap,
                    max_fragment: float = GlueConfig.max_fragment, confident: float = GlueConfig.confident,
                    inside: float = GlueConfig.inside) -> Detection:
    """`det` with the pieces of one recognised object rejoined by the rule of this module's docstring (the
    objects renumbered in their first piece's order, the label image with them). `frame`: the Frame `det`
    came from; `classifier`: geomdet.recognition.Classifier (or anything with its ``classify``). Every candidate
    pair's joint crop is named in one batch; pairs that pass are joined transitively."""
    objs = det.objects
    if det.plane is None or frame.color is None or len(objs) < 2:
        return det
    candidates = []
    for i in range(len(objs)):
        for j in range(i + 1, len(objs)):
            a, b = (objs[i], objs[j]) if objs[i].n_points >= objs[j].n_points else (objs[j], objs[i])
            doubtful = b.n_points < max_fragment * a.n_points and (b.score < confident or box_inside(a, b) > inside)
            if not (a.known or b.known) or (a.known and b.known and a.label != b.label and not doubtful):
                continue
            if box_gap(a, b) <= max_gap:
                candidates.append((i, j, a.label if a.known else b.label))
    if not candidates:
        return det
    camera = frame.camera
    v, u = np.nonzero(det.labels > 0)
    v, u = v[::4], u[::4]
    points = camera.depth.deproject(np.stack([u, v], axis=1), frame.depth[v, u].astype(np.float64))
    owner = det.labels[v, u].astype(np.int64) - 1
    plane = PlaneFit(np.asarray(det.plane.normal), det.plane.d, np.zeros(0, bool))
    crops, extents = [], []
    for i, j, _ in candidates:
        box = np.array([[min(objs[i].box[0], objs[j].box[0]), min(objs[i].box[1], objs[j].box[1]),
                         max(objs[i].box[2], objs[j].box[2]), max(objs[i].box[3], objs[j].box[3])]])
        crops.append(grow_boxes(box, border, camera.color.width, camera.color.height)[0].tolist())
        extents.append(table_extent(points[(owner == i) | (owner == j)], plane)[0].tolist())
    names = classifier.classify(frame.color, crops, extents=extents)
    parent = list(range(len(objs)))

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    best = {}
    for (i, j, target), name in zip(candidates, names):
        if name[2] and name[0] == target:
            ri, rj = root(i), root(j)
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
            best[min(ri, rj)] = name
    groups: dict[int, list[int]] = {}
    for k in range(len(objs)):
        groups.setdefault(root(k), []).append(k)
    if len(groups) == len(objs):
        return det
    labels = np.zeros_like(det.labels)
    out = []
    for r, group in groups.items():
        if len(group) == 1:
            out.append(objs[r])
        else:
            name = next((best[k] for k in group if k in best), (objs[r].label, objs[r].score, objs[r].known))
            out.append(joined(det, group, frame.depth, camera, border, name)[0])
        labels[np.isin(det.labels, [k + 1 for k in group])] = len(out)
    return Detection(out, det.plane, det.timing_ms, labels, det.warnings)
