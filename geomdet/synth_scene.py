"""Synthetic tabletop scenes: textured meshes, procedural textures, object placement and camera poses.

World frame: metres, z up, floor at z = 0, the table centred on the origin with its long side along x; the
wall stands behind the table (+y), the camera looks at the table from the -y side. Camera poses are
``world_from_camera`` 4x4 matrices in OpenCV axes (x right, y down, z forward).
"""
from __future__ import annotations

import colorsys
import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .camera import Intrinsics

TABLE_TEXTURES = ("light_wood", "dark_wood", "white_cloth", "plain")
MOTIONS = ("none", "left-right", "high-low")
UNKNOWN = "unknown"
TOP_TRIANGLE = 0  # the environment's first triangle is on the table top (see _environment)
OCCLUDER = "occluder"


class SynthError(ValueError):
    """Bad synthesis input: missing mesh folder, unknown class, impossible configuration."""


# ---------------------------------------------------------------------------------------------------------------
# meshes


@dataclass(frozen=True, eq=False)
class Model:
    """A textured mesh in its local frame: z up, resting on z = 0, footprint centred on the z axis (metres).

    corner_uv (F, 3, 2): texture coordinates of each triangle corner (u right, v up, in [0, 1]);
    corner_normal (F, 3, 3): unit normals per corner; textures: sRGB uint8 RGB images, a mip pyramid
    (largest first); texel_density: texels of the largest level per metre of surface, to pick a mip level;
    centroid: centre of mass of the solid (surface centroid if the mesh is open); footprint (K, 2): convex hull
    of the vertices' xy, counter-clockwise; bounds (2, 3): axis-aligned box (min, max).
    """

    name: str
    label: str
    vertices: np.ndarray
    triangles: np.ndarray
    corner_uv: np.ndarray
    corner_normal: np.ndarray
    face_normal: np.ndarray
    textures: tuple
    texel_density: float
    centroid: np.ndarray
    footprint: np.ndarray

    bounds: np.ndarray

    @property
    def height(self) -> float:
        return float(self.bounds[1, 2])

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.bounds[0], self.bounds[1]


def parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None,
                                    np.ndarray | None, np.ndarray | None, str | None]:
    """Read a Wavefront OBJ: vertices (V, 3), triangles (F, 3), uvs (T, 2) and their per-corner indices (F, 3),
    normals (N, 3) and their per-corner indices (F, 3), and the material library name. Polygons are fanned."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    (v, nv), (vt, nvt), (vn, nvn), (f, nf) = (_obj_records(text, key) for key in ("v", "vt", "vn", "f"))
    mtllib = next((m.strip() for m in re.findall(r"^mtllib ([^\r\n]*)", text, re.M)), None)
    if not nv or not nf:
        raise SynthError(f"{path}: no vertices or faces")
    verts = _floats(v, nv, 3)
    uvs = _floats(vt, nvt, 2) if nvt else None
    normals = _floats(vn, nvn, 3) if nvn else None
    corners = _face_corners(f, nf)
    faces = _obj_index(corners[:, :, 0], nv)
    face_uv = _obj_index(corners[:, :, 1], nvt) if nvt and (corners[:, :, 1] != 0).all() else None
    face_n = _obj_index(corners[:, :, 2], nvn) if nvn and (corners[:, :, 2] != 0).all() else None
    return verts, faces, uvs, face_uv, normals, face_n, mtllib


def _obj_records(text: str, key: str) -> tuple[str, int]:
    """The contents of an OBJ's ``key ...`` lines, one a line (the key removed), and how many there are. Fast
    when those lines are consecutive, as OBJ writers emit them."""
    head = key + " "
    first = 0 if text.startswith(head) else text.find("\n" + head) + 1
    if first == 0 and not text.startswith(head):
        return "", 0
    end = text.find("\n", text.rfind("\n" + head) + 1)
    block = text[first:end if end >= 0 else len(text)]
    n = block.count("\n" + head) + 1
    if block.count("\n") + 1 == n:
        return block[len(head):].replace("\n" + head, "\n"), n
    rows = re.findall(rf"^{key} ([^\r\n]*)", text, re.M)
    return "\n".join(rows), len(rows)


def _floats(rows: str, n: int, k: int) -> np.ndarray:
    """The first k numbers of each of the n lines of ``rows`` (fast path when every line has exactly k)."""
    flat = _numbers(rows, np.float64)
    if flat.size == k * n:
        return flat.reshape(-1, k)
    return np.array([r.split()[:k] for r in rows.split("\n")], dtype=np.float64)


def _numbers(text: str, dtype) -> np.ndarray:
    """The whitespace-separated numbers of ``text`` up to the first that does not parse (C speed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # numpy's note that it stopped early
        return np.fromstring(text, dtype=dtype, sep=" ")


def _face_corners(rows: str, n: int) -> np.ndarray:
    """(F, 3, 3) 1-based (v, vt, vn) indices of the triangles of n face lines, 0 where absent; polygons are
    fanned."""
    if rows.count("/") == 6 * n and "//" not in rows:
        idx = _numbers(rows.replace("/", " "), np.int64)
        if idx.size == 9 * n:
            return idx.reshape(-1, 3, 3)
    tris = []
    for row in rows.split("\n"):
        cs = [(c.split("/") + ["", ""])[:3] for c in row.split()]
        cs = [[int(x) if x else 0 for x in c] for c in cs]
        tris += [(cs[0], cs[k], cs[k + 1]) for k in range(1, len(cs) - 1)]
    return np.array(tris, dtype=np.int64).reshape(-1, 3, 3)


def _obj_index(rows: np.ndarray, n: int) -> np.ndarray:
    idx = np.asarray(rows, dtype=np.int64)
    idx = np.where(idx < 0, idx + n, idx - 1)
    if idx.min() < 0 or idx.max() >= n:
        raise SynthError("OBJ face index out of range")
    return idx


def _map_kd(mtl: Path) -> str | None:
    if not mtl.is_file():
        return None
    for line in mtl.read_text(errors="replace").splitlines():
        parts = line.strip().split()
        if parts and parts[0] == "map_Kd" and len(parts) > 1:
            return parts[-1]
    return None


def read_texture(path: Path, size: int) -> np.ndarray:
    """Read an image as RGB uint8 with its longer side at most ``size`` (JPEGs are decoded at reduced scale)."""
    probe = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_8)
    if probe is None:
        raise SynthError(f"cannot read texture {path}")
    full = max(probe.shape[:2]) * 8
    flag = cv2.IMREAD_COLOR
    reduced = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
    for factor, f in reduced:
        if full // factor >= size:
            flag = f
            break
    img = probe if flag == cv2.IMREAD_REDUCED_COLOR_8 else cv2.imread(str(path), flag)
    if max(img.shape[:2]) > size:
        s = size / max(img.shape[:2])
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                         interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[:, :, ::-1])


