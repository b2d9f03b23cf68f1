"""Training augmentations on uint8 NHWC batches: the paper's geometric set plus colour jitter."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Random per-image transforms (Keras ImageDataGenerator conventions, as in the paper).

    rotation: max rotation (degrees); shift: max width/height shift (fraction of the side); shear: max shear
    angle (degrees); zoom: max relative scale change; hflip / vflip: random horizontal / vertical flips;
    brightness, contrast, saturation: max relative change; hue: max hue shift (degrees); distractor:
    probability of pasting a strip of another crop of the batch (``distractor_width``: its width as a fraction
    of the side, min and max) along one edge, the way a neighbouring object intrudes into the crop border in
    cluttered scenes (not in the paper).
    """

    rotation: float = 20.0
    shift: float = 0.1
    shear: float = 10.0
    zoom: float = 0.1
    hflip: bool = True
    vflip: bool = False
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    hue: float = 8.0
    distractor: float = 0.3
    distractor_width: tuple[float, float] = (0.1, 0.3)


def _affine(rng: np.random.Generator, size: int, cfg: AugmentConfig) -> np.ndarray:
    c = (size - 1) / 2.0
    a = np.deg2rad(rng.uniform(-cfg.rotation, cfg.rotation))
    sh = np.tan(np.deg2rad(rng.uniform(-cfg.shear, cfg.shear)))
    z = rng.uniform(1 - cfg.zoom, 1 + cfg.zoom)
    fx = -1.0 if cfg.hflip and rng.random() < 0.5 else 1.0
    fy = -1.0 if cfg.vflip and rng.random() < 0.5 else 1.0
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    m = rot @ np.array([[1.0, sh], [0.0, 1.0]]) @ np.diag([fx * z, fy * z])
    t = np.array([c, c]) - m @ np.array([c, c]) + rng.uniform(-cfg.shift, cfg.shift, 2) * size
    return np.hstack([m, t[:, None]])


def _colour(rng: np.random.Generator, img: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    x = img.astype(np.float32)
    if cfg.hue > 0 or cfg.saturation > 0:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-cfg.hue, cfg.hue) * 256.0 / 360.0) % 256.0
        hsv[..., 1] *= rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
        x = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB_FULL).astype(np.float32)
    x = x * rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    mean = x.mean()
    x = (x - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
    return np.clip(x, 0, 255)


def _distract(rng: np.random.Generator, img: np.ndarray, other: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    size = img.shape[0]
    w = max(1, int(round(rng.uniform(*cfg.distractor_width) * size)))
    start = (size - w) // 2  # the other crop's centre, where its object is
    strip = other[:, start:start + w]
    side = int(rng.integers(4))
    out = img.copy()
    if side >= 2:
        out, strip = out.transpose(1, 0, 2), other[start:start + w].transpose(1, 0, 2)
    strip = np.roll(strip, int(rng.integers(-size // 4, size // 4 + 1)), axis=0)
    if side % 2 == 0:
        out[:, :w] = strip
    else:
        out[:, size - w:] = strip
    return np.ascontiguousarray(out.transpose(1, 0, 2) if side >= 2 else out)


def augment(images: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()) -> np.ndarray:
    """Randomly transform a uint8 (N, S, S, 3) batch; returns float32 raw RGB 0..255 of the same shape."""
    n, size = images.shape[0], images.shape[1]
    out = np.empty(images.shape, np.float32)
    for i in range(n):
        img = images[i]
        if n > 1 and rng.random() < cfg.distractor:
            img = _distract(rng, img, images[(i + 1 + int(rng.integers(n - 1))) % n], cfg)
        warped = cv2.warpAffine(img, _affine(rng, size, cfg), (size, size), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
        out[i] = _colour(rng, warped, cfg)
    return out
