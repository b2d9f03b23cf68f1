"""Synthetic RGB-D tabletop frames with exact ground truth: the Synthesizer and the files it writes
(`geomdet synth scenes|objects`, geomdet.cli.synth).

Textured meshes stand on a table; a Kinect-like rig (depth camera from camera.json, colour camera offset by
``color_offset``, IR projector) views them; every frame comes with the instance mask on the depth grid and,
per object, its class, whole-mesh and visible centroids and colour-image box. See docs/synth.md.

Output folder: ``camera.json`` and per frame ``NAME-color.png``, ``NAME-depth.png`` (uint16 mm),
``NAME-mask.png`` (uint16, 0 = none, value = object id) and ``NAME-gt.json``.
"""
from __future__ import annotations

import json
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from ..camera import CameraModel
from .camera_paths import ViewConfig, camera_path
from .errors import SynthError
from .meshes import MeshLibrary
from .placement import Scene, SceneConfig, sample_scene
from .raycast import make_raycaster
from .sensor import Renderer, SensorConfig, color_sensor, depth_sensor, irradiance, light_view
from .textures import TextureBank

__all__ = ["SynthFrame", "Synthesizer", "rig_camera", "default_camera", "write_camera", "write_frame", "generate"]


@dataclass(frozen=True)
class SynthFrame:
    """One rendered frame. color: (Hc, Wc, 3) uint8 RGB; depth: (H, W) uint16 mm as the sensor reports it;
    mask: (H, W) uint16 instance ids on the depth grid (every pixel whose depth ray hits the object, whether or
    not the sensor returned depth there); gt: the NAME-gt.json dict. Noise-free extras for checks:
    depth_ideal (H, W) float32 metres, color_mask (Hc, Wc) uint16 ids, color_z (Hc, Wc) float32 metres."""

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    gt: dict
    depth_ideal: np.ndarray
    color_mask: np.ndarray
    color_z: np.ndarray


def rig_camera(depth_camera: CameraModel, color_offset: float = 0.025) -> CameraModel:
    """The synthetic rig: ``depth_camera``'s colour camera if it has one, else a colour camera with the depth
    intrinsics ``color_offset`` metres to the depth camera's +x (depth_to_color translation [-offset, 0, 0])."""
    if not depth_camera.registered:
        return CameraModel(depth_camera.depth, 0.001, depth_camera.color, depth_camera.depth_to_color)
    T = np.eye(4)
    T[0, 3] = -float(color_offset)
    return CameraModel(depth=depth_camera.depth, depth_scale=0.001, color=depth_camera.depth, depth_to_color=T)


def default_camera() -> CameraModel:
    """The bundled mOSD Kinect camera (640x480, f = 525 px)."""
    return CameraModel.from_dict(json.loads(resources.files("geomdet").joinpath("data/mosd/camera.json").read_text()))


def _r(x, nd: int = 5) -> list:
    return [round(float(v), nd) for v in np.asarray(x).ravel()]


