"""What a simulated RGB-D sensor sees: ray-cast views of a scene, shading, and the sensor's imperfections.

A view casts one ray per pixel of a pinhole camera. The static environment takes every ray; each object only
takes the rays inside its projected bounding box, in its own local frame, so meshes are registered once and new
scenes cost no BVH builds. Hits are composited by distance. Per-pixel work is kept to a few array passes
(textures through cv2.remap, irradiance at half resolution) because it, not the ray casting, bounds the CPU rate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..camera import Intrinsics
from .camera_paths import look_at
from .meshes import Model
from .placement import TOP_TRIANGLE, Scene
from .raycast import RayCaster, RayJob
from .textures import TextureBank

ENV_KEY = "__environment__"
_SRGB_TO_LINEAR = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)


@dataclass(frozen=True)
class SensorConfig:
    """Sensor imperfections (Kinect v1 like). Lengths in metres, angles as cosines, images in pixels.

    Depth: axial noise sigma(z) = noise_a + noise_b (z - noise_z0)^2 (Nguyen et al. 2012), millimetre
    quantisation (always: it is the PNG's unit), valid range, pixels the IR projector (``projector_baseline`` m
    along the depth camera's x axis, 0 = none) cannot light, grazing surfaces (|cos| below 2 ``grazing_cos``
    drop more and more often, always below ``grazing_cos``), ragged depth edges (jumps above ``edge_jump`` +
    ``edge_jump_z`` z dropped with probability ``edge_dropout``), random holes (Poisson mean ``holes`` per
    frame, radius range ``hole_radius``) and isolated dropouts (``speckle`` fraction).
    Colour: exposure gain range, gamma range, Gaussian blur sigma range (pixels), shot and read noise (linear
    units), vignetting strength (fractional loss at the corners), white-balance jitter (fraction per channel).
    """

    noise_a: float = 0.0012
    noise_b: float = 0.0019
    noise_z0: float = 0.4
    min_range: float = 0.4
    max_range: float = 4.0
    projector_baseline: float = 0.075
    grazing_cos: float = 0.12
    edge_jump: float = 0.01
    edge_jump_z: float = 0.02
    edge_dropout: float = 0.5
    holes: float = 2.0
    hole_radius: tuple[float, float] = (2.0, 10.0)
    speckle: float = 0.0005
    exposure: tuple[float, float] = (0.8, 1.25)
    gamma: tuple[float, float] = (2.0, 2.4)
    blur: tuple[float, float] = (0.5, 1.1)
    shot_noise: float = 0.002
    read_noise: float = 0.006
    vignetting: float = 0.25
    white_balance: float = 0.05

    @classmethod
    def ideal(cls) -> "SensorConfig":
        """A perfect sensor: exact depth (quantised to mm) wherever a surface is in range; clean colour."""
        return cls(noise_a=0.0, noise_b=0.0, projector_baseline=0.0, grazing_cos=0.0, edge_dropout=0.0, holes=0.0,
                   speckle=0.0, exposure=(1.0, 1.0), gamma=(2.2, 2.2), blur=(0.0, 0.0), shot_noise=0.0,
                   read_noise=0.0, vignetting=0.0, white_balance=0.0)

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial noise standard deviation (metres) at depth z (metres)."""
        return self.noise_a + self.noise_b * (np.asarray(z) - self.noise_z0) ** 2


