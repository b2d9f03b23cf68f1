"""Textured meshes for synthetic scenes: OBJ loading, the YCB mesh library, plain occluder shapes.

A model's local frame: metres, z up, resting on z = 0, footprint centred on the z axis.
"""
from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import SynthError

UNKNOWN = "unknown"
OCCLUDER = "occluder"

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

def unit(v: np.ndarray) -> np.ndarray:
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
    face_n = unit(cross)
    if corner_normal is None:
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, f[:, k], cross)
        corner_normal = unit(vn)[f]
    surface = 0.5 * np.linalg.norm(cross, axis=1).sum()
    uv = np.asarray(corner_uv, dtype=np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    tex_side = max(texture.shape[:2])
    density = tex_side * math.sqrt(uv_area / surface) if surface > 0 and uv_area > 0 else 1.0
    return Model(name=name, label=label, vertices=v.astype(np.float32), triangles=f,
                 corner_uv=uv.astype(np.float32), corner_normal=unit(np.asarray(corner_normal)).astype(np.float32),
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
    beside_repo = Path(__file__).resolve().parents[3] / "shared" / "data" / "ycb"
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
    flat = unit(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))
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
