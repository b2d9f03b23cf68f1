"""YCB meshes as PyBullet bodies: convex decomposition for collision (pybullet.vhacd, cached), the textured mesh
for rendering, mass from the solid volume.

The decomposition of each mesh is written once to a cache folder (``$GEOMDET_CACHE`` or ``~/.cache/geomdet``,
sub-folder ``vhacd``), never into the repository, keyed by the mesh file's size and modification time.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geomdet.synth.meshes import parse_obj, read_classes, solid_centroid

DENSITY = 400.0
"""kg per cubic metre of the meshes' solid volume (light packaging and fruit; keeps masses 0.05-1 kg)."""


class SimError(ValueError):
    """The simulation cannot be set up as asked (missing meshes, unknown class, bad option)."""


def cache_dir() -> Path:
    """Where decompositions are cached: ``$GEOMDET_CACHE/vhacd`` or ``~/.cache/geomdet/vhacd``."""
    root = os.environ.get("GEOMDET_CACHE") or Path.home() / ".cache" / "geomdet"
    return Path(root) / "vhacd"


@dataclass(frozen=True)
class MeshInfo:
    """One YCB mesh: its folder name, class label, visual mesh file, solid centroid and AABB in the mesh's
    frame (metres), mass (kg)."""

    name: str
    label: str
    visual: Path
    centroid: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mass: float
    points: np.ndarray
    """(N, 3) up to 2000 of the mesh's vertices (metres, mesh frame): tight boxes of the posed object."""

    @property
    def size(self) -> np.ndarray:
        """AABB edge lengths (metres)."""
        return self.hi - self.lo


def list_meshes(root: Path) -> dict[str, MeshInfo]:
    """Every ``<root>/<name>/textured.obj`` with its label from ``CLASSES.md`` (``unknown`` when not in a class)."""
    root = Path(root)
    if not root.is_dir():
        raise SimError(f"YCB mesh folder not found: {root} (set $GEOMDET_YCB or pass --ycb)")
    classes = read_classes(root / "CLASSES.md") if (root / "CLASSES.md").exists() else {}
    out = {}
    for folder in sorted(p for p in root.iterdir() if (p / "textured.obj").is_file()):
        v, tri, *_ = parse_obj(folder / "textured.obj")
        centroid = solid_centroid(v, tri)
        a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
        volume = abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)
        mass = float(np.clip(volume * DENSITY, 0.05, 1.0))
        step = max(1, len(v) // 2000)
        out[folder.name] = MeshInfo(folder.name, classes.get(folder.name, "unknown"), folder / "textured.obj",
                                    centroid, v.min(0), v.max(0), mass, np.ascontiguousarray(v[::step]))
    if not out:
        raise SimError(f"no <name>/textured.obj meshes in {root}")
    return out


def collision_file(pb, mesh: MeshInfo, cache: Path | None = None) -> Path:
    """The convex decomposition of ``mesh`` (an OBJ of convex parts), computed by ``pb.vhacd`` on first use."""
    cache = cache or cache_dir()
    st = mesh.visual.stat()
    out = cache / f"{mesh.name}-{st.st_size}-{int(st.st_mtime)}.obj"
    if not out.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".tmp.obj")
        pb.vhacd(str(mesh.visual), str(tmp), str(cache / "vhacd.log"), resolution=50000, concavity=0.0025,
                 maxNumVerticesPerCH=32, depth=16)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise SimError(f"pybullet.vhacd produced no decomposition for {mesh.visual}")
        tmp.replace(out)
    return out
