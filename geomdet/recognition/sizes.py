"""Pose-free object sizes for the open-set size gate: a class's physical dimensions (from its mesh) against the
table-frame extent the proposals measure, with tolerances calibrated on real depth.

Real depth measures an object smaller than it is (partial views see the front half of its depth, dark or shiny
parts drop out) and larger (edge smear, a neighbour's pixels), and a real object may lie on any face. Both sides
are therefore compared as sorted dimensions (largest first, metres), which do not depend on the resting face,
and a view fits a class when, per sorted dimension j, ``true_j * (1 - shrink) <= measured_j <= true_j + grow``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def sorted_dims(extent) -> tuple[float, float, float]:
    """(width, depth, height) metres -> the three values sorted largest first."""
    a, b, c = sorted((float(x) for x in extent), reverse=True)
    return (a, b, c)


def box_dims(points: np.ndarray) -> tuple[float, float, float]:
    """Sorted side lengths (metres) of a tight box around (N, 3) points: the smaller of the axis-aligned box and
    the box along the points' principal axes (meshes are mostly stored axis-aligned; some are not)."""
    p = np.asarray(points, np.float64)
    aligned = p.max(0) - p.min(0)
    q = p - p.mean(0)
    _, axes = np.linalg.eigh(np.cov(q.T))
    r = q @ axes
    principal = r.max(0) - r.min(0)
    best = aligned if np.prod(aligned) <= np.prod(principal) else principal
    return sorted_dims(best)


def mesh_dims(folder: str | Path) -> tuple[float, float, float]:
    """Sorted dimensions (metres) of the mesh in a YCB folder (``textured.obj`` or the folder's only OBJ)."""
    from ..synth_scene import parse_obj

    folder = Path(folder)
    objs = [folder / "textured.obj"] if (folder / "textured.obj").exists() else sorted(folder.glob("*.obj"))
    if len(objs) != 1:
        raise FileNotFoundError(f"{folder}: expected textured.obj or a single .obj file")
    return box_dims(parse_obj(objs[0])[0])


def fits(measured, dims, shrink: float, grow: float) -> bool:
    """Whether a measured extent (any order, metres) fits physical dimensions ``dims`` within the tolerances:
    each sorted measured side within [true * (1 - shrink), true + grow]."""
    m, t = sorted_dims(measured), sorted_dims(dims)
    return all(tj * (1.0 - shrink) <= mj <= tj + grow for mj, tj in zip(m, t))


def calibrate(measured: list, true: list, accept: float = 0.95) -> tuple[float, float]:
    """(shrink, grow) from real views of objects of known size: the smallest relative shrink and absolute growth
    (metres) that let ``accept`` of the views fit, found by sweeping shrink over the views' own deficits and
    taking, for each, the growth the remaining quota needs; of those the pair with the least (shrink, grow)
    area of accepted sizes around a 10 cm side is kept."""
    if len(measured) != len(true) or not measured:
        raise ValueError("calibrate needs as many measured extents as true dimensions, at least one")
    m = np.array([sorted_dims(x) for x in measured])
    t = np.array([sorted_dims(x) for x in true])
    deficit = np.max(1.0 - m / t, axis=1)          # shrink each view needs
    excess = np.max(m - t, axis=1)                 # growth each view needs
    need = int(np.ceil(accept * len(m)))
    best = None
    for s in np.unique(np.clip(deficit, 0.0, None)):
        ok = deficit <= s + 1e-12
        if ok.sum() < need:
            continue
        g = float(np.sort(np.clip(excess[ok], 0.0, None))[need - 1])
        cost = (0.1 * s + g)  # width of the accepted band for a 10 cm side
        if best is None or cost < best[0]:
            best = (cost, float(s), g)
    return best[1], best[2]
