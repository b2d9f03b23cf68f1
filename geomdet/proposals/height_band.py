"""Stage 4: what stands on the table: the voxels in the height band above the support plane, off its inliers."""
from __future__ import annotations

import numpy as np


def height_band(heights: np.ndarray, in_workspace: np.ndarray, inliers: np.ndarray, floor: float,
                top: float) -> np.ndarray:
    """Mask of the voxels to cluster: in the workspace, not the plane's inliers, and with `heights` (metres above
    the plane) in (floor, top]. floor: geomdet.config.ProposalConfig.cut_height; top: the band's max_height."""
    return in_workspace & ~inliers & (heights > floor) & (heights <= top)


def drop_cut_objects(objects: list[np.ndarray], extents: list[np.ndarray], top: float,
                     leaf: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The objects (voxel index arrays) and their table-frame extents (metres; [2] the height) without those
    reaching within one voxel `leaf` of the band's `top` (metres above the plane): the band cuts them, so they
    are the lower part of something taller (a robot arm reaching in), not an object on the table."""
    whole = [k for k, e in enumerate(extents) if e[2] <= top - leaf]
    return [objects[k] for k in whole], [extents[k] for k in whole]
