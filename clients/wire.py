"""The geomdet wire format: frames, errors and key expressions (docs/wire.md is the specification).

A frame message is a 12-byte prefix, a UTF-8 JSON header, then the arrays' bytes in header order::

    magic b"GDET" | version u16 LE | flags u16 LE (0) | header length u32 LE | header JSON | array bytes ...

The decoder checks every field and every size against `WireLimits` before it touches array data, and raises
only `WireError` (code + message). Both sides import this module: the client to encode, the service to decode.
PNG/JPEG arrays need OpenCV, imported only when such an array is encoded or decoded.
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

from geomdet.camera import CameraModel

MAGIC = b"GDET"
VERSION = 1
PREFIX = struct.Struct("<4sHHI")  # magic, version, flags, header length

COLOR_ENCODINGS = ("raw", "png", "jpeg")
DEPTH_ENCODINGS = ("raw", "png")
_DTYPES = {"uint8": np.dtype("<u1"), "uint16": np.dtype("<u2"), "float32": np.dtype("<f4")}
_HEADER_KEYS = {"frame_id", "stamp", "camera", "arrays"}
_ARRAY_KEYS = {"name", "shape", "dtype", "encoding", "nbytes"}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_MAX_SEGMENTS = 256

# Error codes carried in {"code": ..., "message": ...} error replies (docs/wire.md lists their meaning).
ERROR_CODES = ("too_large", "bad_payload", "unsupported_version", "bad_header", "bad_array", "bad_camera",
               "bad_depth", "bad_params", "no_camera", "no_frame", "stale_frame", "bad_frame", "busy",
               "expired", "shutting_down", "internal")


class WireError(ValueError):
    """A message breaks the wire format; ``code`` is one of ERROR_CODES, ``message`` says what and where."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class WireLimits:
    """Bounds the decoder enforces before allocating anything (bytes, pixels). The depth image bounds the
    pipeline's work (max_depth_pixels: 1024x1024, an Azure Kinect's widest depth mode; a RealSense's 1280x720
    fits), so that a frame of pure noise costs well under a second of CPU; colour bounds only its decoding."""

    max_payload_bytes: int = 32 * 1024 * 1024
    max_header_bytes: int = 64 * 1024
    max_side: int = 8192
    max_pixels: int = 3840 * 2160
    max_depth_pixels: int = 1024 * 1024
    max_frame_id_chars: int = 256


@dataclass(frozen=True)
class WireFrame:
    """A decoded frame. ``camera`` is None when the sender asked for the service's stored calibration.

    depth: (H, W) uint16 (units of camera depth_scale) or float32 metres, 0 = invalid; color: (H, W, 3) uint8 RGB.
    stamp: capture time, seconds since the Unix epoch, or None.
    """

    depth: np.ndarray
    color: np.ndarray | None
    camera: CameraModel | None
    frame_id: str = ""
    stamp: float | None = None


@dataclass(frozen=True)
class Keys:
    """Key expressions of one camera's service: ``geomdet/<camera_id>/{detect,frames,info}``, per instance
    ``detect/<instance>`` and the liveliness token ``alive/<instance>``."""

    camera_id: str

    def __post_init__(self):
        cid = self.camera_id
        if not isinstance(cid, str) or not cid or any(c in cid for c in "/*$?#") or cid != cid.strip():
            raise ValueError(f"camera id must be a non-empty key chunk without '/', '*', '$', '?', '#' or "
                             f"surrounding spaces, got {cid!r}")

    @property
    def detect(self) -> str:
        return f"geomdet/{self.camera_id}/detect"

    def detect_on(self, instance: str) -> str:
        return f"geomdet/{self.camera_id}/detect/{instance}"

    @property
    def frames(self) -> str:
        return f"geomdet/{self.camera_id}/frames"

    @property
    def info(self) -> str:
        return f"geomdet/{self.camera_id}/info"

    @property
    def alive_all(self) -> str:
        return f"geomdet/{self.camera_id}/alive/*"

    def alive(self, instance: str) -> str:
        return f"geomdet/{self.camera_id}/alive/{instance}"


# ---------------------------------------------------------------------------------------------- encoding


