"""Training augmentations on uint8 NHWC batches: the paper's geometric set plus colour jitter, and (``CAMERA``)
the ways a real camera's crops differ from rendered ones: white balance, exposure, sensor noise, blur or
sharpening, resolution and JPEG artefacts."""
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

    Camera effects (all off by default; see ``CAMERA``): white_balance: max relative gain change per colour
    channel; gamma: max relative change of the exposure curve's exponent; noise: max standard deviation of
    Gaussian sensor noise (0..255 units); blur: probability of a Gaussian blur of sigma up to ``blur_sigma``
    pixels (defocus, motion) and sharpen: probability of an unsharp mask (real crops are sharper than renders);
    lowres: probability of shrinking the crop up to ``lowres_factor`` times and back (a far object's few pixels);
    jpeg: probability of JPEG compression at a quality in ``jpeg_quality``.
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
    white_balance: float = 0.0
    gamma: float = 0.0
    noise: float = 0.0
    blur: float = 0.0
    blur_sigma: float = 1.5
    sharpen: float = 0.0
    lowres: float = 0.0
    lowres_factor: float = 2.5
    jpeg: float = 0.0
    jpeg_quality: tuple[int, int] = (30, 90)


CAMERA = AugmentConfig(brightness=0.35, contrast=0.35, saturation=0.35, white_balance=0.12, gamma=0.3, noise=6.0,
                       blur=0.15, sharpen=0.4, lowres=0.15, jpeg=0.4)
"""The paper's set plus real-camera effects, sized by the real-vs-rendered measurements in docs/recognition.md."""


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


def _camera(rng: np.random.Generator, x: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """Camera effects on a float32 HxWx3 0..255 image (see AugmentConfig)."""
    size = x.shape[0]
    if cfg.white_balance > 0:
        x = x * rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, 3).astype(np.float32)
    if cfg.gamma > 0:
        x = 255.0 * (np.clip(x, 0, 255) / 255.0) ** rng.uniform(1 - cfg.gamma, 1 + cfg.gamma)
    if cfg.lowres > 0 and rng.random() < cfg.lowres:
        small = max(4, int(round(size / rng.uniform(1.0, cfg.lowres_factor))))
        x = cv2.resize(cv2.resize(x, (small, small), interpolation=cv2.INTER_AREA), (size, size),
                       interpolation=cv2.INTER_LINEAR)
    r = rng.random()
    if r < cfg.blur:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, cfg.blur_sigma))
    elif r < cfg.blur + cfg.sharpen:
        x = x + rng.uniform(0.3, 1.0) * (x - cv2.GaussianBlur(x, (0, 0), 1.0))
    if cfg.noise > 0:
        x = x + rng.normal(0.0, rng.uniform(0, cfg.noise), x.shape).astype(np.float32)
    x = np.clip(x, 0, 255)
    if cfg.jpeg > 0 and rng.random() < cfg.jpeg:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", x.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, q])
        x = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32)
    return x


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
        x = _colour(rng, warped, cfg)
        if cfg.white_balance or cfg.gamma or cfg.noise or cfg.blur or cfg.sharpen or cfg.lowres or cfg.jpeg:
            x = _camera(rng, x, cfg)
        out[i] = x
    return out


def real_background(crops: np.ndarray, boxes: np.ndarray, backgrounds: list[np.ndarray], rng: np.random.Generator,
                    p: float = 0.5) -> np.ndarray:
    """uint8 (N, S, S, 3) crops whose border (outside each tight box [u0, v0, u1, v1], pixels of the S x S crop)
    is, with probability p, replaced by a random patch of a real photograph (`backgrounds`: HxWx3 uint8 RGB,
    e.g. mOSD's table scenes, read at run time, never stored): rendered crops carry rendered tables around the
    object, real ones real tables and their clutter."""
    out = crops.copy()
    size = crops.shape[1]
    for i in np.flatnonzero(rng.random(len(crops)) < p):
        bg = backgrounds[int(rng.integers(len(backgrounds)))]
        h, w = bg.shape[:2]
        side = int(rng.uniform(0.25, 0.9) * min(h, w))
        y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        patch = cv2.resize(bg[y:y + side, x:x + side], (size, size), interpolation=cv2.INTER_AREA)
        u0, v0, u1, v1 = (int(round(float(c))) for c in np.clip(boxes[i], 0, size))
        patch[v0:v1, u0:u1] = crops[i, v0:v1, u0:u1]
        out[i] = patch
    return out
