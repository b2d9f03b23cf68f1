"""Numpy arrays handed to Warp kernels: aliased on the CPU (no copy, no allocation), copied to a GPU."""
from __future__ import annotations

import numpy as np
import warp as wp


def to_warp(a: np.ndarray, dtype, device: str) -> wp.array:
    """A Warp array of `dtype` holding `a`: a view of its memory on the CPU, a copy on a CUDA device. Kernels
    must not write to a view of an array the caller still uses."""
    return wp.array(a, dtype=dtype, device=device, copy=wp.get_device(device).is_cuda)


def mask_to_warp(mask: np.ndarray, device: str) -> wp.array:
    """A boolean (or integer) mask as the int32 array the kernels take (non-zero = set)."""
    return to_warp(np.ascontiguousarray(mask, dtype=np.int32), wp.int32, device)


def index_to_warp(index: np.ndarray, device: str) -> wp.array:
    """Integer indices (e.g. from np.flatnonzero) as the int32 array the kernels launch over."""
    return to_warp(np.ascontiguousarray(index, dtype=np.int32), wp.int32, device)
