"""Synthetic tabletop scenes: the table, floor and wall, occluders and objects placed on the table, the light.

World frame: metres, z up, floor at z = 0, the table centred on the origin with its long side along x; the
wall stands behind the table (+y), the camera looks at the table from the -y side.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from .camera_paths import ViewConfig
from .errors import SynthError
from .meshes import UNKNOWN, MeshLibrary, Model, box_model, cylinder_model, unit
from .textures import TABLE_TEXTURES, Surface, surfaces_for

TOP_TRIANGLE = 0  # the environment's first triangle is on the table top (see _environment)

@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn. Lengths in metres.

    objects: inclusive range of object counts; labels: classes (or mesh folders) to draw from, None = all
    meshes (``unknown`` ones included when include_unknown); min_gap: clearance between object footprints;
    touching: pack objects against each other instead (clutter); occluder_prob: chance of 1-2 plain boxes or
    cylinders between the camera and the objects; spread: fraction of the camera's view of the table that
    objects are placed in (1 fills it, small values keep them near the image centre); table_textures: kinds to
    draw the table top from; table_width, table_depth, table_height: ranges of the table's size and height;
    table_margin: strip along the table's edge that objects keep off.
    """

    objects: tuple[int, int] = (1, 8)
    labels: tuple[str, ...] | None = None
    include_unknown: bool = True
    min_gap: float = 0.03
    touching: bool = False
    occluder_prob: float = 0.0
    spread: float = 1.0
    table_textures: tuple[str, ...] = TABLE_TEXTURES
    table_width: tuple[float, float] = (0.9, 2.4)
    table_depth: tuple[float, float] = (0.7, 1.4)
    table_height: tuple[float, float] = (0.70, 0.80)
    table_margin: float = 0.03

    def __post_init__(self):
        lo, hi = self.objects
        if not (0 <= lo <= hi <= 20):
            raise SynthError(f"objects must be a range 0 <= lo <= hi <= 20, got {lo}-{hi}")
        bad = [t for t in self.table_textures if t not in TABLE_TEXTURES]
        if bad or not self.table_textures:
            raise SynthError(f"unknown table texture(s) {', '.join(bad) or '(none given)'}; "
                             f"choose from {', '.join(TABLE_TEXTURES)}")
        if self.min_gap < 0 or not 0 <= self.occluder_prob <= 1 or not 0 < self.spread <= 1:
            raise SynthError("min_gap must be >= 0 metres, occluder_prob in [0, 1] and spread in (0, 1]")

