"""RGB-D frames and their loaders (PNG pairs, organized PCD/PLY)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import CameraModel


class FrameError(ValueError):
    """An image or cloud cannot form a frame for the given camera (wrong size, dtype, unreadable file)."""


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame.

    depth: (H, W) float32 metres on the depth camera's grid; 0 marks an invalid pixel.
    color: (Hc, Wc, 3) uint8 RGB on the colour camera's grid, or None when only depth is known.
    """

    depth: np.ndarray
    color: np.ndarray | None
    camera: CameraModel

    @classmethod
    def from_arrays(cls, depth: np.ndarray, color: np.ndarray | None, camera: CameraModel) -> "Frame":
        """Validate and normalise arrays: uint16 depth is scaled by ``camera.depth_scale``, float depth is metres;
        NaN, inf, zero and negative depths become invalid (0)."""
        depth = np.asarray(depth)
        if depth.ndim != 2:
            raise FrameError(f"depth must be a 2-D image, got shape {depth.shape}")
        if depth.shape != camera.depth.shape:
            raise FrameError(f"depth image is {depth.shape[1]}x{depth.shape[0]} but camera.json says "
                             f"{camera.depth.width}x{camera.depth.height}")
        if depth.dtype == np.uint16:
            metres = depth.astype(np.float32) * np.float32(camera.depth_scale)
        elif depth.dtype in (np.float32, np.float64):
            metres = depth.astype(np.float32, copy=True)
            metres[~np.isfinite(metres) | (metres < 0)] = 0.0
        else:
            raise FrameError(f"depth must be uint16 (scaled by depth_scale) or float32/float64 metres, got {depth.dtype}")
        if color is not None:
            color = np.asarray(color)
            if color.dtype != np.uint8:
                raise FrameError(f"colour image must be uint8, got {color.dtype}")
            if color.ndim != 3 or color.shape[2] != 3:
                raise FrameError(f"colour image must be HxWx3, got shape {color.shape}")
            if color.shape[:2] != camera.color.shape:
                raise FrameError(f"colour image is {color.shape[1]}x{color.shape[0]} but the camera's colour "
                                 f"intrinsics say {camera.color.width}x{camera.color.height}")
            color = np.ascontiguousarray(color)
        return cls(np.ascontiguousarray(metres), color, camera)

    @property
    def n_valid(self) -> int:
        """Number of pixels with a valid depth."""
        return int(np.count_nonzero(self.depth > 0))


def read_color(path: str | Path) -> np.ndarray:
    """Read a colour image as HxWx3 uint8 RGB."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FrameError(f"cannot read colour image {path} (missing or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path) -> np.ndarray:
    """Read a 16-bit depth PNG as HxW uint16 (units given by camera.json's depth_scale)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if img is None:
        raise FrameError(f"cannot read depth image {path} (missing or not an image)")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise FrameError(f"depth image {path} must be single-channel 16-bit, got {img.dtype} shape {img.shape}")
    return img


def load_png_pair(color_path: str | Path | None, depth_path: str | Path, camera: CameraModel) -> Frame:
    """Load a colour PNG/JPEG and a uint16 depth PNG into a Frame."""
    color = read_color(color_path) if color_path is not None else None
    return Frame.from_arrays(read_depth(depth_path), color, camera)


def load_cloud(path: str | Path, camera: CameraModel) -> Frame:
    """Load an organized point cloud (PCD/PLY with width*height points in row order, NaN = invalid) through Open3D.

    Depth is the points' z (metres); colour, if present, becomes the (registered) colour image.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FrameError(f"point cloud not found: {path}")
    pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(pcd.points)
    h, w = camera.depth.shape
    if len(pts) != h * w:
        raise FrameError(f"{path} has {len(pts)} points; an organized cloud for a {w}x{h} camera needs {w * h}")
    depth = pts[:, 2].reshape(h, w).astype(np.float32)
    color = None
    if pcd.has_colors() and camera.registered:
        color = (np.clip(np.asarray(pcd.colors), 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3)
    return Frame.from_arrays(depth, color, camera)


def find_frames(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """List (NAME, NAME-color.png, NAME-depth.png) pairs in a folder, sorted by name (natural order)."""
    import re

    folder = Path(folder)
    if not folder.is_dir():
        raise FrameError(f"frame folder not found: {folder}")
    out = []
    for depth in folder.glob("*-depth.png"):
        name = depth.name[: -len("-depth.png")]
        color = folder / f"{name}-color.png"
        out.append((name, color if color.exists() else None, depth))
    out.sort(key=lambda t: [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", t[0])])
    if not out:
        raise FrameError(f"no NAME-depth.png frames in {folder}")
    return out