def encode_frame(color: np.ndarray | None, depth: np.ndarray, camera=None, *, frame_id: str = "",
                 stamp: float | None = None, color_encoding: str = "raw", depth_encoding: str = "raw",
                 jpeg_quality: int = 90) -> bytes:
    """Build a frame message.

    color: (H, W, 3) uint8 RGB or None; depth: (H, W) uint16 (camera depth_scale units) or float32 metres;
    camera: a camera.json dict, a `CameraModel`, or None to use the service's stored calibration.
    Raises WireError (code ``bad_array`` / ``bad_camera`` / ``bad_header``) on inputs the service would refuse.
    """
    cam = _camera_model(camera) if camera is not None else None
    if not isinstance(frame_id, str) or len(frame_id) > WireLimits.max_frame_id_chars:
        raise WireError("bad_header", f"frame_id must be a string of at most {WireLimits.max_frame_id_chars} chars")
    if not _valid_stamp(stamp):
        raise WireError("bad_header", f"stamp must be a finite number of seconds or None, got {stamp!r}")
    depth = np.asarray(depth)
    if depth.dtype == np.float64:
        depth = depth.astype(np.float32)
    if depth.ndim != 2 or depth.dtype.name not in ("uint16", "float32"):
        raise WireError("bad_array", f"depth must be HxW uint16 or float32, got {depth.dtype} shape {depth.shape}")
    if depth.dtype == np.float32:
        _check_depth_values(depth)
    arrays = []
    if color is not None:
        color = np.asarray(color)
        if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
            raise WireError("bad_array", f"color must be HxWx3 uint8 RGB, got {color.dtype} shape {color.shape}")
        arrays.append(("color", color, _pick(color_encoding, COLOR_ENCODINGS, "color")))
    arrays.append(("depth", depth, _pick(depth_encoding, DEPTH_ENCODINGS, "depth")))
    if depth_encoding == "png" and depth.dtype != np.uint16:
        raise WireError("bad_array", "PNG depth must be uint16; send float32 depth raw")
    if cam is not None:
        _check_against_camera(cam, depth.shape, color.shape if color is not None else None)
    blobs, entries = [], []
    for name, arr, enc in arrays:
        data = _encode_array(arr, enc, jpeg_quality)
        blobs.append(data)
        entries.append({"name": name, "shape": list(arr.shape), "dtype": arr.dtype.name, "encoding": enc,
                        "nbytes": len(data)})
    header = {"frame_id": frame_id, "stamp": None if stamp is None else float(stamp),
              "camera": cam.to_dict() if cam is not None else None, "arrays": entries}
    hbytes = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([PREFIX.pack(MAGIC, VERSION, 0, len(hbytes)), hbytes, *blobs])


def _pick(encoding: str, allowed: tuple[str, ...], name: str) -> str:
    if encoding not in allowed:
        raise WireError("bad_array", f"{name} encoding must be one of {', '.join(allowed)}, got {encoding!r}")
    return encoding


def _encode_array(arr: np.ndarray, encoding: str, jpeg_quality: int) -> bytes:
    if encoding == "raw":
        return np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<")).tobytes()
    cv2 = _cv2()
    img = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR) if arr.ndim == 3 else arr
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
    else:
        ok, buf = cv2.imencode(".png", img, [int(cv2.IMWRITE_PNG_COMPRESSION), 1])
    if not ok:
        raise WireError("bad_array", f"OpenCV could not {encoding}-encode an array of shape {arr.shape}")
    return buf.tobytes()


def _cv2():
    try:
        import cv2
    except ImportError:
        raise WireError("bad_array", "PNG/JPEG arrays need opencv-python(-headless); use encoding 'raw'") from None
    return cv2


# ---------------------------------------------------------------------------------------------- decoding


