"""The frame wire format: round trips, every validation error, and fuzzing of the decoder."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geomdet.camera import CameraModel
from geomdet.clients import wire
from geomdet.clients.wire import WireError, WireLimits, decode_frame, encode_frame
from geomdet.frame import read_color, read_depth

MOSD = Path(__file__).resolve().parent.parent / "geomdet" / "data" / "mosd"


@pytest.fixture(scope="module")
def real():
    cam = json.loads((MOSD / "camera.json").read_text())
    return read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png"), cam


def split(payload: bytes) -> tuple[dict, bytes]:
    _, _, _, hlen = wire.PREFIX.unpack_from(payload)
    return json.loads(payload[12:12 + hlen]), payload[12 + hlen:]


def join(header: dict, body: bytes, version: int = wire.VERSION, flags: int = 0) -> bytes:
    h = json.dumps(header).encode()
    return wire.PREFIX.pack(wire.MAGIC, version, flags, len(h)) + h + body


def code_of(payload, limits: WireLimits | None = None) -> str:
    with pytest.raises(WireError) as e:
        decode_frame(payload, limits or WireLimits())
    assert e.value.message
    return e.value.code


def test_raw_round_trip_is_exact(real):
    color, depth, cam = real
    f = decode_frame(encode_frame(color, depth, cam, frame_id="learn0", stamp=12.5))
    assert np.array_equal(f.depth, depth) and f.depth.dtype == np.uint16
    assert np.array_equal(f.color, color)
    assert f.frame_id == "learn0" and f.stamp == 12.5
    assert f.camera.to_dict() == CameraModel.from_dict(cam).to_dict()
    f.depth[0, 0] = 1  # decoded arrays are the receiver's own, writable copies


def test_float_depth_without_colour_or_camera():
    depth = np.full((48, 64), 0.8, np.float32)
    depth[0] = 0.0
    f = decode_frame(encode_frame(None, depth))
    assert f.color is None and f.camera is None and f.stamp is None
    assert f.depth.dtype == np.float32 and np.array_equal(f.depth, depth)


def test_compressed_round_trip(real):
    color, depth, cam = real
    payload = encode_frame(color, depth, cam, color_encoding="jpeg", depth_encoding="png")
    assert len(payload) < 0.3 * (color.nbytes + depth.nbytes)
    f = decode_frame(payload)
    assert np.array_equal(f.depth, depth)  # PNG is lossless
    assert np.abs(f.color.astype(int) - color).mean() < 4  # JPEG is not; RGB order survives
    f = decode_frame(encode_frame(color, depth, cam, color_encoding="png"))
    assert np.array_equal(f.color, color)


def test_header_is_documented_json(real):
    color, depth, cam = real
    header, body = split(encode_frame(color, depth, cam, frame_id="a"))
    assert set(header) == {"frame_id", "stamp", "camera", "arrays"}
    assert [a["name"] for a in header["arrays"]] == ["color", "depth"]
    assert header["arrays"][1] == {"name": "depth", "shape": [480, 640], "dtype": "uint16", "encoding": "raw",
                                   "nbytes": 640 * 480 * 2}
    assert len(body) == color.nbytes + depth.nbytes


@pytest.mark.parametrize("mutate, code", [
    (lambda p: p[:5], "bad_payload"),
    (lambda p: p[:-1], "bad_payload"),
    (lambda p: p + b"\0", "bad_payload"),
    (lambda p: b"GIF8" + p[4:], "bad_payload"),
    (lambda p: p[:4] + struct.pack("<H", 9) + p[6:], "unsupported_version"),
    (lambda p: p[:6] + struct.pack("<H", 1) + p[8:], "bad_payload"),
    (lambda p: p[:8] + struct.pack("<I", 10 ** 9) + p[12:], "bad_header"),
    (lambda p: p[:8] + struct.pack("<I", 60000) + p[12:100], "bad_payload"),
    (lambda p: b"\xff" * 200, "bad_payload"),
    (lambda p: b"", "bad_payload"),
])
def test_corrupt_prefix_or_length(real, mutate, code):
    color, depth, cam = real
    assert code_of(mutate(encode_frame(color[:48, :64].copy(), depth[:48, :64].copy()))) == code


def _edit(payload: bytes, fn) -> bytes:
    header, body = split(payload)
    out = fn(header, body)
    return join(*out) if isinstance(out, tuple) else join(header, body)


@pytest.mark.parametrize("fn, code", [
    (lambda h, b: h["arrays"][1].update(shape=[48, 65]), "bad_array"),         # wrong shape for the bytes
    (lambda h, b: h["arrays"][1].update(shape=[48]), "bad_array"),
    (lambda h, b: h["arrays"][0].update(shape=[48, 64, 4]), "bad_array"),
    (lambda h, b: h["arrays"][1].update(shape=[48.0, 64]), "bad_array"),
    (lambda h, b: h["arrays"][1].update(dtype="int32"), "bad_array"),          # wrong dtype
    (lambda h, b: h["arrays"][0].update(dtype="uint16"), "bad_array"),
    (lambda h, b: h["arrays"][1].update(dtype="float32"), "bad_array"),        # float32 needs 4 bytes/pixel
    (lambda h, b: h["arrays"][1].update(shape=[100000, 100000]), "bad_array"),  # absurd sizes
    (lambda h, b: h["arrays"][1].update(shape=[-48, 64]), "bad_array"),
    (lambda h, b: h["arrays"][1].update(nbytes=2 ** 62), "bad_array"),
    (lambda h, b: h["arrays"][1].update(nbytes=True), "bad_array"),
    (lambda h, b: h["arrays"][1].update(encoding="jpeg"), "bad_array"),
    (lambda h, b: h["arrays"][1].update(encoding="gzip"), "bad_array"),
    (lambda h, b: h["arrays"][1].update(name="color"), "bad_header"),
    (lambda h, b: h["arrays"][1].update(extra=1), "bad_header"),
    (lambda h, b: h["arrays"].pop(1), "bad_header"),                            # no depth
    (lambda h, b: h.update(arrays=[]), "bad_header"),
    (lambda h, b: h.update(arrays="depth"), "bad_header"),
    (lambda h, b: h.pop("arrays"), "bad_header"),
    (lambda h, b: h.update(frameid="x"), "bad_header"),                         # unknown field
    (lambda h, b: h.update(frame_id=7), "bad_header"),
    (lambda h, b: h.update(frame_id="x" * 1000), "bad_header"),
    (lambda h, b: h.update(stamp="now"), "bad_header"),
    (lambda h, b: h.update(stamp=float("inf")), "bad_header"),
    (lambda h, b: h.update(camera=[1, 2]), "bad_camera"),
    (lambda h, b: h.update(camera={"width": 64}), "bad_camera"),
    (lambda h, b: h.update(camera={"width": 64, "height": 48, "fx": 0, "fy": 50, "cx": 1, "cy": 1}), "bad_camera"),
    (lambda h, b: h.update(camera={"width": 640, "height": 480, "fx": 5, "fy": 5, "cx": 1, "cy": 1}), "bad_camera"),
    (lambda h, b: h.update(camera={"width": 64, "height": 48, "fx": 5, "fy": 5, "cx": 1, "cy": 1,
                                   "depth_to_color": [[1, 0], [0, 1]]}), "bad_camera"),
])
def test_bad_header_fields(fn, code):
    cam = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
    good = encode_frame(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.uint16), cam)
    decode_frame(good)
    assert code_of(_edit(good, fn)) == code


@pytest.mark.parametrize("header", [b"{", b"[]", b"\xff\xfe", b"null", b"[" * 5000 + b"]" * 5000,
                                    b'{"arrays": 1' + b"1" * 5000 + b"}"])
def test_header_not_an_object(header):
    assert code_of(wire.PREFIX.pack(wire.MAGIC, 1, 0, len(header)) + header) == "bad_header"


def test_nan_and_negative_depth_are_refused():
    for bad in (np.nan, np.inf, -0.5):
        depth = np.full((8, 8), 1.0, np.float32)
        depth[3, 4] = bad
        with pytest.raises(WireError) as e:
            encode_frame(None, depth)
        assert e.value.code == "bad_depth"
        header = {"arrays": [{"name": "depth", "shape": [8, 8], "dtype": "float32", "encoding": "raw", "nbytes": 256}]}
        assert code_of(join(header, depth.tobytes())) == "bad_depth"  # built by hand: the encoder refuses it


def test_payload_limit_is_checked_first(real):
    color, depth, cam = real
    payload = encode_frame(color, depth, cam)
    assert code_of(payload, WireLimits(max_payload_bytes=len(payload) - 1)) == "too_large"
    assert code_of(b"\0" * 100, WireLimits(max_payload_bytes=99)) == "too_large"
    assert code_of(payload, WireLimits(max_pixels=640 * 480 - 1)) == "bad_array"


def test_compressed_headers_must_match_declared_shape(real):
    color, depth, cam = real
    small = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
    p = encode_frame(color[:48, :64].copy(), depth[:48, :64].copy(), small, color_encoding="jpeg",
                     depth_encoding="png")
    header, body = split(p)
    for i in (0, 1):
        h = json.loads(json.dumps(header))
        h["arrays"][i]["shape"][0] = 47  # the image inside says 48 rows
        h["camera"] = None
        assert code_of(join(h, body)) == "bad_array"
    n0 = header["arrays"][0]["nbytes"]
    garbled = body[:20] + bytes(len(body[20:n0])) + body[n0:]  # JPEG header intact, entropy data zeroed
    decode_or_error(join(header, garbled))
    png8 = header["arrays"][1]
    h = json.loads(json.dumps(header))
    h["arrays"] = [h["arrays"][0], {**png8, "nbytes": n0}]  # depth "PNG" that is really the JPEG
    assert code_of(join(h, body[:n0] + body[:n0])) == "bad_array"


def decode_or_error(payload: bytes):
    """Decoding either succeeds with consistent arrays or raises WireError, nothing else."""
    try:
        f = decode_frame(payload)
    except WireError as e:
        assert e.code in wire.ERROR_CODES and isinstance(e.message, str)
        return None
    assert f.depth.ndim == 2 and f.depth.dtype in (np.uint16, np.float32)
    if f.color is not None:
        assert f.color.dtype == np.uint8 and f.color.shape[2] == 3
    return f


def test_encoder_refuses_what_the_decoder_would():
    cam = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
    depth = np.ones((48, 64), np.uint16)
    for kwargs, code in [(dict(color=np.zeros((48, 64), np.uint8)), "bad_array"),
                         (dict(color=np.zeros((48, 64, 3), np.float32)), "bad_array"),
                         (dict(depth=np.ones((48, 64), np.int32)), "bad_array"),
                         (dict(depth=np.ones((2, 48, 64), np.uint16)), "bad_array"),
                         (dict(depth=np.ones((40, 64), np.uint16)), "bad_camera"),
                         (dict(camera={"width": 64}), "bad_camera"),
                         (dict(camera="camera.json"), "bad_camera"),
                         (dict(depth_encoding="jpeg"), "bad_array"),
                         (dict(depth=np.ones((48, 64), np.float32), depth_encoding="png"), "bad_array"),
                         (dict(frame_id=5), "bad_header"), (dict(stamp=float("nan")), "bad_header")]:
        args = dict(color=None, depth=depth, camera=cam) | kwargs
        with pytest.raises(WireError) as e:
            encode_frame(args.pop("color"), args.pop("depth"), args.pop("camera"), **args)
        assert e.value.code == code, kwargs


def test_camera_model_is_accepted(real):
    color, depth, cam = real
    model = CameraModel.from_dict(cam)
    assert decode_frame(encode_frame(color, depth, model)).camera.to_dict() == model.to_dict()


def test_error_payloads():
    assert wire.decode_error(wire.encode_error("busy", "all workers busy")) == ("busy", "all workers busy")
    assert wire.decode_error(b"Timeout") == ("remote_error", "Timeout")


def test_keys():
    k = wire.Keys("cam0")
    assert (k.detect, k.frames, k.info, k.alive("z")) == ("geomdet/cam0/detect", "geomdet/cam0/frames",
                                                          "geomdet/cam0/info", "geomdet/cam0/alive/z")
    for bad in ("", "a/b", "*", "cam$", " cam"):
        with pytest.raises(ValueError):
            wire.Keys(bad)


# -- fuzzing: whatever the bytes, the decoder answers with a frame or a WireError -----------------------------

SMALL_CAM = {"width": 16, "height": 12, "fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5}
SEEDS = [encode_frame(np.full((12, 16, 3), 100, np.uint8), np.full((12, 16), 900, np.uint16), SMALL_CAM,
                      frame_id="s", stamp=1.0, color_encoding=ce, depth_encoding=de)
         for ce, de in (("raw", "raw"), ("jpeg", "png"), ("png", "raw"))]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
json_scalars = st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats() | st.text(max_size=8)
json_values = st.recursive(json_scalars,
                           lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                           max_leaves=12)


@FUZZ
@given(st.binary(max_size=2048))
def test_fuzz_random_bytes(data):
    decode_or_error(data)
    decode_or_error(wire.MAGIC + data)
    decode_or_error(wire.PREFIX.pack(wire.MAGIC, 1, 0, len(data)) + data)


@FUZZ
@given(st.sampled_from(SEEDS), st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(0, 255)), min_size=1,
                                        max_size=8), st.integers(0, 10 ** 6))
def test_fuzz_mutated_frames(seed, flips, cut):
    data = bytearray(seed)
    for pos, value in flips:
        data[pos % len(data)] = value
    decode_or_error(bytes(data))
    decode_or_error(bytes(data[:cut % (len(data) + 1)]))


@FUZZ
@given(st.sampled_from(SEEDS), st.sampled_from(["frame_id", "stamp", "camera", "arrays", "extra"]), json_values,
       st.integers(0, 1), st.sampled_from(["name", "shape", "dtype", "encoding", "nbytes", "x"]), json_values)
def test_fuzz_header_values(seed, key, value, index, akey, avalue):
    header, body = split(seed)
    decode_or_error(join({**header, key: value}, body))
    arrays = json.loads(json.dumps(header["arrays"]))
    arrays[index % len(arrays)][akey] = avalue
    decode_or_error(join({**header, "arrays": arrays}, body))


@FUZZ
@given(st.integers(0, 2 ** 16 - 1), st.integers(0, 2 ** 16 - 1), st.lists(st.integers(-5, 70000), min_size=0,
                                                                          max_size=4), st.integers(-5, 10 ** 7))
def test_fuzz_shapes_and_sizes(version, flags, shape, nbytes):
    header = {"arrays": [{"name": "depth", "shape": shape, "dtype": "uint16", "encoding": "raw", "nbytes": nbytes}]}
    body = bytes(min(max(nbytes, 0), 4096))
    decode_or_error(join(header, body, version=version, flags=flags))
    decode_or_error(join(header, body))