class Synthesizer:
    """Draws scenes and renders them as frames of one camera rig on one device; keeps meshes and BVHs loaded.
    ``camera`` is the whole rig (see rig_camera; default: the mOSD Kinect with a colour camera 25 mm aside);
    frames are written in millimetres whatever its depth_scale."""

    def __init__(self, library: MeshLibrary, camera: CameraModel | None = None, scene: SceneConfig = SceneConfig(),
                 view: ViewConfig = ViewConfig(), sensor: SensorConfig = SensorConfig(), device: str = "cpu",
                 backend: str = "auto", light_shadows: bool = True):
        self.library = library
        camera = camera or rig_camera(default_camera())
        self.camera = CameraModel(camera.depth, 0.001, camera.color, camera.depth_to_color)
        self.scene_cfg, self.view_cfg, self.sensor = scene, view, sensor
        self.renderer = Renderer(make_raycaster(device, backend), TextureBank())
        self.light_shadows = light_shadows
        self.device, self.backend = device, backend
        self._color_from_depth = np.linalg.inv(self.camera.depth_to_color)

    def __reduce__(self):
        """Pickle as the recipe (meshes folder, rig, configs, device), not the loaded meshes or ray caster."""
        return (Synthesizer, (self.library, self.camera, self.scene_cfg, self.view_cfg, self.sensor, self.device,
                              self.backend, self.light_shadows))

    def scene(self, seed: int, index: int, names: list[str] | None = None, label: str | None = None) -> Scene:
        """Scene ``index`` of the stream for ``seed`` (the same for the same arguments). ``names``: mesh folders
        to place instead of drawing them; ``label``: place one object of this class (a random one of its meshes)."""
        rng = np.random.default_rng([int(seed), int(index)])
        if label is not None:
            names = [str(rng.choice(self.library.names_for(label)))]
        return sample_scene(self.library, rng, self.scene_cfg, self.view_cfg, self.camera.depth, names)

    def poses(self, scene: Scene, frames: int) -> list[np.ndarray]:
        """world_from_depth poses of the scene's camera path."""
        return camera_path(scene, self.view_cfg, frames)

    def render(self, scene: Scene, pose: np.ndarray, rng: np.random.Generator) -> SynthFrame:
        """Render the scene from the depth camera at ``pose`` (world_from_depth), sensor effects drawn from rng."""
        cam, r, cfg = self.camera, self.renderer, self.sensor
        dv = r.view(scene, pose, cam.depth, extend=True)
        cv = r.view(scene, pose @ self._color_from_depth, cam.color)
        lv = light_view(r, scene) if self.light_shadows else None
        color = color_sensor(r.albedo(scene, cv).reshape(*cam.color.shape, 3), irradiance(r, scene, cv, lv),
                             scene.light_color, cfg, rng)
        h, w = cam.depth.shape
        z = dv.z.reshape(h, w)
        cos = self._incidence(scene, dv) if cfg.grazing_cos > 0 else None
        depth = depth_sensor(z, cos, cam.depth, cfg, rng)
        mask = np.maximum(dv.inst, 0).astype(np.uint16).reshape(h, w)
        color_mask = np.maximum(cv.inst, 0).astype(np.uint16).reshape(cam.color.shape)
        gt = self._ground_truth(scene, pose, dv, cv)
        return SynthFrame(color, depth, mask, gt, z, color_mask, cv.z.reshape(cam.color.shape))

    def _incidence(self, scene: Scene, dv, step: int = 2) -> np.ndarray:
        """|cos| of the angle between depth rays and the surfaces they hit (H, W), from every step-th pixel."""
        h, w = dv.shape
        grid = (np.arange(0, h, step)[:, None] * w + np.arange(0, w, step)).ravel()
        cos = np.ones(len(grid), np.float32)
        hit = dv.inst[grid] >= 0
        idx = grid[hit]
        cos[hit] = np.abs(np.einsum("ij,ij->i", self.renderer.normals(scene, dv, idx, smooth=False), dv.dirs[idx]))
        small = cos.reshape(len(range(0, h, step)), len(range(0, w, step)))
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)

    def _ground_truth(self, scene: Scene, pose: np.ndarray, dv, cv) -> dict:
        depth_from_world = np.linalg.inv(pose)
        on = np.flatnonzero(dv.inst > 0)
        ids = dv.inst[on]
        dirs_c, _ = self.renderer.rays(self.camera.depth)
        pts = dirs_c[on].astype(np.float64) * dv.t[on, None]
        n_ids = max((o.id for o in scene.objects), default=0) + 1
        count = np.bincount(ids, minlength=n_ids)
        sums = np.stack([np.bincount(ids, pts[:, k], minlength=n_ids) for k in range(3)], 1)
        con = np.flatnonzero(cv.inst > 0)
        cids = cv.inst[con]
        order = np.argsort(cids, kind="stable")
        cids, con = cids[order], con[order]
        starts = np.searchsorted(cids, np.arange(n_ids))
        ends = np.searchsorted(cids, np.arange(n_ids), side="right")
        cw = self.camera.color.width
        objects = []
        for obj in scene.objects:
            n = int(count[obj.id])
            centroid = depth_from_world @ obj.pose @ np.r_[obj.model.centroid, 1.0]
            px = con[starts[obj.id]:ends[obj.id]]
            box = None
            if len(px):
                u, v = px % cw, px // cw
                box = [int(u.min()), int(v.min()), int(u.max()) + 1, int(v.max()) + 1]
            covered = dv.unoccluded.get(obj.id, 0)
            objects.append({"id": obj.id, "class": obj.model.label, "mesh": obj.model.name,
                            "centroid": _r(centroid[:3]),
                            "centroid_visible": _r(sums[obj.id] / n) if n else None,
                            "box": box, "visible_fraction": round(min(n / covered, 1.0), 4) if covered else 0.0,
                            "n_pixels": n})
        normal = depth_from_world[:3, 2]
        point = depth_from_world[:3, :3] @ np.array([0.0, 0.0, scene.table_height]) + depth_from_world[:3, 3]
        d = -float(normal @ point)
        if d < 0:
            normal, d = -normal, -d
        return {"objects": objects, "table_plane": {"normal": _r(normal, 6), "d": round(d, 6)},
                "table_texture": scene.table_texture, "world_from_depth": [_r(row, 6) for row in pose]}


