"""Crop preparation shared by training, collection and inference: cut a pixel box, resize to the model input."""
from __future__ import annotations

import cv2
import numpy as np

PAPER_BORDER = 0.4  # the paper grows each tight box by 40 % before classification


def clamp_box(box, width: int, height: int) -> list[int]:
    """Round and clamp [u0, v0, u1, v1] (u1, v1 exclusive) to the image; may come back empty (u1 <= u0)."""
    u0, v0, u1, v1 = (int(round(float(c))) for c in box)
    return [max(0, min(u0, width)), max(0, min(v0, height)), max(0, min(u1, width)), max(0, min(v1, height))]


def resize(img: np.ndarray, size: int) -> np.ndarray:
    """Resize an HxWx3 uint8 image to size x size (area averaging when shrinking, bilinear when enlarging)."""
    h, w = img.shape[:2]
    interp = cv2.INTER_AREA if h >= size and w >= size else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def cut(color: np.ndarray, box) -> np.ndarray | None:
    """The pixels of ``box`` in ``color`` (a view), or None when the clamped box is empty."""
    h, w = color.shape[:2]
    u0, v0, u1, v1 = clamp_box(box, w, h)
    if u1 <= u0 or v1 <= v0:
        return None
    return color[v0:v1, u0:u1]


def batch(color: np.ndarray, boxes, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Stack the crops of ``boxes`` as float32 (N, size, size, 3) raw RGB; also return which boxes were non-empty."""
    out = np.zeros((len(boxes), size, size, 3), np.float32)
    valid = np.zeros(len(boxes), bool)
    for i, box in enumerate(boxes):
        c = cut(color, box)
        if c is not None:
            out[i] = resize(c, size)
            valid[i] = True
    return out, valid
