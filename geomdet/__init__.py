"""geomdet: geometry-based region proposals and CNN recognition for tabletop objects (Broad & Argall)."""
from .camera import CameraError, CameraModel, Intrinsics
from .frame import Frame, FrameError, load_cloud, load_png_pair
from .result import DetectedObject, Detection, Plane

__version__ = "0.1.0"

__all__ = ["CameraError", "CameraModel", "Intrinsics", "Frame", "FrameError", "load_cloud", "load_png_pair",
           "DetectedObject", "Detection", "Plane", "Pipeline", "ProposalConfig"]


def __getattr__(name):
    if name in ("Pipeline", "ProposalConfig"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(name)