@dataclass(frozen=True, eq=False)
class Placed:
    """An object in a scene: ground-truth id (>= 1, its mask value), its model and ``pose`` (world_from_local)."""

    id: int
    model: Model
    pose: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything a frame renders. env_*: static triangles (table, legs, floor, wall) with a surface index and an
    outward unit normal each; view: the base camera (distance m, elevation deg, azimuth deg, roll deg) about
    ``target``; light: a point light (position m, linear RGB colour) plus ``ambient`` (fraction of white)."""

    objects: tuple[Placed, ...]
    env_vertices: np.ndarray
    env_triangles: np.ndarray
    env_surface: np.ndarray
    env_normal: np.ndarray
    surfaces: tuple[Surface, ...]
    table_height: float
    table_size: tuple[float, float]
    target: np.ndarray
    view: tuple[float, float, float, float]
    light_pos: np.ndarray
    light_color: np.ndarray
    ambient: float
    table_texture: str = ""

def _polygon(model: Model, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return model.footprint @ np.array([[c, s], [-s, c]]) + [x, y]


def _separation(p: np.ndarray, q: np.ndarray) -> float:
    """Largest gap between the projections of two convex polygons on their edge normals (<= 0: they overlap);
    a lower bound on their distance."""
    best = -np.inf
    for poly in (p, q):
        e = np.roll(poly, -1, axis=0) - poly
        n = unit(np.stack([e[:, 1], -e[:, 0]], 1))
        pp, qq = p @ n.T, q @ n.T
        gap = np.maximum(qq.min(0) - pp.max(0), pp.min(0) - qq.max(0))
        best = max(best, float(gap.max()))
    return best


def _inside(poly: np.ndarray, rect: tuple[float, float, float, float]) -> bool:
    return bool(np.all(poly[:, 0] >= rect[0]) and np.all(poly[:, 0] <= rect[2]) and
                np.all(poly[:, 1] >= rect[1]) and np.all(poly[:, 1] <= rect[3]))


def _pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def place_footprints(models: list[Model], rng: np.random.Generator, rect: tuple[float, float, float, float],
                     centre: np.ndarray, axes: np.ndarray, half: tuple[float, float], gap: float, touching: bool,
                     fixed: list[np.ndarray] = (), tries: int = 300) -> list[tuple[float, float, float]]:
    """Draw (x, y, yaw) for each model so its footprint lies in ``rect`` and clears ``fixed`` and earlier
    footprints by ``gap`` (or, when ``touching``, rests against an earlier one). Positions are drawn in the
    camera-aligned workspace ``centre + axes @ [a, b]``, |a| <= half[0], |b| <= half[1]. Models that find no
    room are dropped (their slot is None)."""
    polys = list(fixed)
    out: list = []
    for m in models:
        found = None
        for attempt in range(tries):
            yaw = rng.uniform(-np.pi, np.pi)
            if touching and len(polys) > len(fixed) and attempt < tries // 2:
                found = _touching_spot(m, rng, polys, len(fixed), yaw, rect)
                if found is not None:
                    break
                continue
            a, b = rng.uniform(-half[0], half[0]), rng.uniform(-half[1], half[1])
            x, y = centre + axes @ [a, b]
            poly = _polygon(m, x, y, yaw)
            if _inside(poly, rect) and all(_separation(poly, q) >= gap for q in polys):
                found = (x, y, yaw)
                break
        if found is not None:
            polys.append(_polygon(m, *found))
        out.append(found)
    return out


def _touching_spot(m: Model, rng, polys, n_fixed, yaw, rect, contact: float = 0.002):
    """Slide a footprint toward a random earlier one until it touches (within ``contact`` metres)."""
    anchor = polys[rng.integers(n_fixed, len(polys))]
    centre = anchor.mean(0)
    direction = rng.uniform(-np.pi, np.pi)
    u = np.array([math.cos(direction), math.sin(direction)])
    lo, hi = 0.0, 1.0
    if _separation(_polygon(m, *(centre + hi * u), yaw), anchor) < 0:
        return None
    for _ in range(20):
        mid = (lo + hi) / 2
        if _separation(_polygon(m, *(centre + mid * u), yaw), anchor) < contact / 2:
            lo = mid
        else:
            hi = mid
    x, y = centre + hi * u
    poly = _polygon(m, x, y, yaw)
    if _inside(poly, rect) and all(_separation(poly, q) >= 0 for q in polys):
        return (x, y, yaw)
    return None


def _box_triangles(lo, hi, top: bool = True) -> tuple[np.ndarray, np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)])
    quads = [(0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)] + ([(4, 5, 7, 6)] if top else [])
    return v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


def _environment(tw: float, td: float, th: float, wall_y: float, thick: float = 0.03, leg: float = 0.05):
    """Table (top, edge band, four legs), floor and wall as triangles with surface indices (0 top, 1 edge, 2 legs,
    3 floor, 4 wall) and unit normals pointing out of the solids (toward any camera above the table). The top
    comes first (triangles 0 and 1, TOP_TRIANGLE)."""
    big = 8.0
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    parts = [(np.array([[-tw / 2, -td / 2, th], [tw / 2, -td / 2, th], [tw / 2, td / 2, th], [-tw / 2, td / 2, th]]),
              quad, 0, (0, 0, th - 1)),
             (*_box_triangles((-tw / 2, -td / 2, th - thick), (tw / 2, td / 2, th), top=False), 1, (0, 0, th))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (tw / 2 - 0.06), sy * (td / 2 - 0.06)
            parts.append((*_box_triangles((cx - leg / 2, cy - leg / 2, 0), (cx + leg / 2, cy + leg / 2, th - thick),
                                          top=False), 2, (cx, cy, th / 2)))
    parts.append((np.array([[-big, -big, 0], [big, -big, 0], [big, wall_y, 0], [-big, wall_y, 0]]), quad, 3,
                  (0, 0, -1)))
    parts.append((np.array([[-big, wall_y, 0], [big, wall_y, 0], [big, wall_y, 3.0], [-big, wall_y, 3.0]]), quad, 4,
                  (0, wall_y + 1, 1)))
    vs, fs, ss, ns, base = [], [], [], [], 0
    for v, f, surface, inside in parts:
        tri = v[f]
        n = unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        n *= np.sign(np.einsum("ij,ij->i", n, tri.mean(1) - np.asarray(inside)))[:, None]
        vs.append(v)
        fs.append(f + base)
        ss.append(np.full(len(f), surface))
        ns.append(n)
        base += len(v)
    return (np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32),
            np.concatenate(ss).astype(np.int32), np.concatenate(ns).astype(np.float32))

def sample_scene(library: MeshLibrary, rng: np.random.Generator, cfg: SceneConfig, view: ViewConfig,
                 intrinsics: Intrinsics, names: list[str] | None = None) -> Scene:
    """Draw a scene: table, floor, wall, light, camera view, occluders and objects.

    ``names`` fixes the mesh folders to place (in order); otherwise the count comes from ``cfg.objects`` and the
    meshes from ``cfg.labels``. Objects that find no room on the table are left out.
    """
    tw, td = rng.uniform(*cfg.table_width), rng.uniform(*cfg.table_depth)
    th = rng.uniform(*cfg.table_height)
    kind = str(rng.choice(cfg.table_textures))
    surfaces = surfaces_for(rng, kind)
    env_v, env_f, env_s, env_n = _environment(tw, td, th, td / 2 + rng.uniform(0.05, 1.0))

    distance = rng.uniform(*view.distance)
    elevation = rng.uniform(*view.elevation)
    azimuth = rng.uniform(-view.azimuth, view.azimuth)
    roll = rng.uniform(-view.roll, view.roll)
    tan_x = intrinsics.width / 2 / intrinsics.fx
    tan_y = intrinsics.height / 2 / intrinsics.fy
    half_lat = 0.55 * distance * tan_x
    half_fwd = min(0.55 * distance * tan_y / math.sin(math.radians(elevation)), 1.5 * half_lat)
    m = cfg.table_margin
    rect = (-tw / 2 + m, -td / 2 + m, tw / 2 - m, td / 2 - m)
    tx = rng.uniform(rect[0] + min(half_lat, tw / 2 - m) * 0.5, rect[2] - min(half_lat, tw / 2 - m) * 0.5)
    ty = rng.uniform(rect[1] + min(half_fwd, td / 2 - m) * 0.6, rect[3] - min(half_fwd, td / 2 - m) * 0.6)
    a = math.radians(azimuth)
    fwd = np.array([math.sin(a), math.cos(a)])
    lat = np.array([fwd[1], -fwd[0]])
    axes = np.stack([lat, fwd], 1)
    centre = np.array([tx, ty])

    placed: list[Placed] = []
    fixed_polys = []
    if rng.random() < cfg.occluder_prob:
        for k in range(int(rng.integers(1, 3))):
            color = tuple(int(c) for c in rng.integers(20, 235, 3))
            h = rng.uniform(0.10, 0.28)
            occ = (box_model(f"occluder{k}", (rng.uniform(.04, .12), rng.uniform(.03, .10), h), color)
                   if rng.random() < 0.6 else cylinder_model(f"occluder{k}", rng.uniform(.02, .05), h, color))
            spot = place_footprints([occ], rng, rect, centre - fwd * half_fwd * 0.5, axes,
                                    (half_lat * 0.6, half_fwd * 0.15), cfg.min_gap, False, fixed_polys, tries=60)[0]
            if spot is not None:
                fixed_polys.append(_polygon(occ, *spot))
                placed.append(Placed(len(placed) + 1, occ, _pose(spot[0], spot[1], th, spot[2])))

    if names is None:
        pool = ([n for lab in cfg.labels for n in library.names_for(lab)] if cfg.labels else
                [n for n in library.names if cfg.include_unknown or library.label_of(n) != UNKNOWN])
        if not pool:
            raise SynthError("no meshes to draw objects from (check --labels)")
        count = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
        names = list(rng.choice(pool, size=count, replace=count > len(pool)))
    models = [library.get(str(n)) for n in names]
    spots = place_footprints(models, rng, rect, centre + fwd * (0.2 * half_fwd * cfg.spread), axes,
                             (half_lat * cfg.spread, 0.8 * half_fwd * cfg.spread), cfg.min_gap, cfg.touching,
                             fixed_polys)
    for model, spot in zip(models, spots):
        if spot is not None:
            placed.append(Placed(len(placed) + 1, model, _pose(spot[0], spot[1], th, spot[2])))

    light_pos = np.array([tx + rng.uniform(-1.0, 1.0), ty + rng.uniform(-1.0, 0.8), th + rng.uniform(0.8, 2.0)])
    warmth = rng.uniform(-1, 1)
    light_color = np.array([1 + 0.08 * warmth, 1.0, 1 - 0.1 * warmth]) * rng.uniform(0.75, 1.05)
    return Scene(objects=tuple(placed), env_vertices=env_v, env_triangles=env_f, env_surface=env_s, env_normal=env_n,
                 surfaces=surfaces, table_height=float(th), table_size=(float(tw), float(td)),
                 target=np.array([tx, ty, th + 0.03]), view=(distance, elevation, azimuth, roll),
                 light_pos=light_pos, light_color=light_color, ambient=float(rng.uniform(0.25, 0.45)),
                 table_texture=kind)
