"""`geomdet collect --label CLASS --source SRC --out DATASET`: dataset acquisition (the paper's Algorithm 2).

With exactly one object in view, the geometric proposals find it; its crop (grown by the run-time border) is
stored as ``DATASET/CLASS/NNNN.png`` with a metadata line (see ``dataset``). Frames with zero or several
proposals are skipped and counted.

Sources: a folder of ``NAME-color.png`` / ``NAME-depth.png`` frames (camera.json inside it or ``--camera``);
``zenoh:KEY`` frames published on a zenoh key (``KEY`` is a key expression, or a camera id meaning
``geomdet/<id>/frames``; the wire format of geomdet.clients.wire); ``synth:`` (or ``synth:MESH_DIR``)
single-object scenes rendered on the fly from the YCB mesh(es) of CLASS (geomdet.synth).
"""
from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from . import dataset


@dataclass(frozen=True)
class CollectStats:
    """Frames seen, crops saved, frames skipped by reason."""

    frames: int
    saved: int
    skipped: dict

    def summary(self) -> str:
        skipped = ", ".join(f"{n} {why}" for why, n in sorted(self.skipped.items())) or "none"
        return f"{self.frames} frames, {self.saved} crops saved, skipped: {skipped}"


def gt_objects(gt: dict | None) -> list | None:
    """The objects of a synth ``NAME-gt.json`` dict that have a colour-image box: [{"box", "class", "mesh"}]
    (None without ground truth)."""
    if gt is None:
        return None
    return [{"box": o["box"], "class": o.get("class"), "mesh": o.get("mesh")} for o in gt.get("objects", [])
            if o.get("box") and o.get("class") != "occluder"]


def box_iou(a, b) -> float:
    """Intersection over union of two [u0, v0, u1, v1] boxes."""
    iw = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def folder_frames(folder: str | Path, camera_path: str | Path | None = None):
    """Yield (name, Frame, ground-truth objects or None) for every frame pair in a folder; they come from a
    NAME-gt.json beside the frame (geomdet synth output)."""
    import json

    from ..camera import CameraModel
    from ..frame import find_frames, load_png_pair

    folder = Path(folder)
    cam = CameraModel.load(camera_path or folder / "camera.json")
    for name, color, depth in find_frames(folder):
        gt_path = folder / f"{name}-gt.json"
        gt = json.loads(gt_path.read_text()) if gt_path.is_file() else None
        yield f"{folder.name}/{name}", load_png_pair(color, depth, cam), gt_objects(gt)


def zenoh_frames(key: str, camera_path: str | Path | None = None, timeout: float = 30.0, connect=(), listen=()):
    """Yield (frame_id, Frame, None) for frames published on a zenoh key; stop after ``timeout`` seconds without
    one. connect / listen: zenoh endpoints (geomdet.clients.session: peer mode, no multicast scouting)."""
    import queue

    from ..camera import CameraModel
    from ..clients.session import open_session
    from ..clients.wire import Keys, WireError, decode_frame
    from ..frame import Frame

    if "/" not in key:
        key = Keys(key).frames
    fixed_cam = CameraModel.load(camera_path) if camera_path else None
    q: queue.Queue = queue.Queue(maxsize=8)

    def on_sample(sample):
        try:
            q.put_nowait(bytes(sample.payload.to_bytes()))
        except queue.Full:
            pass

    with open_session(connect=connect, listen=listen) as session:
        sub = session.declare_subscriber(key, on_sample)
        try:
            n = 0
            while True:
                try:
                    payload = q.get(timeout=timeout)
                except queue.Empty:
                    return
                try:
                    wf = decode_frame(payload)
                except WireError as e:
                    print(f"geomdet collect: dropped a bad frame on {key}: {e}", file=sys.stderr)
                    continue
                cam = wf.camera or fixed_cam
                if cam is None:
                    print("geomdet collect: frame has no camera; pass --camera", file=sys.stderr)
                    continue
                n += 1
                yield wf.frame_id or f"{key}#{n}", Frame.from_arrays(wf.depth, wf.color, cam), None
        finally:
            sub.undeclare()


