"""Ray casting against triangle meshes, one API over two back ends.

``WarpRayCaster`` runs one Warp kernel (``wp.Mesh`` + ``mesh_query_ray``) on ``cpu`` or ``cuda:N``;
``Open3DRayCaster`` uses Open3D's Embree-backed RaycastingScene, which is faster on a small CPU.
Both keep each registered mesh in its own local frame (its BVH is built once and reused), and both answer
a batch of jobs -- rays from one origin, already expressed in a mesh's local frame -- with the closest hit
per ray.

Barycentric convention of the answers (Embree's): the hit point is ``(1 - b1 - b2) v0 + b1 v1 + b2 v2`` for
the hit triangle ``(v0, v1, v2)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import warp as wp


class RayCastError(ValueError):
    """Bad mesh or ray arrays, an unknown mesh key, or an unusable device."""


@dataclass(frozen=True)
class Hits:
    """Closest hits of N rays: ``t`` distance along the ray in units of the direction's length (inf = miss),
    ``prim`` triangle index (-1 = miss), ``bary`` (N, 2) barycentrics (b1, b2) of the hit triangle."""

    t: np.ndarray
    prim: np.ndarray
    bary: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.prim >= 0


@dataclass(frozen=True)
class RayJob:
    """Rays to cast against one registered mesh: a shared origin (3,) and directions (N, 3), both in the mesh's
    local frame (a pinhole camera's rays)."""

    key: str
    origin: np.ndarray
    dirs: np.ndarray


class RayCaster(Protocol):
    """What the renderer needs from a back end."""

    device: str

    def add_mesh(self, key: str, vertices: np.ndarray, triangles: np.ndarray) -> None: ...

    def remove_mesh(self, key: str) -> None: ...

    def has_mesh(self, key: str) -> bool: ...

    def cast(self, jobs: list[RayJob]) -> list[Hits]: ...


def _check_mesh(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise RayCastError(f"vertices must be a non-empty (V, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise RayCastError(f"triangles must be a non-empty (F, 3) array, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
        raise RayCastError(f"triangles must be integer indices into the {len(v)} vertices")
    if not np.all(np.isfinite(v)):
        raise RayCastError("vertices contain NaN or inf")
    return v, f.astype(np.int32)


def _check_job(job: RayJob) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(job.origin, dtype=np.float32).reshape(-1)
    d = np.asarray(job.dirs, dtype=np.float32)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise RayCastError(f"job {job.key!r}: origin must be a finite 3-vector, got {job.origin!r}")
    if d.ndim != 2 or d.shape[1] != 3:
        raise RayCastError(f"job {job.key!r}: directions must be (N, 3), got shape {d.shape}")
    return o, d


class Open3DRayCaster:
    """CPU ray casting with Open3D's RaycastingScene (Embree), one scene per registered mesh."""

    def __init__(self, nthreads: int = 0):
        import open3d as o3d

        self._o3d = o3d
        self._scenes: dict[str, object] = {}
        self.nthreads = int(nthreads)
        self.device = "cpu"

    def add_mesh(self, key: str, vertices: np.ndarray, triangles: np.ndarray) -> None:
        """Register (or replace) a mesh under ``key``; its BVH is built on the first cast."""
        v, f = _check_mesh(vertices, triangles)
        scene = self._o3d.t.geometry.RaycastingScene()
        scene.add_triangles(self._o3d.core.Tensor(v), self._o3d.core.Tensor(f.astype(np.uint32)))
        self._scenes[key] = scene

    def remove_mesh(self, key: str) -> None:
        self._scenes.pop(key, None)

    def has_mesh(self, key: str) -> bool:
        return key in self._scenes

    def cast(self, jobs: list[RayJob]) -> list[Hits]:
        out = []
        for job in jobs:
            if job.key not in self._scenes:
                raise RayCastError(f"no mesh registered under {job.key!r}")
            o, d = _check_job(job)
            if len(d) == 0:
                out.append(_empty_hits())
                continue
            rays = np.empty((len(d), 6), np.float32)
            rays[:, :3] = o
            rays[:, 3:] = d
            rays = self._o3d.core.Tensor.from_numpy(rays)
            r = self._scenes[job.key].cast_rays(rays, nthreads=self.nthreads)
            prim = r["primitive_ids"].numpy().astype(np.int64)
            prim[prim == self._o3d.t.geometry.RaycastingScene.INVALID_ID] = -1
            out.append(Hits(r["t_hit"].numpy(), prim.astype(np.int32), r["primitive_uvs"].numpy()))
        return out


def _empty_hits() -> Hits:
    return Hits(np.zeros(0, np.float32), np.zeros(0, np.int32), np.zeros((0, 2), np.float32))


@wp.kernel
def closest_hit(job_mesh: wp.array(dtype=wp.uint64), job_origin: wp.array(dtype=wp.vec3),
                ray_job: wp.array(dtype=wp.int32), dirs: wp.array(dtype=wp.vec3), max_t: float,
                t_out: wp.array(dtype=float), prim_out: wp.array(dtype=wp.int32), bary_out: wp.array(dtype=wp.vec2)):
    """Closest hit of ray i of job j = ray_job[i] against mesh job_mesh[j], from job_origin[j] (mesh frame)."""
    i = wp.tid()
    j = ray_job[i]
    q = wp.mesh_query_ray(job_mesh[j], job_origin[j], dirs[i], max_t)
    if q.result:
        t_out[i] = q.t
        prim_out[i] = q.face
        # Warp's hit point is u v0 + v v1 + (1 - u - v) v2; report Embree's (b1, b2), the weights of v1 and v2
        bary_out[i] = wp.vec2(q.v, 1.0 - q.u - q.v)
    else:
        t_out[i] = wp.inf
        prim_out[i] = -1
        bary_out[i] = wp.vec2(0.0, 0.0)


class WarpRayCaster:
    """Ray casting with Warp's BVH on ``cpu`` or ``cuda:N``: all jobs of a call go out in one kernel launch."""

    def __init__(self, device: str = "cpu", max_t: float = 1.0e6):
        try:
            self._device = wp.get_device(device)
        except Exception as e:  # warp raises several types for unknown or unavailable devices
            raise RayCastError(f"Warp device {device!r} is not available: {e}") from None
        self.device = str(self._device)
        self.max_t = float(max_t)
        self._meshes: dict[str, object] = {}

    def add_mesh(self, key: str, vertices: np.ndarray, triangles: np.ndarray) -> None:
        """Register (or replace) a mesh under ``key``; builds its BVH on the device now."""
        v, f = _check_mesh(vertices, triangles)
        self._meshes[key] = wp.Mesh(points=wp.array(v, dtype=wp.vec3, device=self._device),
                                    indices=wp.array(f.ravel(), dtype=wp.int32, device=self._device))

    def remove_mesh(self, key: str) -> None:
        self._meshes.pop(key, None)

    def has_mesh(self, key: str) -> bool:
        return key in self._meshes

    def cast(self, jobs: list[RayJob]) -> list[Hits]:
        missing = [job.key for job in jobs if job.key not in self._meshes]
        if missing:
            raise RayCastError(f"no mesh registered under {missing[0]!r}")
        checked = [_check_job(job) for job in jobs]
        sizes = [len(d) for _, d in checked]
        n = sum(sizes)
        if n == 0:
            return [_empty_hits() for _ in jobs]
        dirs = np.concatenate([d for _, d in checked])
        ray_job = np.repeat(np.arange(len(jobs), dtype=np.int32), sizes)
        dev = self._device
        meshes = np.array([self._meshes[job.key].id for job in jobs], np.uint64)
        t = wp.empty(n, dtype=float, device=dev)
        prim = wp.empty(n, dtype=wp.int32, device=dev)
        bary = wp.empty(n, dtype=wp.vec2, device=dev)
        wp.launch(closest_hit, dim=n, device=dev,
                  inputs=[wp.array(meshes, dtype=wp.uint64, device=dev),
                          wp.array(np.stack([o for o, _ in checked]), dtype=wp.vec3, device=dev),
                          wp.array(ray_job, dtype=wp.int32, device=dev), wp.array(dirs, dtype=wp.vec3, device=dev),
                          self.max_t],
                  outputs=[t, prim, bary])
        t, prim, bary = t.numpy(), prim.numpy(), bary.numpy()
        out, start = [], 0
        for size in sizes:
            s = slice(start, start + size)
            out.append(Hits(t[s], prim[s], bary[s]))
            start += size
        return out


def make_raycaster(device: str = "cpu", backend: str = "auto") -> RayCaster:
    """A ray caster for ``device``. ``backend``: ``auto`` (Open3D on cpu, Warp on cuda), ``open3d`` or ``warp``."""
    if backend not in ("auto", "open3d", "warp"):
        raise RayCastError(f"unknown ray-casting backend {backend!r}; use auto, open3d or warp")
    if not isinstance(device, str) or not (device == "cpu" or device.startswith("cuda")):
        raise RayCastError(f"device must be 'cpu' or 'cuda:N', got {device!r}")
    if backend == "open3d" and device != "cpu":
        raise RayCastError("the open3d backend runs on cpu only; use --backend warp for cuda devices")
    if backend == "open3d" or (backend == "auto" and device == "cpu"):
        return Open3DRayCaster()
    return WarpRayCaster(device)
