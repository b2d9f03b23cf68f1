"""Stage 2: the optional pass-through box (the workspace)."""
from __future__ import annotations

import numpy as np

from ..config import WorkspaceConfig


def workspace_mask(points: np.ndarray, cfg: WorkspaceConfig) -> np.ndarray:
    """Whether each of (N, 3) points (metres, depth-camera frame) lies in the workspace box (all, without one)."""
    if cfg.box is None:
        return np.ones(len(points), dtype=bool)
    lo, hi = np.asarray(cfg.box, dtype=np.float32)
    return np.all((points >= lo) & (points <= hi), axis=1)