@dataclass
class View:
    """One ray-cast image, flattened row-major. ``inst``: -1 nothing, 0 environment, k >= 1 the object with id k;
    ``t``: distance along the unit ray (m, inf = miss); ``z``: camera-frame depth (m, 0 = miss); ``dirs``: unit
    rays in the world frame; ``unoccluded``: per object id, the pixels it covers with every other surface
    removed (its whole projection, also outside the image, when the view was cast with ``extend``)."""

    intrinsics: Intrinsics
    pose: np.ndarray
    t: np.ndarray
    z: np.ndarray
    inst: np.ndarray
    prim: np.ndarray
    bary: np.ndarray
    dirs: np.ndarray
    unoccluded: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.intrinsics.shape

    def points(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """World points (M, 3) of the pixels ``idx`` (hits only: misses have t = inf)."""
        p = self.dirs[idx].copy() if isinstance(idx, slice) else np.take(self.dirs, idx, axis=0)
        p *= (self.t[idx] if isinstance(idx, slice) else np.take(self.t, idx))[:, None]
        p += self.pose[:3, 3].astype(np.float32)
        return p


def pixel_dirs(intr: Intrinsics, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit viewing rays (N, 3) in the camera frame through pixel centres (u, v), and their z components."""
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=np.float64)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d.astype(np.float32), d[:, 2].astype(np.float32)


def _table_top_hits(scene: Scene, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rays (mask) that hit the table top, with their distances written into t. The top is the environment's
    highest surface and nothing of it lies between a camera and the top, so these rays need no casting."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (np.float32(scene.table_height) - origin[2]) / dirs[:, 2]
    hw, hd = scene.table_size[0] / 2, scene.table_size[1] / 2
    top = tt > 0
    top &= np.abs(origin[0] + tt * dirs[:, 0]) <= hw
    top &= np.abs(origin[1] + tt * dirs[:, 1]) <= hd
    t[top] = tt[top]
    return top


@dataclass(frozen=True)
class _EnvGeometry:
    """What the environment's triangles allow to be computed analytically. rects: the surfaces (floor, wall)
    that are filled axis-aligned rectangles, as (axis, lo (3,), hi (3,), triangle); box: (lo, hi) holding every
    other triangle but the table top's (None: there are none), so rays that miss it need no casting; planes:
    surface index -> (unit normal (3,), offset) of the surfaces whose triangles all lie in the plane n . p = d."""

    rects: tuple
    box: tuple | None
    planes: dict


def _environment_geometry(scene: Scene) -> _EnvGeometry:
    v, f, surf = scene.env_vertices.astype(np.float64), scene.env_triangles, scene.env_surface
    top = surf[TOP_TRIANGLE]
    rects, rest, planes = [], [], {}
    for s in np.unique(surf):
        tris = np.flatnonzero(surf == s)
        tri = v[f[tris]]
        pts = tri.reshape(-1, 3)
        n = scene.env_normal[tris[0]].astype(np.float64)
        d = float(n @ pts[0])
        if np.abs(pts @ n - d).max() <= 1e-6 and np.abs(np.abs(scene.env_normal[tris] @ n) - 1).max() <= 1e-5:
            planes[int(s)] = (n, d)
        if s == top:
            continue
        lo, hi = pts.min(0), pts.max(0)
        ext = hi - lo
        flat = np.flatnonzero(ext <= 1e-9 * max(1.0, float(ext.max())))
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        if len(flat) == 1 and abs(area - np.prod(np.delete(ext, flat[0]))) <= 1e-6 * area:
            rects.append((int(flat[0]), lo.astype(np.float32), hi.astype(np.float32), int(tris[0])))
        else:
            rest.append(pts)
    box = None
    if rest:
        pts = np.concatenate(rest)
        box = (pts.min(0).astype(np.float32) - 1e-4, pts.max(0).astype(np.float32) + 1e-4)
    return _EnvGeometry(tuple(rects), box, planes)


def _environment_hits(split: _EnvGeometry, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Closest hits (t, triangle; inf and -1 for none) of rays (N, 3) from ``origin`` with the environment's
    rectangles, and the rays (mask) that enter the box of its other triangles, which must be cast."""
    n = len(dirs)
    t = np.full(n, np.inf, np.float32)
    prim = np.full(n, -1, np.int32)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for axis, lo, hi, tri in split.rects:
            ta = (lo[axis] - origin[axis]) / dirs[:, axis]
            ok = (ta > 0) & (ta < t)
            for b in {0, 1, 2} - {axis}:
                x = dirs[:, b] * ta
                x += origin[b]
                ok &= (x >= lo[b]) & (x <= hi[b])
            t[ok] = ta[ok]
            prim[ok] = tri
        cast = np.zeros(n, bool)
        if split.box is not None:
            t_in = np.zeros(n, np.float32)
            t_out = np.full(n, np.inf, np.float32)
            for k in range(3):
                inv = np.float32(1) / dirs[:, k]
                a = (split.box[0][k] - origin[k]) * inv
                b = (split.box[1][k] - origin[k]) * inv
                np.fmax(t_in, np.fmin(a, b), out=t_in)
                np.fmin(t_out, np.fmax(a, b), out=t_out)
            cast = (t_in <= t_out) & (t_in < t)
    return t, prim, cast


def _transform(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Rows of v (N, 3) mapped by M (K, 3) as v @ M.T, or by M (K, 4) as affine, -> (N, K) float32; through
    cv2.transform, many times faster than numpy's matmul for tall, thin arrays."""
    M = np.asarray(M, np.float32)
    if len(v) == 0:
        return np.zeros((0, M.shape[0]), np.float32)
    return cv2.transform(np.ascontiguousarray(v, np.float32).reshape(-1, 1, 3), M).reshape(-1, M.shape[0])


def remap_rows(img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap: bool) -> np.ndarray:
    """Bilinear samples (M, C) of an image at float pixel coordinates x, y (M,), through cv2.remap."""
    n = len(x)
    if n == 0:
        return np.zeros((0, img.shape[2]), img.dtype)
    width = 1024
    rows = -(-n // width)
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = x, y
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    out = cv2.remap(img, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * width, -1)[:n]


class Renderer:
    """Casts views of scenes through a RayCaster; keeps the registered meshes and per-camera ray tables."""

    def __init__(self, caster: RayCaster, textures: TextureBank | None = None):
        self.caster = caster
        self.textures = textures or TextureBank()
        self._rays: dict[Intrinsics, tuple[np.ndarray, np.ndarray]] = {}
        self._registered: dict[str, Model] = {}
        self._scene: Scene | None = None
        self._env: _EnvGeometry | None = None

    @staticmethod
    def key(model: Model) -> str:
        return f"model:{model.name}"

    def prepare(self, scene: Scene) -> None:
        """Register the scene's environment and any of its meshes the caster does not hold yet."""
        if self._scene is scene:
            return
        self.caster.add_mesh(ENV_KEY, scene.env_vertices, scene.env_triangles)
        for obj in scene.objects:
            key = self.key(obj.model)
            if self._registered.get(key) is not obj.model:
                self.caster.add_mesh(key, obj.model.vertices, obj.model.triangles)
                self._registered[key] = obj.model
        self._env = _environment_geometry(scene)
        self._scene = scene

    def rays(self, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame unit rays (H*W, 3) and their z components for every pixel of ``intr``. The tables of the
        four most recently used cameras are kept (the rig's two every frame; a light's camera changes per scene)."""
        if intr in self._rays:
            self._rays[intr] = self._rays.pop(intr)
        else:
            if len(self._rays) >= 4:
                self._rays.pop(next(iter(self._rays)))
            v, u = np.mgrid[0:intr.height, 0:intr.width]
            self._rays[intr] = pixel_dirs(intr, u.ravel().astype(np.float64), v.ravel().astype(np.float64))
        return self._rays[intr]

    def view(self, scene: Scene, pose: np.ndarray, intr: Intrinsics, extend: bool = False) -> View:
        """Cast one ray per pixel of camera ``intr`` at ``pose`` (world_from_camera)."""
        self.prepare(scene)
        dirs_c, zf = self.rays(intr)
        R = pose[:3, :3].astype(np.float32)
        c = pose[:3, 3].astype(np.float32)
        dirs = _transform(dirs_c, R)
        n = len(dirs)
        t = np.full(n, np.inf, np.float32)
        prim = np.full(n, -1, np.int32)
        bary = np.zeros((n, 2), np.float32)
        top = _table_top_hits(scene, c, dirs, t)
        prim[top] = TOP_TRIANGLE
        rest = np.flatnonzero(~top)
        t_rest, prim_rest, cast = _environment_hits(self._env, c, dirs[rest])
        t[rest], prim[rest] = t_rest, prim_rest
        rest = rest[cast]
        jobs = [RayJob(ENV_KEY, c, dirs[rest])]
        spans = []
        for obj in scene.objects:
            rect = self._rect(obj, pose, intr, extend)
            if rect is None:
                continue
            u0, v0, u1, v1 = rect
            Ro = obj.pose[:3, :3].astype(np.float32)
            origin = Ro.T @ (c - obj.pose[:3, 3].astype(np.float32))
            if u0 >= 0 and v0 >= 0 and u1 <= intr.width and v1 <= intr.height:
                idx = (np.arange(v0, v1)[:, None] * intr.width + np.arange(u0, u1)).ravel()
                d_world = dirs[idx]
            else:
                vv, uu = np.mgrid[v0:v1, u0:u1]
                uu, vv = uu.ravel(), vv.ravel()
                inside = (uu >= 0) & (uu < intr.width) & (vv >= 0) & (vv < intr.height)
                idx = np.where(inside, vv * intr.width + uu, -1)
                d_world = _transform(pixel_dirs(intr, uu.astype(np.float64), vv.astype(np.float64))[0], R)
            jobs.append(RayJob(self.key(obj.model), origin, _transform(d_world, Ro.T)))
            spans.append((obj.id, idx))
        hits = self.caster.cast(jobs)
        env = hits[0]
        t[rest], prim[rest], bary[rest] = env.t, env.prim, env.bary
        inst = np.where(prim >= 0, 0, -1).astype(np.int32)
        unoccluded = {}
        for (oid, idx), h in zip(spans, hits[1:]):
            unoccluded[oid] = int(np.count_nonzero(h.hit))
            ht, hp, hb = h.t, h.prim, h.bary
            if idx.min() < 0:
                keep = idx >= 0
                idx, ht, hp, hb = idx[keep], ht[keep], hp[keep], hb[keep]
            closer = ht < t[idx]
            j = idx[closer]
            t[j], inst[j], prim[j], bary[j] = ht[closer], oid, hp[closer], hb[closer]
        z = np.where(inst >= 0, t * zf, np.float32(0))
        return View(intr, pose, t, z, inst, prim, bary, dirs, unoccluded)

    @staticmethod
    def _rect(obj, pose, intr: Intrinsics, extend: bool):
        """Pixel rectangle [u0, u1) x [v0, v1) holding the object's projection, or None if it cannot be seen.
        With ``extend`` the rectangle may reach past the image (up to one image size on each side)."""
        lo, hi = obj.model.bbox
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        world = corners @ obj.pose[:3, :3].T + obj.pose[:3, 3]
        cam = (world - pose[:3, 3]) @ pose[:3, :3]
        if np.all(cam[:, 2] <= 0):
            return None
        W, H = intr.width, intr.height
        if np.any(cam[:, 2] < 0.02):
            return (0, 0, W, H)
        u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
        v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
        lo_u, lo_v, hi_u, hi_v = (-W, -H, 2 * W, 2 * H) if extend else (0, 0, W, H)
        u0, u1 = max(lo_u, math.floor(u.min()) - 1), min(hi_u, math.ceil(u.max()) + 2)
        v0, v1 = max(lo_v, math.floor(v.min()) - 1), min(hi_v, math.ceil(v.max()) + 2)
        if u0 >= u1 or v0 >= v1 or u1 <= 0 or v1 <= 0 or u0 >= W or v0 >= H:
            return None
        return (int(u0), int(v0), int(u1), int(v1))

    def normals(self, scene: Scene, view: View, idx: np.ndarray, smooth: bool) -> np.ndarray:
        """World unit normals (M, 3) at the hit pixels ``idx``, facing the camera (objects: interpolated corner
        normals if ``smooth``, else face normals; environment: outward face normals)."""
        inst = view.inst[idx]
        out = np.take(scene.env_normal, np.where(inst == 0, view.prim[idx], 0), axis=0)
        for obj in scene.objects:
            sel = np.flatnonzero(inst == obj.id)
            if len(sel) == 0:
                continue
            f = view.prim[idx[sel]]
            if smooth:
                b = view.bary[idx[sel]]
                cn = obj.model.corner_normal[f]
                n = cn[:, 0] + b[:, :1] * (cn[:, 1] - cn[:, 0]) + b[:, 1:] * (cn[:, 2] - cn[:, 0])
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-6)
            else:
                n = obj.model.face_normal[f]
            n = _transform(n, obj.pose[:3, :3])
            flip = np.einsum("ij,ij->i", n, view.dirs[idx[sel]]) > 0
            n[flip] *= -1
            out[sel] = n
        return out

    def albedo(self, scene: Scene, view: View) -> np.ndarray:
        """Linear RGB albedo (H*W, 3) of each pixel's surface (dark grey where nothing was hit). Planar
        environment surfaces are textured through their pixel-to-texel homography, the others per hit point."""
        n = len(view.t)
        h, w = view.shape
        srgb = np.full((h, w, 3), 60, np.uint8)
        flat = srgb.reshape(n, 3)
        n_env = len(scene.env_surface)
        surface = np.append(scene.env_surface, -1)[np.where(view.inst == 0, view.prim, n_env)].reshape(h, w)
        for s, sfc in enumerate(scene.surfaces):
            mask = surface == s
            x0, y0, bw, bh = cv2.boundingRect(mask.view(np.uint8))
            if bw == 0:
                continue
            gain = np.asarray(sfc.tint, np.float64) ** (1 / 2.2)  # a linear-space tint, applied to sRGB values
            tint = np.clip(np.rint(np.arange(256)[:, None] * gain), 0, 255).astype(np.uint8)
            tex = cv2.LUT(self.textures.get(*sfc.texture), tint.reshape(256, 1, 3))
            th, tw = tex.shape[:2]
            if s in self._env.planes:
                roi = np.s_[y0:y0 + bh, x0:x0 + bw]
                mx, my = _plane_texels(view, *self._env.planes[s], sfc.uv, (tw, th), (x0, y0, bw, bh), mask[roi])
                sample = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
                cv2.copyTo(sample, mask.view(np.uint8)[roi], srgb[roi])  # in place: srgb[roi] is a view
            else:
                sel = np.flatnonzero(mask)
                uv = _transform(view.points(sel), sfc.uv)
                flat[sel] = remap_rows(tex, uv[:, 0] * tw - 0.5, uv[:, 1] * th - 0.5, wrap=True)
        fx = view.intrinsics.fx
        for obj in scene.objects:
            sel = np.flatnonzero(view.inst == obj.id)
            if len(sel) == 0:
                continue
            m = obj.model
            b = view.bary[sel]
            cuv = m.corner_uv[view.prim[sel]]
            uv = cuv[:, 0] + b[:, :1] * (cuv[:, 1] - cuv[:, 0]) + b[:, 1:] * (cuv[:, 2] - cuv[:, 0])
            texels_per_pixel = m.texel_density * float(np.median(view.t[sel])) / fx
            level = int(np.clip(math.floor(math.log2(max(texels_per_pixel, 1.0))), 0, len(m.textures) - 1))
            tex = m.textures[level]
            th, tw = tex.shape[:2]
            flat[sel] = remap_rows(tex, uv[:, 0] * tw - 0.5, (1.0 - uv[:, 1]) * th - 0.5, wrap=False)
        return cv2.LUT(srgb, _SRGB_TO_LINEAR).reshape(n, 3)


def _plane_texels(view: View, normal: np.ndarray, offset: float, uv: np.ndarray, tex_size: tuple[int, int],
                  rect: tuple[int, int, int, int], mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texel coordinates (x, y maps, float32, rect-sized) where the rays of the pixels in ``rect`` (x0, y0, w, h)
    meet the plane normal . p = offset, textured by ``uv`` (2, 4: world point -> uv) with a tex_size (w, h)
    texture. A plane's texture coordinates are a homography of the pixel coordinates. The maps are shifted by
    whole tiles to start near the texture's origin at the first pixel of ``mask`` (rect-sized)."""
    intr = view.intrinsics
    R, c = view.pose[:3, :3], view.pose[:3, 3]
    x0, y0, bw, bh = rect
    tw, th = tex_size
    pixel_to_dir = R @ np.array([[1 / intr.fx, 0, (x0 - intr.cx) / intr.fx],
                                 [0, 1 / intr.fy, (y0 - intr.cy) / intr.fy], [0, 0, 1]])
    m3, m = uv[:, :3], uv[:, 3]
    H = np.vstack([np.outer(m3 @ c + m, normal) + (offset - normal @ c) * m3, normal]) @ pixel_to_dir
    H = np.array([[tw, 0, -0.5], [0, th, -0.5], [0, 0, 1]]) @ H
    j, i = divmod(int(np.argmax(mask)), bw)
    q = H @ [i, j, 1.0]
    H[0] -= math.floor(q[0] / q[2] / tw) * tw * H[2]
    H[1] -= math.floor(q[1] / q[2] / th) * th * H[2]
    H = H.astype(np.float32)
    u = np.arange(bw, dtype=np.float32)
    v = np.arange(bh, dtype=np.float32)[:, None]
    den = H[2, 0] * u + (H[2, 1] * v + H[2, 2])
    mx = H[0, 0] * u + (H[0, 1] * v + H[0, 2])
    mx /= den
    my = H[1, 0] * u + (H[1, 1] * v + H[1, 2])
    my /= den
    return mx, my


def shadow_lookup(points: np.ndarray, light: View, bias: np.ndarray) -> np.ndarray:
    """Fraction (N,) of the 2x2 shadow-map texels around each world point's projection that see the point:
    1 lit, 0 in shadow (percentage-closer filtering); points outside the map count as lit."""
    intr = light.intrinsics
    pc = _transform(points, np.linalg.inv(light.pose)[:3])
    dist = np.sqrt(np.einsum("ij,ij->i", pc, pc)) - bias
    z = np.maximum(pc[:, 2], 1e-6)
    u = intr.fx * pc[:, 0] / z + (intr.cx + 1.0)
    v = intr.fy * pc[:, 1] / z + (intr.cy + 1.0)
    depth = np.full((intr.height + 3, intr.width + 3), np.inf, np.float32)
    depth[1:-2, 1:-2] = light.t.reshape(intr.shape)
    u = np.clip(u, 0, intr.width + 1)
    v = np.clip(v, 0, intr.height + 1)
    u0, v0 = u.astype(np.int32), v.astype(np.int32)
    fu, fv = u - u0, v - v0
    flat = depth.ravel()
    k = v0 * depth.shape[1] + u0
    lit = [dist <= np.take(flat, k + off) for off in (0, 1, depth.shape[1], depth.shape[1] + 1)]
    top = np.where(lit[0], 1 - fu, 0) + np.where(lit[1], fu, 0)
    bottom = np.where(lit[2], 1 - fu, 0) + np.where(lit[3], fu, 0)
    return top * (1 - fv) + bottom * fv


def light_view(renderer: Renderer, scene: Scene, size: int = 200, radius: float = 0.9) -> View:
    """Shadow map of the scene's point light: a square camera at the light looking at the table target, wide
    enough for ``radius`` metres around it."""
    dist = float(np.linalg.norm(scene.light_pos - scene.target))
    f = size / 2 * dist / radius
    intr = Intrinsics(size, size, f, f, (size - 1) / 2, (size - 1) / 2)
    return renderer.view(scene, look_at(scene.light_pos, scene.target), intr)


def irradiance(renderer: Renderer, scene: Scene, view: View, light: View | None, step: int = 2) -> np.ndarray:
    """Light reaching the surfaces seen by ``view`` (H, W), relative to white: ambient plus the point light's
    Lambertian term with inverse-square falloff and shadows. Evaluated on every ``step``-th pixel, upsampled."""
    h, w = view.shape
    grid = (np.arange(0, h, step)[:, None] * w + np.arange(0, w, step)).ravel()
    gh, gw = len(range(0, h, step)), len(range(0, w, step))
    out = np.zeros(len(grid), np.float32)
    sel = view.inst[grid] >= 0
    hit = grid[sel]
    p = view.points(hit)
    n = renderer.normals(scene, view, hit, smooth=True)
    to_light = scene.light_pos.astype(np.float32) - p
    d2 = np.einsum("ij,ij->i", to_light, to_light)
    ndl = np.maximum(np.einsum("ij,ij->i", n, to_light), 0) / np.sqrt(d2)
    ref2 = float(np.sum((scene.light_pos - scene.target) ** 2))
    direct = ndl * np.clip(ref2 / d2, 0.3, 2.0)
    if light is not None:
        lit_any = direct > 0
        direct[lit_any] *= shadow_lookup(p[lit_any], light, 0.01 + 0.01 * np.sqrt(d2[lit_any]))
    out[sel] = scene.ambient + direct
    small = out.reshape(gh, gw)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR) if step > 1 else small


def projector_shadow(z: np.ndarray, intr: Intrinsics, baseline: float) -> np.ndarray:
    """Pixels (H, W) of depth image z (metres, 0 = none) the IR projector cannot light. The projector sits
    ``baseline`` m along the camera's x axis (Kinect v1: +0.075, beside its colour camera), parallel to it, so a
    point at column u lands on projector column u - fx b / z of the same row; a pixel is hidden when a pixel on
    the projector's side of it lands beyond it. The shadows fall on the side of objects away from the projector."""
    h, w = z.shape
    zz = z[:, ::-1] if baseline > 0 else z
    cols = np.arange(w, dtype=np.float32)
    shift = np.float32(intr.fx * abs(baseline))
    proj = np.where(zz > 0, cols + shift / np.where(zz > 0, zz, 1), cols).astype(np.float32)
    reach = np.maximum.accumulate(proj, axis=1)
    hidden = np.zeros((h, w), bool)
    hidden[:, 1:] = proj[:, 1:] < reach[:, :-1] - 0.5
    hidden &= zz > 0
    return hidden[:, ::-1] if baseline > 0 else hidden


def depth_sensor(z: np.ndarray, cos_incidence: np.ndarray | None, intr: Intrinsics, cfg: SensorConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """The depth image (H, W) uint16 mm a Kinect-like sensor reports for ideal depth z (H, W, metres, 0 = none);
    cos_incidence (H, W): |cos| of the angle between ray and surface normal (for grazing dropouts)."""
    h, w = z.shape
    valid = (z >= cfg.min_range) & (z <= cfg.max_range)
    if cfg.projector_baseline != 0:
        valid &= ~projector_shadow(z, intr, cfg.projector_baseline)
    if cfg.grazing_cos > 0 or cfg.speckle > 0:
        r = rng.random((h, w), dtype=np.float32)
        if cfg.grazing_cos > 0 and cos_incidence is not None:
            valid &= r * cfg.grazing_cos >= 2 * cfg.grazing_cos - cos_incidence
        if cfg.speckle > 0:
            valid &= r <= 1 - cfg.speckle
    if cfg.edge_dropout > 0:
        zz = np.where(z > 0, z, np.float32(10))
        thr = cfg.edge_jump + cfg.edge_jump_z * zz
        band = np.zeros((h, w), bool)
        dx = np.abs(zz[:, 1:] - zz[:, :-1]) > thr[:, 1:]
        dy = np.abs(zz[1:] - zz[:-1]) > thr[1:]
        band[:, 1:] |= dx
        band[:, :-1] |= dx
        band[1:] |= dy
        band[:-1] |= dy
        valid &= ~band | (rng.random((h, w), dtype=np.float32) >= cfg.edge_dropout)
    if cfg.holes > 0:
        holes = np.zeros((h, w), np.uint8)
        for _ in range(rng.poisson(cfg.holes)):
            centre = (int(rng.integers(w)), int(rng.integers(h)))
            axes = tuple(int(round(rng.uniform(*cfg.hole_radius))) for _ in range(2))
            cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        valid &= holes == 0
    if cfg.noise_a > 0 or cfg.noise_b > 0:
        z = z + rng.standard_normal((h, w), dtype=np.float32) * cfg.sigma(z).astype(np.float32)
    mm = np.rint(z * np.float32(1000))
    mm[~valid] = 0
    return np.clip(mm, 0, 65535).astype(np.uint16)


def color_sensor(albedo: np.ndarray, light: np.ndarray, light_color: np.ndarray, cfg: SensorConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """A colour camera's sRGB uint8 image (H, W, 3) of linear albedo (H, W, 3) under irradiance ``light``
    (H, W): exposure, white balance, vignetting, shot and read noise, gamma, optical blur."""
    h, w = light.shape
    gain = rng.uniform(*cfg.exposure) * (1 + rng.uniform(-cfg.white_balance, cfg.white_balance, 3)) * light_color
    if cfg.vignetting > 0:
        k = cfg.vignetting / ((w / 2) ** 2 + (h / 2) ** 2)  # 1 - k r^2 = row term + column term
        rows = (0.5 - k * (np.arange(h) - h / 2) ** 2).astype(np.float32)
        cols = (0.5 - k * (np.arange(w) - w / 2) ** 2).astype(np.float32)
        light = light * (rows[:, None] + cols)
    img = _transform(albedo.reshape(-1, 3), np.diag(gain * 4095)).reshape(h, w, 3)
    img *= light[..., None]
    if cfg.shot_noise > 0 or cfg.read_noise > 0:
        sd = np.sqrt(cfg.shot_noise * 0.4 * light + cfg.read_noise ** 2) * np.float32(4095)
        img += (rng.standard_normal((h, w), dtype=np.float32) * sd)[..., None]
        chroma = rng.standard_normal((h // 2, w // 2, 3), dtype=np.float32) * np.float32(0.5 * cfg.read_noise * 4095)
        img += cv2.resize(chroma, (w, h), interpolation=cv2.INTER_NEAREST)
    np.clip(img, 0, 4095, out=img)
    gamma = rng.uniform(*cfg.gamma)
    lut = np.round(255 * (np.arange(4096) / 4095.0) ** (1 / gamma)).astype(np.uint8)
    out = np.take(lut, img.astype(np.uint16))
    sigma = rng.uniform(*cfg.blur)
    if sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    return out
