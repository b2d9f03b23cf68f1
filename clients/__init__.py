"""Client library for the geomdet service: numpy + zenoh only (no JAX, Warp, Open3D, onnxruntime or OpenCV).

    from geomdet.clients import DetectClient
    client = DetectClient(camera="cam0", connect=["tcp/127.0.0.1:7447"])
    result = client.detect(color, depth, camera_json)        # -> DetectResult
    nearest = result.nearest("mug")                           # -> Detection | None

The wire format is `geomdet.clients.wire` (docs/wire.md).
"""
from .client import DEFAULT_TIMEOUT, AsyncDetectClient, DetectClient
from .results import Box3D, DetectError, DetectResult, DetectTimeout, Detection, Plane, ServiceBusy, ServiceInfo
from .session import DEFAULT_ENDPOINT, open_session, zenoh_config
from .wire import Keys, WireError, WireFrame, decode_frame, encode_frame

__all__ = ["AsyncDetectClient", "Box3D", "DEFAULT_ENDPOINT", "DEFAULT_TIMEOUT", "DetectClient", "DetectError",
           "DetectResult", "DetectTimeout", "Detection", "Keys", "Plane", "ServiceBusy", "ServiceInfo", "WireError",
           "WireFrame", "decode_frame", "encode_frame", "open_session", "zenoh_config"]
