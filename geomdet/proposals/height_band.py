"""Stage 4: what stands on the table: the voxels in the height band above the support plane, off its inliers."""
from __future__ import annotations

import numpy as np


def height_band(heights: np.ndarray, in_workspace: np.ndarray, inliers: np.ndarray, floor: float,
                top: float) -> np.ndarray:
    """Mask of the voxels to cluster: in the workspace, not the plane's inliers, and with `heights` (metres above
    the plane) in (floor, top]. floor: geomdet.config.ProposalConfig.cut_height; top: the band's max_height."""
    return in_workspace & ~inliers & (heights > floor) & (heights <= top)