def decode_frame(payload: bytes | bytearray | memoryview, limits: WireLimits = WireLimits()) -> WireFrame:
    """Parse and validate a frame message; raises only WireError."""
    data = memoryview(payload).cast("B")
    n = len(data)
    if n > limits.max_payload_bytes:
        raise WireError("too_large", f"payload is {n} bytes, the limit is {limits.max_payload_bytes}")
    if n < PREFIX.size:
        raise WireError("bad_payload", f"payload is {n} bytes, shorter than the {PREFIX.size}-byte prefix")
    magic, version, flags, hlen = PREFIX.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError("bad_payload", f"not a geomdet frame: magic is {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireError("unsupported_version", f"wire version {version}; this side speaks version {VERSION}")
    if flags != 0:
        raise WireError("bad_payload", f"flags must be 0 in version {VERSION}, got {flags}")
    if hlen > limits.max_header_bytes:
        raise WireError("bad_header", f"header is {hlen} bytes, the limit is {limits.max_header_bytes}")
    if PREFIX.size + hlen > n:
        raise WireError("bad_payload", f"truncated: header needs {hlen} bytes, only {n - PREFIX.size} follow")
    header = _parse_json(data[PREFIX.size:PREFIX.size + hlen])
    specs = _parse_arrays(header.get("arrays"), limits)
    body = data[PREFIX.size + hlen:]
    need = sum(s.nbytes for s in specs)
    if len(body) != need:
        what = "truncated" if len(body) < need else "trailing bytes"
        raise WireError("bad_payload", f"{what}: header declares {need} array bytes, payload carries {len(body)}")
    frame_id = header.get("frame_id", "")
    if not isinstance(frame_id, str) or len(frame_id) > limits.max_frame_id_chars:
        raise WireError("bad_header", f"frame_id must be a string of at most {limits.max_frame_id_chars} chars")
    stamp = header.get("stamp")
    if not _valid_stamp(stamp):
        raise WireError("bad_header", f"stamp must be a finite number of seconds or null, got {stamp!r}")
    camera = header.get("camera")
    cam = _camera_model(camera) if camera is not None else None
    shapes = {s.name: s.shape for s in specs}
    if cam is not None:
        _check_against_camera(cam, shapes["depth"], shapes.get("color"))
    arrays, offset = {}, 0
    for s in specs:
        arrays[s.name] = _decode_array(s, body[offset:offset + s.nbytes])
        offset += s.nbytes
    if arrays["depth"].dtype == np.float32:
        _check_depth_values(arrays["depth"])
    return WireFrame(arrays["depth"], arrays.get("color"), cam, frame_id, None if stamp is None else float(stamp))


@dataclass(frozen=True)
class _ArraySpec:
    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    encoding: str
    nbytes: int


def _parse_json(raw: memoryview) -> dict:
    try:
        header = json.loads(bytes(raw).decode("utf-8"))
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise WireError("bad_header", f"header is not UTF-8 JSON: {str(e)[:200]}") from None
    if not isinstance(header, dict):
        raise WireError("bad_header", f"header must be a JSON object, got {type(header).__name__}")
    unknown = set(header) - _HEADER_KEYS
    if unknown:
        raise WireError("bad_header", f"unknown header field(s): {', '.join(sorted(map(repr, unknown)))[:200]}")
    return header


def _parse_arrays(arrays, limits: WireLimits) -> list[_ArraySpec]:
    if not isinstance(arrays, list) or not 1 <= len(arrays) <= 2:
        raise WireError("bad_header", "header 'arrays' must be a list of 1 or 2 array descriptions")
    specs = []
    for i, a in enumerate(arrays):
        where = f"arrays[{i}]"
        if not isinstance(a, dict) or set(a) != _ARRAY_KEYS:
            raise WireError("bad_header", f"{where} must be an object with exactly the fields "
                                          f"{', '.join(sorted(_ARRAY_KEYS))}")
        name, shape, dtype, enc, nbytes = a["name"], a["shape"], a["dtype"], a["encoding"], a["nbytes"]
        if name not in ("color", "depth") or any(s.name == name for s in specs):
            raise WireError("bad_header", f"{where} name must be 'color' or 'depth', each at most once, got {name!r}")
        allowed = COLOR_ENCODINGS if name == "color" else DEPTH_ENCODINGS
        if enc not in allowed:
            raise WireError("bad_array", f"{name} encoding must be one of {', '.join(allowed)}, got {enc!r}"[:300])
        dtypes = ("uint8",) if name == "color" else ("uint16",) if enc == "png" else ("uint16", "float32")
        if dtype not in dtypes:
            raise WireError("bad_array", f"{name} ({enc}) dtype must be {' or '.join(dtypes)}, got {dtype!r}"[:300])
        ndim = 3 if name == "color" else 2
        if (not isinstance(shape, list) or len(shape) != ndim
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in shape)):
            raise WireError("bad_array", f"{name} shape must be a list of {ndim} integers, got {shape!r}"[:300])
        if name == "color" and shape[2] != 3:
            raise WireError("bad_array", f"color shape must be [H, W, 3], got {shape}")
        h, w = shape[0], shape[1]
        most = limits.max_pixels if name == "color" else min(limits.max_pixels, limits.max_depth_pixels)
        if not (1 <= h <= limits.max_side and 1 <= w <= limits.max_side) or h * w > most:
            raise WireError("bad_array", f"{name} is {w}x{h}; sides must be 1..{limits.max_side} and at most "
                                         f"{most} pixels"[:300])
        if isinstance(nbytes, bool) or not isinstance(nbytes, int) or not 0 <= nbytes <= limits.max_payload_bytes:
            raise WireError("bad_array", f"{name} nbytes must be an integer in 0..{limits.max_payload_bytes}")
        dt = _DTYPES[dtype]
        raw_size = h * w * (3 if name == "color" else 1) * dt.itemsize
        if enc == "raw" and nbytes != raw_size:
            raise WireError("bad_array", f"raw {name} {dtype} {shape} needs {raw_size} bytes, header says {nbytes}")
        specs.append(_ArraySpec(name, tuple(shape), dt, enc, nbytes))
    if not any(s.name == "depth" for s in specs):
        raise WireError("bad_header", "a frame needs a 'depth' array")
    return specs


