"""The client library against a real service over loopback zenoh: results equal the in-process pipeline, latest
frames, async, errors, restarts, and the arm-controller example."""
from __future__ import annotations

import asyncio
import contextlib
import io
import json
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import pytest

from geomdet.camera import CameraModel
from geomdet.clients import (AsyncDetectClient, DetectClient, DetectError, DetectResult, DetectTimeout, Detection,
                             open_session)
from geomdet.clients.examples import arm_controller
from geomdet.clients.replay import load_frames, replay
from geomdet.frame import Frame
from geomdet.pipeline import Pipeline, ProposalConfig
from geomdet.service.server import DetectService, ServiceConfig
from loopback import MOSD, WAIT, free_endpoint



@pytest.fixture(scope="module")
def recorded():
    return load_frames(MOSD)


@pytest.fixture(scope="module")
def pipeline():
    pipe = Pipeline(ProposalConfig(), device="cpu")
    pipe.warmup()
    return pipe


@contextmanager
def serving(pipes, endpoint=None, **config):
    endpoint = endpoint or free_endpoint()
    session = open_session(listen=[endpoint])
    service = DetectService(session, pipes, ServiceConfig(**config)).start()
    try:
        yield service, endpoint
    finally:
        service.close()
        session.close()


@pytest.fixture(scope="module")
def service(pipeline):
    with serving([pipeline]) as served:
        yield served


@pytest.fixture()
def client(service):
    with DetectClient(connect=[service[1]], timeout=WAIT) as c:
        c.wait_for_service(WAIT)
        yield c