def synth_frames(label: str, limit: int, seed: int = 0, meshes: str | Path | None = None, device: str = "cpu",
                 index0: int = 0):
    """Yield (name, Frame, ground-truth objects) of up to ``limit`` freshly drawn single-object scenes of class ``label`` (one of its
    meshes per scene; ``unknown`` draws the meshes in no class), rendered in memory by geomdet.synth with its
    default variation of tables, lighting, object yaw, camera distance (0.5-1.2 m) and elevation (30-70 deg).
    Scene i of a seed is the same for every class (same table, light and view), so backgrounds carry no label."""
    import numpy as np

    from ..frame import Frame
    from ..synth import MeshLibrary, SceneConfig, Synthesizer, default_camera, rig_camera

    library = MeshLibrary(meshes)
    library.names_for(label)
    synth = Synthesizer(library, rig_camera(default_camera()), SceneConfig(objects=(1, 1)), device=device)
    for i in range(index0, index0 + limit):
        scene = synth.scene(seed, i, label=label)
        f = synth.render(scene, synth.poses(scene, 1)[0], np.random.default_rng([int(seed), i, 0, 1]))
        yield f"{label}-{i:05d}", Frame.from_arrays(f.depth, f.color, synth.camera), gt_objects(f.gt)


def collect(frames, label: str, out: str | Path, source: str, config=None, count: int | None = None,
            device: str = "cpu", progress: bool = True, total: int | None = None,
            min_gt_iou: float = 0.5) -> CollectStats:
    """Run the proposals on each (name, frame, ground-truth objects or None) item; store the crop of every frame
    with exactly one proposal. Where ground truth exists (synthetic frames), the proposal's tight box must overlap
    the object's box by IoU >= ``min_gt_iou`` (a proposal off the object never enters the dataset under its
    label) and the metadata records the object's true class and mesh under ``truth``."""
    from tqdm import tqdm

    from ..pipeline import Pipeline, ProposalConfig

    pipe = Pipeline(config or ProposalConfig(), device=device)
    border = pipe.config.crops.border
    n_frames, saved, skipped = 0, 0, Counter()
    bar = tqdm(total=count or total, desc=f"collect {label}", unit="crop" if count else "frame",
               disable=not progress, dynamic_ncols=True)
    for name, frame, truth in frames:
        n_frames += 1
        if frame.color is None:
            skipped["without colour"] += 1
        else:
            det = pipe.detect(frame)
            if len(det.objects) != 1:
                skipped["with no proposal" if not det.objects else "with several proposals"] += 1
            else:
                obj = det.objects[0]
                u0, v0, u1, v1 = obj.crop
                if u1 <= u0 or v1 <= v0:
                    skipped["with an empty crop"] += 1
                else:
                    hit = max(truth or [], key=lambda t: box_iou(obj.box, t["box"]), default=None)
                    if truth is not None and (hit is None or box_iou(obj.box, hit["box"]) < min_gt_iou):
                        skipped["with the proposal off the object (ground truth)"] += 1
                    else:
                        meta = {"source": source, "frame": name, "box": list(obj.box), "crop": list(obj.crop),
                                "centroid": [round(float(x), 5) for x in obj.position],
                                "extent": [round(float(x), 5) for x in obj.extent], "border": border}
                        if hit is not None:
                            meta["truth"] = {"class": hit["class"], "mesh": hit["mesh"]}
                        dataset.append(out, label, frame.color[v0:v1, u0:u1], meta)
                        saved += 1
        if count:
            bar.update(saved - bar.n)
        else:
            bar.update(1)
        bar.set_postfix(saved=saved, skipped=sum(skipped.values()))
        if count and saved >= count:
            break
    bar.close()
    return CollectStats(n_frames, saved, dict(skipped))
