"""Stage 7b (beyond the paper): close the pinholes of the objects' label image.

An object's pixels are gathered through the voxels its cluster owns, so a pixel whose point fell into a voxel
of no object (one the downsampling stride never hashed, a speck of sensor noise) or that has no depth leaves a
hole inside the object's mask. Each such hole is a ragged piece of boundary in the label image, although the
object is whole there. A hole is filled with the label around it when it is small, enclosed by that one label,
and not seen through: its pixels have no depth or lie no farther than `max_behind` metres behind the object
pixels bordering it (a mug handle's eye, which shows the table behind, stays open).
"""
from __future__ import annotations

import cv2
import numpy as np


def fill_label_holes(labels: np.ndarray, depth: np.ndarray, max_hole_fraction: float = 1e-3,
                     max_behind: float = 0.02) -> np.ndarray:
    """The label image (uint16, 0 = none) with its pinholes filled by the rule of this module's docstring; holes
    of up to `max_hole_fraction` of the image's pixels count; `depth` in metres on the same grid (0 = none)."""
    rows, cols = np.flatnonzero(labels.any(axis=1)), np.flatnonzero(labels.any(axis=0))
    if len(rows) == 0:
        return labels
    win = np.s_[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    lab, z = labels[win], depth[win]
    n, comp = cv2.connectedComponents((lab == 0).astype(np.uint8), connectivity=4)
    small = np.bincount(comp.ravel(), minlength=n) <= max_hole_fraction * labels.size
    small[0] = False  # component 0: the labelled pixels
    small[np.concatenate([comp[0], comp[-1], comp[:, 0], comp[:, -1]])] = False  # on the window's edge: open
    if not small.any():
        return labels
    w = lab.shape[1]
    flat_comp, flat_lab, flat_z = comp.ravel(), lab.ravel(), z.ravel()
    idx = np.flatnonzero(small[flat_comp])  # pixels of the candidate holes (none on the window's edge)
    if len(idx) == 0:
        return labels
    hole = np.tile(flat_comp[idx], 4)
    around = np.concatenate([idx + 1, idx - 1, idx + w, idx - w])
    neighbour, nz = flat_lab[around].astype(np.int64), flat_z[around]
    bordering = neighbour > 0
    hole, neighbour, nz = hole[bordering], neighbour[bordering], nz[bordering]
    keys = np.unique(hole.astype(np.int64) << 16 | neighbour)
    label_count = np.bincount(keys >> 16, minlength=n)
    only = np.zeros(n, np.int64)
    only[keys >> 16] = keys & 0xFFFF
    farthest = np.zeros(n)
    np.maximum.at(farthest, hole, nz)
    c = flat_comp[idx]
    fill = (label_count[c] == 1) & ((flat_z[idx] <= 0) | (flat_z[idx] <= farthest[c] + max_behind))
    if not fill.any():
        return labels
    out = labels.copy()
    r, q = np.divmod(idx[fill], w)
    out[win][r, q] = only[c[fill]].astype(labels.dtype)
    return out