@pytest.mark.slow
def test_importing_the_client_loads_no_heavy_module():
    code = ("import sys, geomdet.clients, geomdet.clients.client, geomdet.clients.wire, geomdet.clients.results\n"
            "heavy = ('jax', 'warp', 'open3d', 'onnxruntime', 'cv2', 'geomdet.pipeline', 'geomdet.kernels')\n"
            "print([m for m in sys.modules if m.split('.')[0] in heavy or m in heavy])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize("name", ["learn0", "learn36", "learn42"])
def test_round_trip_equals_the_in_process_pipeline(client, pipeline, recorded, name):
    cam, frames = recorded
    _, color, depth = next(f for f in frames if f[0] == name)
    result = client.detect(color, depth, cam, frame_id=name, stamp=123.25)
    expected = pipeline.detect(Frame.from_arrays(depth, color, CameraModel.from_dict(cam))).to_dict()
    assert result.raw["objects"] == expected["objects"] and result.raw["plane"] == expected["plane"]
    assert result.objects == tuple(Detection.from_dict(o) for o in expected["objects"]) and result.objects
    assert (result.frame_id, result.stamp, result.age_s) == (name, 123.25, None)
    assert result.plane.normal == tuple(expected["plane"]["normal"]) and result.latency_ms > 0
    obj = result.objects[0]
    assert obj.label == "object" and not obj.known and len(obj.box) == 4 and obj.box3d.min[2] <= obj.position[2]


def test_compressed_frames_and_camera_objects(client, recorded):
    cam, frames = recorded
    _, color, depth = frames[0]
    raw = client.detect(color, depth, cam)
    png = client.detect(color, depth, CameraModel.from_dict(cam), color_encoding="png", depth_encoding="png")
    jpeg = client.detect(color, depth, cam, color_encoding="jpeg", depth_encoding="png")
    assert png.objects == raw.objects == jpeg.objects  # geometry sees the same lossless depth


def test_filters(client, recorded):
    cam, frames = recorded
    _, color, depth = frames[0]
    assert len(client.detect(color, depth, cam, classes=["object"]).objects) == len(
        client.detect(color, depth, cam).objects)
    assert client.detect(color, depth, cam, classes=["mug", "bowl"]).objects == ()
    assert client.detect(color, depth, cam, min_score=0.5).objects == ()  # unclassified objects score 0


def test_detect_latest_after_publishing(pipeline, recorded):
    cam, frames = recorded
    with serving([pipeline]) as (svc, ep), DetectClient(connect=[ep], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        with pytest.raises(DetectError) as e:
            client.detect_latest()
        assert e.value.code == "no_frame"
        name, color, depth = frames[2]
        result = _latest(client, lambda: client.publish_frame(color, depth, cam, frame_id=name, stamp=5.0))
        assert (result.frame_id, result.stamp) == (name, 5.0) and 0 <= result.age_s < WAIT
        assert result.objects == client.detect(color, depth, cam).objects
        threading.Event().wait(0.05)
        with pytest.raises(DetectError) as e:
            client.detect_latest(max_age=0.001)
        assert e.value.code == "stale_frame" and "old" in e.value.message


class Counted:
    """A pipeline that counts its detects."""

    def __init__(self, pipeline):
        self.pipeline, self.device, self.calls = pipeline, pipeline.device, 0

    def detect(self, frame):
        self.calls += 1
        return self.pipeline.detect(frame)


def test_detect_latest_computes_each_published_frame_once(pipeline, recorded):
    cam, frames = recorded
    counted = Counted(pipeline)
    with serving([counted]) as (svc, ep), DetectClient(connect=[ep], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        (a, ca, da), (b, cb, db) = frames[0][:3], frames[1][:3]
        first = _latest(client, lambda: client.publish_frame(ca, da, cam, frame_id=a))
        again = [client.detect_latest() for _ in range(4)]  # faster than the camera: the same frame's reply
        assert counted.calls == 1
        assert all(r.objects == first.objects and r.frame_id == a and r.age_s >= first.age_s for r in again)
        assert client.detect_latest(classes=["object"]).objects == first.objects and counted.calls == 2
        assert client.detect_latest(max_age=WAIT).frame_id == a and counted.calls == 2  # max_age changes nothing
        deadline = time.monotonic() + WAIT
        while client.detect_latest().frame_id != b and time.monotonic() < deadline:  # a new frame is computed
            client.publish_frame(cb, db, cam, frame_id=b)
            threading.Event().wait(0.05)
        assert client.detect_latest().objects == client.detect(cb, db, cam).objects
    assert counted.calls >= 4 and set(svc.stats.snapshot()["errors_by_code"]) <= {"no_frame"}  # before it landed


def _latest(client, publish) -> DetectResult:
    """detect_latest once a published frame has reached the service. ``publish()`` is repeated every 0.2 s: a put
    made before the client's session has learnt of the service's subscriber goes nowhere (zenoh drops it)."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        publish()
        for _ in range(10):
            try:
                return client.detect_latest()
            except DetectError as e:
                if e.code != "no_frame":
                    raise
            threading.Event().wait(0.02)
    pytest.fail("the published frame never reached the service")


def test_errors_carry_the_service_message(client, recorded):
    cam, frames = recorded
    _, color, depth = frames[0]
    with pytest.raises(DetectError) as e:
        client.detect(color, depth, None)
    assert e.value.code == "no_camera" and "stored calibration" in str(e.value)
    with pytest.raises(DetectError) as e:
        client.detect(color, depth, cam, min_score=2)
    assert e.value.code == "bad_params" and "min_score" in e.value.message
    with pytest.raises(ValueError):  # refused locally, before sending
        client.detect(color[:, :, 0], depth, cam)


def test_info(client, service):
    info = client.info()
    assert info.instance == service[0].instance and info.camera_id == "cam0" and info.device == "cpu"
    assert info.classes == () and info.model is None and "leaf_size" in info.params["voxels"]
    assert {"queries", "replies", "errors", "busy"} <= set(info.counters) and "p50" in info.latency_ms


def test_no_service_gives_a_clear_timeout(recorded):
    cam, frames = recorded
    _, color, depth = frames[0]
    with DetectClient(connect=[free_endpoint()]) as client:
        with pytest.raises(DetectTimeout) as e:
            client.wait_for_service(timeout=0.5)
        assert "cam0" in e.value.message
        with pytest.raises(DetectTimeout) as e:
            client.detect(color, depth, cam, timeout=1.0)
        assert isinstance(e.value, TimeoutError) and "no service is reachable" in e.value.message


class Gated:
    """Wraps a pipeline; detect waits until released."""

    def __init__(self, pipe):
        self.pipe, self.device = pipe, pipe.device
        self.entered = threading.Event()
        self.release = threading.Event()

    def detect(self, frame):
        self.entered.set()
        self.release.wait(WAIT)
        return self.pipe.detect(frame)


def test_service_restart_while_a_client_waits(pipeline, recorded):
    cam, frames = recorded
    _, color, depth = frames[0]
    endpoint = free_endpoint()
    gated = Gated(pipeline)
    session = open_session(listen=[endpoint])
    first = DetectService(session, [gated]).start()
    with DetectClient(connect=[endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        outcome = []
        waiting = threading.Thread(target=lambda: outcome.append(_catch(client.detect, color, depth, cam)))
        waiting.start()
        assert gated.entered.wait(WAIT)
        session.close()  # the service dies while the client waits for its answer
        waiting.join(WAIT)
        assert isinstance(outcome[0], DetectTimeout) and "went away" in outcome[0].message
        gated.release.set()
        first.close()
        with pytest.raises(DetectTimeout):  # down: fails at once, clearly
            client.detect(color, depth, cam, timeout=0.5)
        with serving([pipeline], endpoint) as (second, _):
            assert second.instance in _wait_for(client, second.instance)
            assert client.detect(color, depth, cam).instance == second.instance


def test_a_slow_service_gives_a_timeout(pipeline, recorded):
    cam, frames = recorded
    _, color, depth = frames[0]
    gated = Gated(pipeline)
    with serving([gated]) as (svc, ep), DetectClient(connect=[ep]) as client:
        client.wait_for_service(WAIT)
        with pytest.raises(DetectTimeout) as e:
            client.detect(color, depth, cam, timeout=0.3)
        assert "no reply within the 0.3 s timeout" in e.value.message

        async def slow():
            async with AsyncDetectClient(connect=[ep]) as ac:
                await ac.wait_for_service(WAIT)
                with pytest.raises(DetectTimeout):
                    await ac.detect(color, depth, cam, timeout=0.3)

        asyncio.run(slow())
        gated.release.set()


def _catch(fn, *args):
    try:
        return fn(*args)
    except DetectError as e:
        return e


def _wait_for(client, instance):
    for _ in range(int(WAIT * 20)):
        if instance in client.instances:
            return client.instances
        threading.Event().wait(0.05)
    pytest.fail("the restarted service was never seen")


def test_async_client(service, recorded):
    cam, frames = recorded

    async def main():
        async with AsyncDetectClient(connect=[service[1]], timeout=WAIT) as client:
            assert await client.wait_for_service(WAIT) == [service[0].instance]
            results = await asyncio.gather(*[client.detect(c, d, cam, frame_id=n) for n, c, d in frames[:4]])
            info = await client.info()
            with pytest.raises(DetectError) as e:
                await client.detect(frames[0][1], frames[0][2], None)
            return results, info, e.value

    results, info, error = asyncio.run(main())
    assert [r.frame_id for r in results] == [n for n, _, _ in frames[:4]] and all(r.objects for r in results)
    assert info.instance == service[0].instance and error.code == "no_camera"


def test_async_client_reports_no_service():
    async def main():
        async with AsyncDetectClient(connect=[free_endpoint()]) as client:
            with pytest.raises(DetectTimeout):
                await client.wait_for_service(0.3)
            with pytest.raises(DetectTimeout):
                await client.detect_latest(timeout=0.5)

    asyncio.run(main())


def test_arm_controller_picks_the_nearest_object(pipeline, recorded):
    cam, frames = recorded
    stop = threading.Event()
    with serving([pipeline]) as (svc, ep):
        driver = threading.Thread(target=replay, args=(svc.session, svc.keys.frames, cam, frames, 20.0, stop))
        driver.start()
        out = io.StringIO()
        try:
            with contextlib.redirect_stdout(out):
                assert arm_controller.main(["--connect", ep, "--count", "3", "--period", "0"]) == 0
        finally:
            stop.set()
            driver.join(WAIT)
    picks = [line for line in out.getvalue().splitlines() if " pick " in line]
    assert len(picks) == 3 and all("approach" in p and "pre-grasp" in p for p in picks), out.getvalue()


def test_grasp_target_approaches_along_the_table_normal():
    from geomdet.clients import Box3D, Plane

    obj = Detection("mug", 0.9, True, (0, 0, 10, 10), (0, 0, 12, 12), (0.1, 0.2, 0.8),
                    Box3D((0.05, 0.15, 0.75), (0.15, 0.25, 0.85)), 500)
    plane = Plane((0.0, -0.6, -0.8), 0.9)
    g = arm_controller.grasp_target(obj, plane, clearance=0.1)
    assert g.approach == (-0.0, 0.6, 0.8)
    assert g.pre_grasp == pytest.approx((0.1, 0.14, 0.72))
    assert g.height_above_table == pytest.approx(-0.12 - 0.64 + 0.9)
    assert json.dumps(g.__dict__)