def write_camera(path: Path, camera: CameraModel) -> None:
    """camera.json of the rig, one field per line."""
    fields = [f" {json.dumps(k)}: {json.dumps(v)}" for k, v in camera.to_dict().items()]
    path.write_text("{\n" + ",\n".join(fields) + "\n}\n")


def write_frame(folder: Path, name: str, frame: SynthFrame, gt_extra: dict | None = None) -> None:
    """Write NAME-color.png, NAME-depth.png, NAME-mask.png and NAME-gt.json into ``folder``."""
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # fast and still small for these images
        png += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    for suffix, img in (("color", np.ascontiguousarray(frame.color[:, :, ::-1])), ("depth", frame.depth),
                        ("mask", frame.mask)):
        path = folder / f"{name}-{suffix}.png"
        if not cv2.imwrite(str(path), img, png):
            raise SynthError(f"cannot write {path}")
    gt = {**frame.gt, **(gt_extra or {})}
    (folder / f"{name}-gt.json").write_text(json.dumps(gt, separators=(",", ":")))


def _render_scenes(synth: Synthesizer, out: Path, scenes: range, count: int, seed: int, frames_per_scene: int,
                   label: str | None, prefix: str, report) -> None:
    """Render and write the frames of ``scenes`` (frame numbers past ``count`` are skipped); report(n) after
    each frame. PNG writing overlaps rendering on a background thread."""
    pending = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        for s in scenes:
            scene = synth.scene(seed, s, label=label)
            k_frames = min(frames_per_scene, count - s * frames_per_scene)
            for k, pose in enumerate(synth.poses(scene, frames_per_scene)[:k_frames]):
                frame = synth.render(scene, pose, np.random.default_rng([int(seed), s, k, 1]))
                name = f"{prefix}{s:05d}" if frames_per_scene == 1 else f"{prefix}{s:05d}-{k:03d}"
                pending.append(pool.submit(write_frame, out, name, frame, {"scene": s, "frame": k, "seed": seed}))
                while len(pending) > 2:
                    pending.pop(0).result()
                report(1)
        for f in pending:
            f.result()


def _worker(synth: Synthesizer, out: Path, scenes: range, count: int, seed: int, frames_per_scene: int,
            label: str | None, prefix: str, queue) -> None:
    try:
        _render_scenes(synth, out, scenes, count, seed, frames_per_scene, label, prefix, queue.put)
    except Exception as e:  # reported to the parent, which raises it
        queue.put(f"{type(e).__name__}: {e}")
    queue.put(None)


def generate(synth: Synthesizer, out: Path, count: int, seed: int, frames_per_scene: int = 1,
             label: str | None = None, prefix: str = "scene", progress: bool = True, workers: int = 1) -> float:
    """Render ``count`` frames (``frames_per_scene`` along each scene's camera path; one object of class
    ``label`` per scene if given) into ``out``; returns frames/s. ``workers`` > 1 renders interleaved scenes in
    that many processes, this one included (the frames are the same: every scene and frame has its own random
    stream)."""
    import multiprocessing as mp

    from tqdm import tqdm

    if count < 1 or frames_per_scene < 1 or workers < 1:
        raise SynthError(f"count, frames per scene and workers must be >= 1, got {count}, {frames_per_scene}, "
                         f"{workers}")
    out.mkdir(parents=True, exist_ok=True)
    write_camera(out / "camera.json", synth.camera)
    n_scenes = math.ceil(count / frames_per_scene)
    workers = min(workers, n_scenes)
    start = time.perf_counter()
    with tqdm(total=count, unit="frame", disable=not progress, desc="synth") as bar:
        if workers == 1:
            _render_scenes(synth, out, range(n_scenes), count, seed, frames_per_scene, label, prefix, bar.update)
        else:
            ctx = mp.get_context("spawn")
            queue = ctx.Queue()
            procs = [ctx.Process(target=_worker, args=(synth, out, range(k, n_scenes, workers), count, seed,
                                                       frames_per_scene, label, prefix, queue), daemon=True)
                     for k in range(1, workers)]
            for p in procs:
                p.start()
            state = {"running": len(procs), "error": None}

            def drain(n: int, block: bool = False) -> None:
                """Count this process's frames and take the workers' messages (frames, errors, finished)."""
                bar.update(n)
                while state["running"] and (block or not queue.empty()):
                    msg = queue.get()
                    if msg is None:
                        state["running"] -= 1
                    elif isinstance(msg, str):
                        state["error"] = state["error"] or msg
                    else:
                        bar.update(msg)

            _render_scenes(synth, out, range(0, n_scenes, workers), count, seed, frames_per_scene, label, prefix,
                           drain)
            drain(0, block=True)
            for p in procs:
                p.join()
            if state["error"]:
                raise SynthError(f"a worker failed: {state['error']}")
    return count / (time.perf_counter() - start)
