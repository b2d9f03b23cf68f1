"""Pose-free object sizes for the open-set size gate: a class's physical dimensions (from its mesh) against the
table-frame extent the proposals measure, with tolerances calibrated on real depth.

Real depth measures an object smaller than it is (partial views see the front half of its depth, dark or shiny
parts drop out) and larger (edge smear, a neighbour's pixels), and a real object may lie on any face. Both sides
are therefore compared as sorted dimensions (largest first, metres), which do not depend on the resting face,
and a view fits a class when, per sorted dimension j,
``true_j * (1 - shrink) - VOXEL <= measured_j <= true_j * (1 + grow) + VOXEL`` (both tolerances relative: smear
and partial views scale with the object; VOXEL, the proposals' 1 cm leaf, is the measurement's quantum).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

VOXEL = 0.01  # metres: the proposals' voxel leaf, the resolution of every measured extent


def sorted_dims(extent) -> tuple[float, float, float]:
    """(width, depth, height) metres -> the three values sorted largest first."""
    a, b, c = sorted((float(x) for x in extent), reverse=True)
    return (a, b, c)


def box_dims(points: np.ndarray) -> tuple[float, float, float]:
    """Sorted side lengths (metres) of a tight box around (N, 3) points: the smallest of the axis-aligned box and
    the boxes standing on each principal axis, with the tightest rectangle (OpenCV's minAreaRect) around the
    points projected across that axis."""
    import cv2

    p = np.asarray(points, np.float64)
    best = p.max(0) - p.min(0)
    q = p - p.mean(0)
    _, axes = np.linalg.eigh(np.cov(q.T))
    r = q @ axes
    for k in range(3):
        a, b = [j for j in range(3) if j != k]
        (_, _), (w, h), _ = cv2.minAreaRect(r[:, [a, b]].astype(np.float32))
        cand = np.array([w, h, r[:, k].max() - r[:, k].min()])
        if np.prod(cand) < np.prod(best):
            best = cand
    return sorted_dims(best)


def mesh_dims(folder: str | Path) -> tuple[float, float, float]:
    """Sorted dimensions (metres) of the mesh in a YCB folder (``textured.obj`` or the folder's only OBJ)."""
    from ..synth.meshes import parse_obj

    folder = Path(folder)
    objs = [folder / "textured.obj"] if (folder / "textured.obj").exists() else sorted(folder.glob("*.obj"))
    if len(objs) != 1:
        raise FileNotFoundError(f"{folder}: expected textured.obj or a single .obj file")
    return box_dims(parse_obj(objs[0])[0])


def fits(measured, dims, shrink, grow: float) -> bool:
    """Whether a measured extent (any order, metres) fits physical dimensions ``dims`` within the relative
    tolerances: each sorted measured side j within [true_j * (1 - shrink_j) - VOXEL, true_j * (1 + grow) + VOXEL].
    shrink: one value, or one per sorted side (largest first)."""
    m, t = sorted_dims(measured), sorted_dims(dims)
    sh = np.broadcast_to(np.asarray(shrink, float), (3,))
    return all(tj * (1.0 - s) - VOXEL <= mj <= tj * (1.0 + grow) + VOXEL for mj, tj, s in zip(m, t, sh))


def calibrate(measured: list, true: list, accept: float = 0.95, shrink=None) -> tuple:
    """(shrink, grow), both relative, from real views of objects of known size: the pair that lets ``accept`` of
    the views fit (``fits``) with the narrowest band of accepted sizes (shrink + grow), found by sweeping shrink
    over the views' own deficits and taking, for each, the growth the remaining quota needs. With ``shrink``
    given (one value or one per sorted side), only the growth is fitted: the smallest that lets ``accept`` of
    the views fit."""
    if len(measured) != len(true) or not measured:
        raise ValueError("calibrate needs as many measured extents as true dimensions, at least one")
    m = np.array([sorted_dims(x) for x in measured])
    t = np.array([sorted_dims(x) for x in true])
    excess = np.max((m - VOXEL) / t - 1.0, axis=1)   # growth each view needs
    need = int(np.ceil(accept * len(m)))
    if shrink is not None:
        sh = np.broadcast_to(np.asarray(shrink, float), (3,))
        ok = np.all(m >= t * (1.0 - sh) - VOXEL - 1e-12, axis=1)
        if ok.sum() < need:
            raise ValueError(f"shrink {shrink} lets only {int(ok.sum())} of {len(m)} views fit; {need} needed")
        return shrink, float(np.sort(np.clip(excess[ok], 0.0, None))[need - 1])
    deficit = np.max(1.0 - (m + VOXEL) / t, axis=1)  # shrink each view needs
    best = None
    for s in np.unique(np.clip(deficit, 0.0, None)):
        ok = deficit <= s + 1e-12
        if ok.sum() < need:
            continue
        g = float(np.sort(np.clip(excess[ok], 0.0, None))[need - 1])
        cost = s + g
        if best is None or cost < best[0]:
            best = (cost, float(s), g)
    return best[1], best[2]