def _decode_array(spec: _ArraySpec, data: memoryview) -> np.ndarray:
    if spec.encoding == "raw":
        return np.frombuffer(data, dtype=spec.dtype).reshape(spec.shape).astype(spec.dtype.newbyteorder("="))
    if spec.encoding == "png":
        w, h, bits, kind = _png_header(data, spec.name)
        want_bits, want_kind = (16, 0) if spec.name == "depth" else (8, 2)
        if (bits, kind) != (want_bits, want_kind):
            want = f"{want_bits}-bit {'grey' if want_kind == 0 else 'RGB'}"
            raise WireError("bad_array", f"{spec.name} PNG must be {want}, got bit depth {bits}, colour type {kind}")
    else:
        w, h, bits, channels = _jpeg_header(data)
        if (bits, channels) != (8, 3):
            raise WireError("bad_array", f"color JPEG must be 8-bit, 3 channels, got {bits}-bit, {channels} channels")
    if (h, w) != spec.shape[:2]:
        raise WireError("bad_array", f"{spec.name} {spec.encoding} image is {w}x{h}, header says "
                                     f"{spec.shape[1]}x{spec.shape[0]}")
    cv2 = _cv2()
    flag = cv2.IMREAD_UNCHANGED if spec.name == "depth" else cv2.IMREAD_COLOR
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    except cv2.error as e:
        raise WireError("bad_array", f"{spec.name} {spec.encoding} data does not decode: {str(e)[:200]}") from None
    if img is None or img.shape != spec.shape or img.dtype != spec.dtype:
        raise WireError("bad_array", f"{spec.name} {spec.encoding} data does not decode to "
                                     f"{spec.dtype.name} {list(spec.shape)}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if spec.name == "color" else img


def _png_header(data: memoryview, name: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk."""
    if len(data) < 33 or bytes(data[:8]) != _PNG_SIGNATURE or bytes(data[12:16]) != b"IHDR":
        raise WireError("bad_array", f"{name} data is not a PNG (bad signature or IHDR)")
    w, h = struct.unpack_from(">II", data, 16)
    return w, h, data[24], data[25]


def _jpeg_header(data: memoryview) -> tuple[int, int, int, int]:
    """(width, height, precision, components) from a JPEG's start-of-frame segment."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise WireError("bad_array", "color data is not a JPEG (no SOI marker)")
    i = 2
    for _ in range(_JPEG_MAX_SEGMENTS):
        if i + 1 >= n or data[i] != 0xFF:
            break
        fill = 0
        while i + 1 < n and data[i + 1] == 0xFF and fill < 64:
            i, fill = i + 1, fill + 1  # fill bytes before a marker
        marker = data[i + 1] if i + 1 < n else 0xFF
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xFF, 0xD9, 0xDA) or i + 4 > n:
            break
        (seg,) = struct.unpack_from(">H", data, i + 2)
        if seg < 2 or i + 2 + seg > n:
            break
        if marker in _JPEG_SOF:
            if seg < 8:
                break
            h, w = struct.unpack_from(">HH", data, i + 5)
            return w, h, data[i + 4], data[i + 9]
        i += 2 + seg
    raise WireError("bad_array", "color JPEG has no readable start-of-frame header")


def _valid_stamp(stamp) -> bool:
    """None or a finite number of seconds that fits a float (JSON integers have no size limit)."""
    if stamp is None:
        return True
    if not isinstance(stamp, (int, float)) or isinstance(stamp, bool):
        return False
    try:
        return math.isfinite(float(stamp))
    except OverflowError:
        return False


def _check_depth_values(depth: np.ndarray) -> None:
    bad = int(np.count_nonzero(~np.isfinite(depth) | (depth < 0)))
    if bad:
        raise WireError("bad_depth", f"float depth has {bad} NaN, infinite or negative value(s); "
                                     f"mark invalid pixels with 0")


def _camera_model(camera) -> CameraModel:
    if isinstance(camera, CameraModel):
        return camera
    if not isinstance(camera, dict):
        to_dict = getattr(camera, "to_dict", None)
        if to_dict is None:
            raise WireError("bad_camera", f"camera must be a camera.json object, got {type(camera).__name__}")
        camera = to_dict()
    try:
        return CameraModel.from_dict(camera)
    except (ValueError, TypeError, OverflowError, ArithmeticError) as e:
        raise WireError("bad_camera", str(e)[:300]) from None


def _check_against_camera(cam: CameraModel, depth_shape, color_shape) -> None:
    if tuple(depth_shape) != cam.depth.shape:
        raise WireError("bad_camera", f"depth is {depth_shape[1]}x{depth_shape[0]} but the camera says "
                                      f"{cam.depth.width}x{cam.depth.height}")
    if color_shape is not None and tuple(color_shape[:2]) != cam.color.shape:
        raise WireError("bad_camera", f"color is {color_shape[1]}x{color_shape[0]} but the camera's colour "
                                      f"intrinsics say {cam.color.width}x{cam.color.height}")


# ---------------------------------------------------------------------------------------------- errors


def encode_error(code: str, message: str, retry_after_ms: int | None = None) -> bytes:
    """The payload of an error reply: ``{"code": ..., "message": ...}`` as UTF-8 JSON, with ``retry_after_ms``
    (when to ask again, milliseconds) where given."""
    d = {"code": code, "message": message}
    if retry_after_ms is not None:
        d["retry_after_ms"] = int(retry_after_ms)
    return json.dumps(d).encode()


MAX_RETRY_AFTER_S = 10.0
"""Longest ``retry_after_ms`` a client honours (seconds); a larger one is taken as this."""


def decode_retry_after(payload: bytes) -> float | None:
    """Seconds an error reply's ``retry_after_ms`` asks the client to wait (at most MAX_RETRY_AFTER_S), or None
    when it has none or not a positive finite number."""
    try:
        v = float(json.loads(bytes(payload).decode("utf-8"))["retry_after_ms"]) / 1e3
    except (ValueError, KeyError, TypeError, OverflowError):
        return None
    return min(v, MAX_RETRY_AFTER_S) if v > 0 and math.isfinite(v) else None


def decode_error(payload: bytes) -> tuple[str, str]:
    """(code, message) of an error reply; tolerates errors not produced by a geomdet service."""
    try:
        d = json.loads(bytes(payload).decode("utf-8"))
        return str(d["code"]), str(d["message"])
    except (ValueError, KeyError, TypeError):
        return "remote_error", bytes(payload).decode("utf-8", "replace")[:1000]