def mip_pyramid(img: np.ndarray, smallest: int = 16) -> tuple:
    """Halve an image until its shorter side reaches ``smallest``; largest level first."""
    levels = [img]
    while min(levels[-1].shape[:2]) >= 2 * smallest:
        levels.append(cv2.resize(levels[-1], (levels[-1].shape[1] // 2, levels[-1].shape[0] // 2),
                                 interpolation=cv2.INTER_AREA))
    return tuple(levels)


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Convex hull (K, 2) of 2-D points, counter-clockwise."""
    hull = cv2.convexHull(np.asarray(points, dtype=np.float32).reshape(-1, 1, 2), clockwise=False)
    hull = hull.reshape(-1, 2).astype(np.float64)
    e1, e2 = hull[1] - hull[0], hull[2] - hull[0]
    return hull if e1[0] * e2[1] - e1[1] * e2[0] > 0 else hull[::-1].copy()


def solid_centroid(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Centre of mass of the solid a closed mesh bounds (signed tetrahedra); the area-weighted surface centroid
    when the mesh encloses (almost) no volume."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    total = vol.sum()
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if abs(total) > 1e-3 * area.sum() ** 1.5:
        return ((a + b + c) / 4.0 * vol[:, None]).sum(0) / total
    return ((a + b + c) / 3.0 * area[:, None]).sum(0) / area.sum()


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def build_model(name: str, label: str, vertices: np.ndarray, triangles: np.ndarray, corner_uv: np.ndarray,
                texture: np.ndarray, corner_normal: np.ndarray | None = None) -> Model:
    """Assemble a Model: re-centre (footprint centre on the z axis, base on z = 0), normals, mip levels."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    v = v - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    f = np.asarray(triangles, dtype=np.int32)
    a, b, c = (v[f[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    face_n = _unit(cross)
    if corner_normal is None:
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, f[:, k], cross)
        corner_normal = _unit(vn)[f]
    surface = 0.5 * np.linalg.norm(cross, axis=1).sum()
    uv = np.asarray(corner_uv, dtype=np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    tex_side = max(texture.shape[:2])
    density = tex_side * math.sqrt(uv_area / surface) if surface > 0 and uv_area > 0 else 1.0
    return Model(name=name, label=label, vertices=v.astype(np.float32), triangles=f,
                 corner_uv=uv.astype(np.float32), corner_normal=_unit(np.asarray(corner_normal)).astype(np.float32),
                 face_normal=face_n.astype(np.float32), textures=mip_pyramid(texture), texel_density=float(density),
                 centroid=solid_centroid(v, f), footprint=convex_hull_2d(v[:, :2]),
                 bounds=np.stack([v.min(0), v.max(0)]))


def load_model(folder: Path, label: str, texture_size: int = 1024) -> Model:
    """Load ``folder/textured.obj`` (or the folder's only OBJ) with its map_Kd texture."""
    objs = [folder / "textured.obj"] if (folder / "textured.obj").is_file() else sorted(folder.glob("*.obj"))
    if not objs:
        raise SynthError(f"no .obj mesh in {folder}")
    verts, faces, uvs, face_uv, normals, face_n, mtllib = parse_obj(objs[0])
    tex_name = _map_kd(folder / mtllib) if mtllib else None
    tex_path = folder / tex_name if tex_name else folder / "texture_map.jpg"
    if tex_path.is_file() and uvs is not None and face_uv is not None:
        texture = read_texture(tex_path, texture_size)
        corner_uv = uvs[face_uv]
    else:
        texture = np.full((4, 4, 3), 160, np.uint8)
        corner_uv = np.full((len(faces), 3, 2), 0.5)
    corner_n = normals[face_n] if normals is not None and face_n is not None else None
    return build_model(folder.name, label, verts, faces, corner_uv, texture, corner_n)


def read_classes(path: Path) -> dict[str, str]:
    """Mesh folder -> class from a CLASSES.md table (``| class | folder[, folder] | note |``)."""
    out = {}
    for line in path.read_text(errors="replace").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        header = cells[0] in ("class", "") or set(cells[0]) <= set("-: ")
        if not line.lstrip().startswith("|") or len(cells) < 2 or header:
            continue
        for folder in re.split(r"[,\s]+", cells[1]):
            if folder:
                out[folder] = cells[0]
    return out


def default_meshes_dir() -> Path:
    """``$GEOMDET_YCB``, else ``../shared/data/ycb`` beside the repository this package was loaded from, else
    ``../shared/data/ycb`` from the working directory (the repository's, when neither exists)."""
    env = os.environ.get("GEOMDET_YCB")
    if env:
        return Path(env)
    beside_repo = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ycb"
    from_cwd = Path.cwd().parent / "shared" / "data" / "ycb"
    return from_cwd if not beside_repo.is_dir() and from_cwd.is_dir() else beside_repo


class MeshLibrary:
    """The mesh folders under ``root`` (one textured OBJ each) and their classes, loaded on first use and kept.

    Classes come from ``root/CLASSES.md`` when present (folders it does not list are ``unknown``), otherwise
    each folder is its own class.
    """

    def __init__(self, root: str | Path | None = None, texture_size: int = 1024):
        root = Path(root) if root is not None else default_meshes_dir()
        if not root.is_dir():
            raise SynthError(f"mesh folder not found: {root} (pass --meshes DIR or set GEOMDET_YCB to the folder "
                             f"holding the YCB meshes, e.g. ../shared/data/ycb)")
        names = sorted(p.name for p in root.iterdir() if p.is_dir() and any(p.glob("*.obj")))
        if not names:
            raise SynthError(f"no mesh folders (sub-folders with an .obj) in {root}")
        if texture_size < 16:
            raise SynthError(f"texture_size must be at least 16 texels, got {texture_size}")
        classes = read_classes(root / "CLASSES.md") if (root / "CLASSES.md").is_file() else None
        self.root = root
        self.texture_size = int(texture_size)
        self.names = tuple(names)
        self._label = {n: (classes.get(n, UNKNOWN) if classes is not None else n) for n in names}
        self._models: dict[str, Model] = {}

    def __getstate__(self) -> dict:
        """Pickle without the loaded models (a worker process loads its own)."""
        return {**self.__dict__, "_models": {}}

    def label_of(self, name: str) -> str:
        return self._label[self._check(name)]

    @property
    def labels(self) -> tuple[str, ...]:
        """Known classes (``unknown`` excluded), sorted."""
        return tuple(sorted({v for v in self._label.values() if v != UNKNOWN}))

    def names_for(self, label: str) -> tuple[str, ...]:
        """Mesh folders of a class (or the folder itself when ``label`` names a folder)."""
        if label in self._label:
            return (label,)
        names = tuple(n for n in self.names if self._label[n] == label)
        if not names:
            raise SynthError(f"unknown class or mesh {label!r}; classes: {', '.join(self.labels)}; "
                             f"meshes: {', '.join(self.names)}")
        return names

    def get(self, name: str) -> Model:
        """The model of mesh folder ``name`` (loaded once, then cached)."""
        if name not in self._models:
            self._models[name] = load_model(self.root / self._check(name), self._label[name], self.texture_size)
        return self._models[name]

    def _check(self, name: str) -> str:
        if name not in self._label:
            raise SynthError(f"no mesh {name!r} in {self.root}; meshes: {', '.join(self.names)}")
        return name


def box_model(name: str, size: tuple[float, float, float], color: tuple[int, int, int]) -> Model:
    """A plain-coloured box standing on z = 0 (occluders)."""
    sx, sy, sz = size[0] / 2, size[1] / 2, size[2]
    v = np.array([[x, y, z] for z in (0.0, sz) for y in (-sy, sy) for x in (-sx, sx)])
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    flat = _unit(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))
    return _plain_model(name, v, f, color, corner_normal=np.repeat(flat[:, None], 3, axis=1))


def cylinder_model(name: str, radius: float, height: float, color: tuple[int, int, int], segments: int = 32) -> Model:
    """A plain-coloured upright cylinder standing on z = 0 (occluders), smooth-shaded sides."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    v = np.concatenate([np.c_[ring, np.zeros(segments)], np.c_[ring, np.full(segments, height)],
                        [[0, 0, 0], [0, 0, height]]])
    n = segments
    tris, normals = [], []
    for i in range(n):
        j = (i + 1) % n
        side = [np.r_[ring[i] / radius, 0], np.r_[ring[j] / radius, 0]]
        tris += [(i, j, n + j), (i, n + j, n + i)]
        normals += [[side[0], side[1], side[1]], [side[0], side[1], side[0]]]
        tris += [(2 * n, j, i), (2 * n + 1, n + i, n + j)]
        normals += [[[0, 0, -1]] * 3, [[0, 0, 1]] * 3]
    return _plain_model(name, v, np.array(tris), color, corner_normal=np.array(normals, dtype=np.float64))


def _plain_model(name, v, f, color, corner_normal) -> Model:
    tex = np.empty((16, 16, 3), np.uint8)
    tex[:] = color
    return build_model(name, OCCLUDER, v, f, np.full((len(f), 3, 2), 0.5), tex, corner_normal)


# ---------------------------------------------------------------------------------------------------------------
# procedural textures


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


# ---------------------------------------------------------------------------------------------------------------
# scenes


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


@dataclass(frozen=True)
class ViewConfig:
    """Where the camera stands: distance to the look-at point on the table (m), look-down angle below the horizon
    (deg), azimuth jitter around facing the wall (deg), roll jitter (deg); motion path and its sweep (deg)."""

    distance: tuple[float, float] = (0.5, 1.2)
    elevation: tuple[float, float] = (30.0, 70.0)
    azimuth: float = 35.0
    roll: float = 3.0
    motion: str = "none"
    sweep: float = 25.0

    def __post_init__(self):
        if self.motion not in MOTIONS:
            raise SynthError(f"unknown motion {self.motion!r}; choose from {', '.join(MOTIONS)}")
        if not (0.1 <= self.distance[0] <= self.distance[1]) or not (0 < self.elevation[0] <= self.elevation[1] <= 90):
            raise SynthError(f"bad camera ranges: distance {self.distance} m, elevation {self.elevation} deg")


@dataclass(frozen=True)
class Surface:
    """An environment surface: texture (kind, variant), linear RGB tint, and ``uv`` (2, 4): world point -> uv."""

    texture: tuple[str, int]
    tint: np.ndarray
    uv: np.ndarray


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


def look_at(eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """world_from_camera (OpenCV axes) for a camera at ``eye`` looking at ``target``, z up, rolled about its axis."""
    z = _unit(np.asarray(target, float) - np.asarray(eye, float))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = _unit(x if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0]))
    y = np.cross(z, x)
    r = math.radians(roll_deg)
    x, y = math.cos(r) * x + math.sin(r) * y, -math.sin(r) * x + math.cos(r) * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def orbit_pose(target: np.ndarray, distance: float, elevation: float, azimuth: float, roll: float) -> np.ndarray:
    """Camera ``distance`` m from ``target``, looking down ``elevation`` deg, facing +y turned by ``azimuth`` deg."""
    e, a = math.radians(elevation), math.radians(azimuth)
    fwd = np.array([math.sin(a), math.cos(a), 0.0])
    eye = np.asarray(target, float) - distance * math.cos(e) * fwd + np.array([0, 0, distance * math.sin(e)])
    return look_at(eye, target, roll)


def camera_path(scene: Scene, cfg: ViewConfig, frames: int) -> list[np.ndarray]:
    """world_from_camera poses of a sequence: still, sweeping left-right (azimuth) or high-low (elevation)."""
    d, e, a, r = scene.view
    if cfg.motion == "none" or frames <= 1:
        return [orbit_pose(scene.target, d, e, a, r)] * max(1, frames)
    s = np.linspace(-1.0, 1.0, frames)
    if cfg.motion == "left-right":
        return [orbit_pose(scene.target, d, e, a + cfg.sweep * k, r) for k in s]
    lo, hi = cfg.elevation
    return [orbit_pose(scene.target, d, float(x), a, r) for x in np.linspace(hi, lo, frames)]


def _polygon(model: Model, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return model.footprint @ np.array([[c, s], [-s, c]]) + [x, y]


def _separation(p: np.ndarray, q: np.ndarray) -> float:
    """Largest gap between the projections of two convex polygons on their edge normals (<= 0: they overlap);
    a lower bound on their distance."""
    best = -np.inf
    for poly in (p, q):
        e = np.roll(poly, -1, axis=0) - poly
        n = _unit(np.stack([e[:, 1], -e[:, 0]], 1))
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
        n = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        n *= np.sign(np.einsum("ij,ij->i", n, tri.mean(1) - np.asarray(inside)))[:, None]
        vs.append(v)
        fs.append(f + base)
        ss.append(np.full(len(f), surface))
        ns.append(n)
        base += len(v)
    return (np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32),
            np.concatenate(ss).astype(np.int32), np.concatenate(ns).astype(np.float32))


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


def _surfaces(rng: np.random.Generator, table: str) -> tuple[Surface, ...]:
    """Textures of the environment's surfaces, in _environment's order: table top (kind ``table``), table edge,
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


def sample_scene(library: MeshLibrary, rng: np.random.Generator, cfg: SceneConfig, view: ViewConfig,
                 intrinsics: Intrinsics, names: list[str] | None = None) -> Scene:
    """Draw a scene: table, floor, wall, light, camera view, occluders and objects.

    ``names`` fixes the mesh folders to place (in order); otherwise the count comes from ``cfg.objects`` and the
    meshes from ``cfg.labels``. Objects that find no room on the table are left out.
    """
    tw, td = rng.uniform(*cfg.table_width), rng.uniform(*cfg.table_depth)
    th = rng.uniform(*cfg.table_height)
    kind = str(rng.choice(cfg.table_textures))
    surfaces = _surfaces(rng, kind)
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
