"""Stream detections to a Rerun viewer (rerun-sdk, ``pip install 'geomdet[viz]'``) or save them as an .rrd file.

Entities (OpenCV camera axes, metres, the depth camera at the origin):

    world/depth_camera           Pinhole of the depth camera; .../depth the DepthImage
    world/color_camera           Pinhole + pose of the colour camera; .../image the colour image,
                                 .../image/boxes the objects' tight boxes (pixels) with labels
    world/objects/points         every object's points, one class id (and colour) per object
    world/objects/boxes          the objects' axis-aligned 3D boxes with labels
    timing/<stage>               per-stage milliseconds (and timing/total)

Timelines: ``frame`` (sequence) and, when known, ``stamp`` (seconds since the epoch).
"""
from __future__ import annotations

import logging
import threading

import numpy as np

from geomdet.frame import Frame
from geomdet.result import Detection

FLUSH_S = 10.0  # longest wait for the viewer / file to take the last frames at close
MAX_POINTS = 60_000  # object points logged per frame (evenly subsampled beyond)
log = logging.getLogger("geomdet.io.rerun")
PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                    [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]], np.uint8)


def _viewer_on_path() -> None:
    """rerun-sdk installs the viewer (``rerun``) beside this interpreter; make spawn find it in an unactivated
    virtualenv."""
    import os
    import shutil
    import sysconfig

    scripts = sysconfig.get_path("scripts")
    if shutil.which("rerun") is None and shutil.which("rerun", path=scripts):
        os.environ["PATH"] = scripts + os.pathsep + os.environ.get("PATH", "")


class ViewerError(RuntimeError):
    """rerun-sdk is missing or the viewer / file cannot be opened."""


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ViewerError("--rerun needs rerun-sdk: pip install 'geomdet[viz]'") from None
    return rr


def object_points(frame: Frame, det: Detection) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points (metres, depth-camera frame) of every object's pixels and (N,) object index (0-based)."""
    if det.labels is None:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
    v, u = np.nonzero((det.labels > 0) & (frame.depth > 0))
    z = frame.depth[v, u]
    pts = frame.camera.depth.deproject(np.stack([u, v], axis=1), z).astype(np.float32)
    return pts, det.labels[v, u].astype(np.int32) - 1


class RerunViewer:
    """One Rerun recording fed with frames and their detections; thread-safe (the service logs from workers).

    spawn: start (or reach) a local viewer; save: write an .rrd file instead; connect: a viewer's gRPC URL.
    """

    def __init__(self, app_id: str = "geomdet", *, spawn: bool = False, save: str | None = None,
                 connect: str | None = None):
        rr = _rerun()
        self.rr = rr
        self.rec = rr.RecordingStream(app_id)
        try:
            if save is not None:
                self.rec.save(save)
            elif connect is not None:
                self.rec.connect_grpc(connect)
            elif spawn:
                _viewer_on_path()
                self.rec.spawn()
            else:
                raise ViewerError("give spawn, save or connect")
        except ViewerError:
            raise
        except Exception as e:  # rerun raises plain exceptions for sinks it cannot open
            raise ViewerError(f"cannot open the Rerun {'file ' + save if save else 'viewer'}: {e}") from None
        self._camera = None
        self._seq = 0
        self._lock = threading.Lock()
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)

    def _log_camera(self, camera) -> None:
        rr = self.rr
        if camera == self._camera:
            return
        self._camera = camera
        d, c = camera.depth, camera.color
        self.rec.log("world/depth_camera", rr.Pinhole(focal_length=[d.fx, d.fy], principal_point=[d.cx, d.cy],
                                                      resolution=[d.width, d.height]), static=True)
        color_pose = np.linalg.inv(camera.depth_to_color)  # colour camera in the depth frame
        self.rec.log("world/color_camera", rr.Transform3D(translation=color_pose[:3, 3], mat3x3=color_pose[:3, :3]),
                     rr.Pinhole(focal_length=[c.fx, c.fy], principal_point=[c.cx, c.cy],
                                resolution=[c.width, c.height]), static=True)

    def log_frame(self, frame: Frame, det: Detection, *, seq: int | None = None, stamp: float | None = None) -> None:
        """Log one frame and what was found in it at time ``seq`` (default: one more than the last) and ``stamp``
        (seconds since the epoch), if given."""
        rr = self.rr
        with self._lock:
            seq = self._seq if seq is None else seq
            self._seq = seq + 1
            self._log_camera(frame.camera)
            self.rec.set_time("frame", sequence=int(seq))
            if stamp is not None:
                self.rec.set_time("stamp", timestamp=float(stamp))
            self.rec.log("world/depth_camera/depth", rr.DepthImage(frame.depth, meter=1.0))
            if frame.color is not None:
                self.rec.log("world/color_camera/image", rr.Image(frame.color))
            labels = [f"{k + 1} {o.label}" + (f" {o.score:.2f}" if o.known else "") for k, o in enumerate(det.objects)]
            colors = PALETTE[np.arange(len(det.objects)) % len(PALETTE)]
            self.rec.log("world/color_camera/image/boxes",
                         rr.Boxes2D(array=np.array([o.box for o in det.objects], np.float32).reshape(-1, 4),
                                    array_format=rr.Box2DFormat.XYXY, labels=labels, colors=colors))
            mins = np.array([o.box_min for o in det.objects], np.float32).reshape(-1, 3)
            maxs = np.array([o.box_max for o in det.objects], np.float32).reshape(-1, 3)
            self.rec.log("world/objects/boxes", rr.Boxes3D(mins=mins, sizes=maxs - mins, labels=labels,
                                                            colors=colors))
            pts, idx = object_points(frame, det)
            if len(pts) > MAX_POINTS:
                keep = np.linspace(0, len(pts) - 1, MAX_POINTS).astype(np.int64)
                pts, idx = pts[keep], idx[keep]
            self.rec.log("world/objects/points", rr.Points3D(pts, colors=PALETTE[idx % len(PALETTE)],
                                                             class_ids=idx, radii=0.002))
            for stage, ms in det.timing_ms.items():
                self.rec.log(f"timing/{stage}", rr.Scalars(float(ms)))

    def close(self) -> None:
        """Flush everything to the viewer or file (waiting at most FLUSH_S); a viewer that went away is reported,
        not raised."""
        with self._lock:
            try:
                self.rec.flush(timeout_sec=FLUSH_S)
            except RuntimeError as e:
                log.warning("Rerun: could not deliver the last logged frames (%s)", str(e).splitlines()[0])
            self.rec.disconnect()

    def __enter__(self) -> "RerunViewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def add_arguments(p) -> None:
    """--rerun / --rerun-save / --rerun-connect, shared by detect and serve."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rerun", action="store_true", help="stream colour, depth, object points, 3D boxes, labels and "
                                                        "timings to a Rerun viewer (spawned if none runs)")
    g.add_argument("--rerun-save", metavar="FILE.rrd", help="save the same to a Rerun recording (headless)")
    g.add_argument("--rerun-connect", metavar="URL", help="stream to a running Rerun viewer's gRPC URL")


def open_viewer(args, app_id: str = "geomdet") -> RerunViewer | None:
    """The viewer the --rerun options ask for, or None."""
    if getattr(args, "rerun_save", None):
        return RerunViewer(app_id, save=args.rerun_save)
    if getattr(args, "rerun_connect", None):
        return RerunViewer(app_id, connect=args.rerun_connect)
    if getattr(args, "rerun", False):
        return RerunViewer(app_id, spawn=True)
    return None
