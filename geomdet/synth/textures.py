"""Procedural textures (tables, floor, wall) and the environment's surfaces with their tints and placement."""
from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np

from .errors import SynthError

TABLE_TEXTURES = ("light_wood", "dark_wood", "white_cloth", "plain")

def periodic_noise(rng: np.random.Generator, size: int, scale: tuple[float, float]) -> np.ndarray:
    """Tileable smooth noise (size, size), zero mean, unit std; ``scale`` = feature size (pixels) along u, v."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    spec = np.fft.rfft2(white) * np.exp(-((fx * scale[0]) ** 2 + (fy * scale[1]) ** 2) * 2 * np.pi ** 2)
    out = np.fft.irfft2(spec, s=(size, size))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _mix(a, b, w):
    return np.asarray(a, np.float32) * (1 - w[..., None]) + np.asarray(b, np.float32) * w[..., None]


def make_texture(kind: str, rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A tileable sRGB uint8 texture of ``kind`` (table: light_wood, dark_wood, white_cloth, plain; room: parquet,
    carpet, wall). ``plain`` and ``wall`` are near-white so that a tint gives their colour."""
    n = np.arange(size, dtype=np.float32) / size
    u, v = np.meshgrid(n, n)
    if kind in ("light_wood", "dark_wood", "parquet"):
        light = kind == "light_wood"
        rings = rng.integers(6, 14)
        wander = periodic_noise(rng, size, (size / 2.5, size / 6)) * rng.uniform(0.8, 1.6)
        phase = (rings * v + wander + 0.15 * periodic_noise(rng, size, (size / 10, size / 30))) % 1.0
        late = np.clip((phase - 0.55) / 0.45, 0, 1) ** 2
        fibres = periodic_noise(rng, size, (size / 3, 1.2))
        patches = periodic_noise(rng, size, (size / 4, size / 4))
        w = np.clip(0.65 - 0.45 * late + 0.08 * fibres + 0.12 * patches, 0, 1)
        lo, hi = ([170, 125, 82], [236, 206, 162]) if light else ([52, 30, 18], [120, 76, 44])
        img = _mix(lo, hi, w)
        if kind == "parquet":
            planks = 8
            row = np.floor(v * planks).astype(int)
            img *= (0.85 + 0.3 * rng.random(planks))[row][..., None]
            seam = (np.abs((v * planks) % 1.0 - 0.5) > 0.48) | (np.abs(((u + 0.37 * row) * 2) % 1.0 - 0.5) > 0.495)
            img[seam] *= 0.45
    elif kind == "white_cloth":
        threads = rng.integers(110, 170)
        weave = np.sin(2 * np.pi * threads * u) * np.sin(2 * np.pi * threads * v)
        folds = periodic_noise(rng, size, (size / 5, size / 5))
        img = np.full((size, size, 3), [238, 236, 230], np.float32)
        img *= (1 + 0.04 * weave + 0.03 * folds)[..., None]
    elif kind == "carpet":
        fuzz = periodic_noise(rng, size, (1.2, 1.2))
        blotch = periodic_noise(rng, size, (size / 6, size / 6))
        base = np.array([110, 110, 112]) * rng.uniform(0.6, 1.2)
        img = base * (1 + 0.18 * fuzz + 0.06 * blotch)[..., None]
    elif kind in ("plain", "wall"):
        img = np.full((size, size, 3), 240, np.float32)
        img *= (1 + 0.02 * periodic_noise(rng, size, (size / 6, size / 6)) +
                0.01 * periodic_noise(rng, size, (1.0, 1.0)))[..., None]
    else:
        raise SynthError(f"unknown texture kind {kind!r}; table textures: {', '.join(TABLE_TEXTURES)}")
    return np.clip(img, 0, 255).astype(np.uint8)


class TextureBank:
    """Procedural textures, a few variants per kind, made on first use and kept (seeded: the same for every run)."""

    def __init__(self, variants: int = 3, size: int = 512, seed: int = 7):
        self.variants, self.size, self.seed = int(variants), int(size), int(seed)
        self._cache: dict[tuple[str, int], np.ndarray] = {}

    def get(self, kind: str, variant: int) -> np.ndarray:
        key = (kind, int(variant) % self.variants)
        if key not in self._cache:
            rng = np.random.default_rng([self.seed, key[1], sum(map(ord, kind))])
            self._cache[key] = make_texture(kind, rng, self.size)
        return self._cache[key]

@dataclass(frozen=True)
class Surface:
    """An environment surface: texture (kind, variant), linear RGB tint, and ``uv`` (2, 4): world point -> uv."""

    texture: tuple[str, int]
    tint: np.ndarray
    uv: np.ndarray

def _uv_matrix(axis_u, axis_v, tile: float, angle: float, offset) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    au, av = np.asarray(axis_u, float), np.asarray(axis_v, float)
    M = np.zeros((2, 4))
    M[0, :3] = (c * au + s * av) / tile
    M[1, :3] = (-s * au + c * av) / tile
    M[:, 3] = offset
    return M


def _muted_color(rng: np.random.Generator, value: tuple[float, float] = (0.35, 0.95), saturation: float = 0.45):
    """A furniture-like sRGB colour (0-255): any hue, limited saturation, value in the given range."""
    rgb = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.03, saturation), rng.uniform(*value))
    return np.array(rgb) * 255


def _srgb_to_linear(c) -> np.ndarray:
    return (np.asarray(c, np.float64) / 255.0) ** 2.2


def surfaces_for(rng: np.random.Generator, table: str) -> tuple[Surface, ...]:
    """Textures of the environment's surfaces, in the order of geomdet.synth.placement._environment: table top (kind ``table``), table edge,
    legs, floor, wall; each with a random tint and texture placement."""
    white = _srgb_to_linear(240)
    if table == "plain":
        tint = _srgb_to_linear(_muted_color(rng)) / white
    elif table == "white_cloth":
        tint = np.clip(1 + rng.normal(0, 0.03, 3), 0.9, 1.05)
    else:
        tint = np.clip(rng.uniform(0.8, 1.15) + rng.normal(0, 0.03, 3), 0.6, 1.3)
    grain = rng.normal(0, 0.05) + (0 if rng.random() < 0.8 else np.pi / 2)
    top = Surface((table, int(rng.integers(3))), tint,
                  _uv_matrix([1, 0, 0], [0, 1, 0], rng.uniform(0.5, 1.0), grain, rng.random(2)))
    edge = Surface((table, 0), tint * 0.8, _uv_matrix([0.7, 0.7, 0], [0, 0, 1], 0.8, 0.0, rng.random(2)))
    legs = Surface(("plain", 0), _srgb_to_linear(_muted_color(rng, (0.2, 0.7))) / white,
                   _uv_matrix([1, 0, 0], [0, 0, 1], 1.0, 0, (0, 0)))
    floor_tint = np.clip(rng.uniform(0.7, 1.2) + rng.normal(0, 0.04, 3), 0.4, 1.5)
    floor = Surface((str(rng.choice(["parquet", "carpet", "dark_wood"])), int(rng.integers(3))), floor_tint,
                    _uv_matrix([1, 0, 0], [0, 1, 0], rng.uniform(0.8, 1.6), rng.uniform(0, np.pi), rng.random(2)))
    wall = Surface(("wall", int(rng.integers(3))), _srgb_to_linear(_muted_color(rng, (0.7, 0.97), 0.25)) / white,
                   _uv_matrix([1, 0, 0], [0, 0, 1], 2.0, 0, (0, 0)))
    return (top, edge, legs, floor, wall)
