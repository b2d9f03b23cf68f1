"""Issue 16's defects, each against real zenoh sessions on loopback (subprocesses with deadlines where a hang or an
exit is the question): bounded work per query, who listens, shared memory, slow consumers, exit, busy backoff, and
the smaller ones."""
from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from geomdet.camera import CameraError, CameraModel, Intrinsics
from geomdet.clients import AsyncDetectClient, DetectClient, DetectError, ServiceBusy, open_session, zenoh_config
from geomdet.clients.wire import encode_frame
from geomdet.proposals.plane import PlaneFit, largest_patch
from geomdet.service.server import STALL_CLOSE_MS, DetectService, ServiceConfig
from loopback import CAMERA, SMALL_CAM, SMALL_DEPTH, WAIT, Gate, Quick, free_endpoint, get, rewrite

ROOT = Path(__file__).resolve().parents[1]


class Serving:
    """A DetectService on its own session, listening on a fresh loopback port."""

    def __init__(self, pipes, stall_close_ms: int | None = STALL_CLOSE_MS, **config):
        self.endpoint = free_endpoint()
        self.session = zenoh.open(zenoh_config(listen=[self.endpoint], stall_close_ms=stall_close_ms))
        calibration = config.pop("calibration", None)
        self.service = DetectService(self.session, pipes, ServiceConfig(**config), calibration).start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.service.close()
        self.session.close()


def listening_ports(pid: int | str = "self") -> set[int]:
    """TCP ports a process listens on (Linux /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in list(f)[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:
                    ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def run_python(code: str, timeout: float = 30.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, **kw)


# -- 1. bounded work per query -------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value, words", [
    ("fx", 1.0, "fx=1 pixels is too short"), ("fy", 0.5, "fy=0.5 pixels is too short"),
    ("cx", 2.0 ** 31, "principal point"), ("cx", 1e9, "principal point"), ("cy", -3.0, "principal point")])
def test_intrinsics_are_checked_against_the_image_size(field, value, words):
    with pytest.raises(CameraError, match=words):
        CameraModel.from_dict({**CAMERA, field: value})
    with pytest.raises(CameraError, match=words):
        CameraModel.from_dict({**CAMERA, "color": {**CAMERA, field: value}, "depth_to_color": np.eye(4).tolist()})
    CameraModel.from_dict(CAMERA)
    CameraModel(Intrinsics(640, 480, 186.0, 186.0, 0.0, 480.0))  # 120 degrees, principal point on the border


def test_largest_patch_grid_is_bounded_whatever_the_extent():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-50, 50, (20000, 2)), np.zeros(20000)].astype(np.float32)  # a 100 m x 100 m plane
    fit = PlaneFit(np.array([0.0, 0.0, 1.0]), 0.0, np.ones(len(pts), bool))
    patch, footprint = largest_patch(pts, fit, 0.02, max_cells=1 << 12)
    assert footprint.grid.size <= 1 << 12  # 25 million cells of 2 cm otherwise
    assert footprint.cell > 0.02
    assert patch.inliers.all()  # uniform points on one plane: a single patch
    small = pts[:, :2] * 0.001  # a 10 cm plane keeps its 2 cm cells
    _, fp = largest_patch(np.c_[small, np.zeros(len(small))].astype(np.float32), fit, 0.02, max_cells=1 << 12)
    assert fp.cell == 0.02


def test_absurd_intrinsics_get_bad_camera_at_once():
    depth = np.full((480, 640), 900, np.uint16)
    with Serving([Quick()]) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        good = encode_frame(None, depth, CAMERA)
        for field, value in (("fx", 1.0), ("fx", 0.5), ("cx", 2.0 ** 31), ("cx", 1e9)):
            t = time.perf_counter()
            with pytest.raises(DetectError) as e:
                client.detect_payload(rewrite(good, lambda h: h["camera"].update({field: value})))
            assert e.value.code == "bad_camera" and time.perf_counter() - t < WAIT


# -- 2. nobody listens by surprise -------------------------------------------------------------------------------


def test_a_client_listens_on_no_port():
    with Serving([Quick()]) as srv:
        before = listening_ports()
        with DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
            client.wait_for_service(WAIT)
            assert listening_ports() == before
            # a peer that dials the client's process on any port it opened finds nothing to connect to
            assert json.loads(zenoh_config(connect=[srv.endpoint]).get_json("listen/endpoints")) == []


@pytest.mark.slow
@pytest.mark.parametrize("extra, words", [
    (["--listen"], "neither listen nor connect"),
    (["--listen", "tcp/0.0.0.0:0"], "refusing to listen on every interface"),
    (["--config", "{cfg}"], "neither listen nor connect"),
    (["--config", "{wild}"], "refusing to listen on every interface")])
def test_serve_refuses_to_listen_everywhere_unless_asked(tmp_path, extra, words):
    (tmp_path / "empty.json5").write_text("{}")
    (tmp_path / "wild.json5").write_text('{listen: {endpoints: ["tcp/[::]:0"]}}')
    args = [a.format(cfg=tmp_path / "empty.json5", wild=tmp_path / "wild.json5") for a in extra]
    out = subprocess.run([sys.executable, "-m", "geomdet.cli", "serve", *args], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 2 and words in out.stderr, out.stderr


@pytest.mark.slow
def test_serve_logs_the_address_it_really_listens_on():
    proc = subprocess.Popen([sys.executable, "-m", "geomdet.cli", "serve", "--listen", "tcp/127.0.0.1:0"],
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "serving" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        ports = listening_ports(proc.pid)
        assert len(ports) == 1 and f"listening on tcp/127.0.0.1:{ports.pop()}," in line, line
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(WAIT)


# -- 3. per-session shared memory --------------------------------------------------------------------------------


def shm_bytes(pid: int | str = "self") -> int:
    """Bytes of shared-memory mappings (/dev/shm) in a process."""
    total, shm = 0, False
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            cols = line.split()
            if "-" in cols[0] and len(cols) >= 5 and ":" in cols[3]:
                shm = len(cols) >= 6 and cols[5].startswith("/dev/shm")
            elif cols[0] == "Size:" and shm:
                total += int(cols[1]) * 1024
    return total


def test_client_sessions_leave_no_shared_memory_in_the_service():
    color = np.zeros((480, 640, 3), np.uint8)
    depth = np.full((480, 640), 900, np.uint16)
    with Serving([Quick()]) as srv:
        before = shm_bytes()
        for _ in range(6):  # sessions with zenoh's own defaults, shared memory on: an older or foreign client
            config = zenoh.Config()
            config.insert_json5("mode", '"peer"')
            config.insert_json5("scouting/multicast/enabled", "false")
            config.insert_json5("connect/endpoints", json.dumps([srv.endpoint]))
            with zenoh.open(config) as s:
                ok, err = get(s, srv.service.keys.detect, encode_frame(color, depth, CAMERA))
                assert err is None
        # the service runs in this process: the client sessions' segments would be mapped here
        assert shm_bytes() - before < 16 << 20


# -- 4. a client that stops reading ------------------------------------------------------------------------------


class BigReplies:
    """A pipeline stand-in: a frame wider than 64 pixels takes 0.3 s and gets a reply of about ``mb`` megabytes (a
    warning string: cheap to encode, so the time is the stall's, not JSON's); a 64-pixel frame gets a small one at
    once. ``big`` counts the big replies computed."""

    device = "cpu"

    def __init__(self, mb: float):
        self.text = "x" * int(mb * 1e6)
        self.big = 0
        self.lock = threading.Lock()

    def detect(self, frame):
        from geomdet.result import Detection

        if frame.depth.shape[1] <= 64:
            return Detection([], None, {"total": 0.0})
        time.sleep(0.3)
        with self.lock:
            self.big += 1
        return Detection([], None, {"total": 0.0}, warnings=[self.text])


STOPPED_CLIENT = """
    import os, signal, sys, time, zenoh
    from geomdet.clients import zenoh_config
    endpoint, frame = sys.argv[1], open(sys.argv[2], "rb").read()
    s = zenoh.open(zenoh_config(connect=[endpoint]))
    deadline = time.monotonic() + 20
    while not list(s.liveliness().get("geomdet/cam0/alive/*", timeout=1)) and time.monotonic() < deadline:
        time.sleep(0.05)
    for _ in range(4):  # replies follow the query's congestion control: BLOCK, as a hostile client would ask
        s.get("geomdet/cam0/detect", lambda reply: None, payload=frame, timeout=60,
              congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.1)  # the queries are on the wire; their replies (0.3 s away) are not
    print("stopping", flush=True)
    os.kill(os.getpid(), signal.SIGSTOP)
"""


@pytest.mark.slow
@pytest.mark.parametrize("stall_close_ms", [5000, STALL_CLOSE_MS], ids=["zenoh-default-5s", "shipped"])
def test_a_stopped_client_does_not_hold_up_the_others(stall_close_ms, tmp_path):
    """Issue 16 defect 4: a client process stopped (SIGSTOP) while 4 replies of 10 MB each are on their way to it
    (more than loopback's socket buffers and zenoh's queue hold) held both workers in ``query.reply`` until zenoh
    closed its link (5 s by default, the 3rd and 4th reply 7.5 s), and every other client waited that long. Replies
    go out from reply threads now: another client's 40 detects are all answered at once, whatever the bound."""
    pipes = [BigReplies(10), BigReplies(10)]
    big = encode_frame(None, np.full((96, 128), 800, np.uint16),
                       {**SMALL_CAM, "width": 128, "height": 96, "cx": 63.5, "cy": 47.5})
    (tmp_path / "frame.bin").write_bytes(big)
    small = encode_frame(None, SMALL_DEPTH, SMALL_CAM)
    with Serving(pipes, stall_close_ms=stall_close_ms) as srv, \
            DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        stopped = subprocess.Popen([sys.executable, "-c", textwrap.dedent(STOPPED_CLIENT), srv.endpoint,
                                    str(tmp_path / "frame.bin")], stdout=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            assert stopped.stdout.readline().strip() == "stopping"
            deadline = time.monotonic() + WAIT
            while sum(p.big for p in pipes) < 4 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert sum(p.big for p in pipes) == 4  # every big reply computed: now they wait on its socket
            time.sleep(0.2)
            latencies = []
            for _ in range(40):
                t = time.perf_counter()
                client.detect_payload(small, timeout=WAIT)
                latencies.append(time.perf_counter() - t)
                time.sleep(0.05)
        finally:
            stopped.kill()
            stopped.wait(WAIT)
    assert max(latencies) < 0.75, f"another client's detects took up to {max(latencies):.2f} s"


# -- 5. a client that is never closed --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("ending", ["", "raise RuntimeError('before close')", "os.kill(os.getpid(), signal.SIGINT)"])
def test_an_unclosed_client_lets_its_process_exit(ending):
    with Serving([Quick()]) as srv:
        code = f"""
            import os, signal
            from geomdet.clients import DetectClient
            client = DetectClient(connect=["{srv.endpoint}"], timeout=5)
            client.wait_for_service(20)
            print("connected", flush=True)
            {ending}
            """
        out = run_python(code, timeout=60)
        assert "connected" in out.stdout, out.stderr
        # an exception exits with 1; an unhandled KeyboardInterrupt re-raises SIGINT (-2)
        assert out.returncode == (0 if not ending else 1 if "raise" in ending else -signal.SIGINT), out.stderr


@pytest.mark.slow
def test_ctrl_c_interrupts_a_waiting_detect():
    gate = Gate()
    with Serving([gate]) as srv:
        code = f"""
            import numpy as np
            from geomdet.clients import DetectClient
            client = DetectClient(connect=["{srv.endpoint}"], timeout=600)
            client.wait_for_service(20)
            print("asking", flush=True)
            client.detect(None, np.full((48, 64), 800, np.uint16), {SMALL_CAM!r})
            """
        proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            assert proc.stdout.readline().strip() == "asking"
            assert gate.entered.acquire(timeout=WAIT)  # the query is in the service, the client waits for it
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=WAIT)
            assert proc.returncode in (1, -signal.SIGINT) and "KeyboardInterrupt" in err, err
        finally:
            gate.release.set()
            proc.kill()


# -- 6. busy: backoff with jitter, within the deadline -----------------------------------------------------------


def test_hundreds_in_flight_are_all_answered_through_busy():
    async def main(endpoint):
        async with AsyncDetectClient(connect=[endpoint], timeout=30.0) as client:
            await client.wait_for_service(WAIT)
            payload = encode_frame(None, SMALL_DEPTH, SMALL_CAM)
            return await asyncio.gather(*(client.detect_payload(payload) for _ in range(200)),
                                        return_exceptions=True)

    with Serving([Quick(0.002)], queue=2) as srv:
        results = asyncio.run(main(srv.endpoint))
        failures = [r for r in results if isinstance(r, Exception)]
        assert not failures, f"{len(failures)} failed, e.g. {failures[0]!r}"
        assert srv.service.stats.snapshot()["counters"]["busy"] > 0  # the queue did overflow: the retries worked


def test_busy_is_retried_within_the_deadline_and_no_longer():
    gate = Gate()
    with Serving([gate], queue=1) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        holders = [threading.Thread(target=client.detect, args=(None, SMALL_DEPTH, SMALL_CAM)) for _ in range(2)]
        for t in holders:
            t.start()
        assert gate.entered.acquire(timeout=WAIT)
        while srv.service.waiting < 1:
            time.sleep(0.01)
        busy0 = srv.service.stats.snapshot()["counters"]["busy"]
        t = time.perf_counter()
        with pytest.raises(ServiceBusy):
            client.detect(None, SMALL_DEPTH, SMALL_CAM, timeout=1.0)
        elapsed = time.perf_counter() - t
        tries = srv.service.stats.snapshot()["counters"]["busy"] - busy0
        gate.release.set()
        for h in holders:
            h.join(WAIT)
        assert 0.5 < elapsed < 1.5  # kept asking while the timeout allowed, then gave up
        assert 3 <= tries < 100  # with growing pauses, not a storm


def test_queries_whose_client_gave_up_are_skipped():
    gate = Gate()
    with Serving([gate], queue=4) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        holder = threading.Thread(target=client.detect, args=(None, SMALL_DEPTH, SMALL_CAM))
        holder.start()
        assert gate.entered.acquire(timeout=WAIT)  # the only worker is blocked
        for _ in range(3):  # queued behind it; their clients wait 0.5 s
            with pytest.raises(DetectError):
                client.detect(None, SMALL_DEPTH, SMALL_CAM, timeout=0.5)
        gate.release.set()
        holder.join(WAIT)
        assert client.detect(None, SMALL_DEPTH, SMALL_CAM).objects == ()
        counters = srv.service.stats.snapshot()
        queued = counters["counters"]["queries"] - 2  # those that reached the service (all 3 unless it was starved)
        assert queued >= 1
        assert counters["counters"]["expired"] == queued and counters["errors_by_code"]["expired"] == queued
        assert gate.entered.acquire(timeout=0.0) and not gate.entered.acquire(timeout=0.0)  # ran twice in all
        assert srv.service.stats.snapshot()["counters"]["replies"] == 2


class Counting(Quick):
    """Quick, counting its detects."""

    def __init__(self, delay: float):
        super().__init__(delay)
        self.calls = 0

    def detect(self, frame):
        self.calls += 1
        return super().detect(frame)


def test_a_query_whose_reply_would_come_too_late_is_not_computed():
    slow = Counting(0.5)
    with Serving([slow], queue=4) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        for _ in range(3):  # the service learns that a detect takes 0.5 s here
            client.detect(None, SMALL_DEPTH, SMALL_CAM)
        assert 0.5 <= srv.service.typical_compute_s() < 0.5 + WAIT
        holder = threading.Thread(target=client.detect, args=(None, SMALL_DEPTH, SMALL_CAM))
        holder.start()
        deadline = time.monotonic() + WAIT
        while slow.calls < 4 and time.monotonic() < deadline:  # the only worker is busy for the next 0.5 s
            time.sleep(0.001)
        t0 = time.perf_counter()
        with pytest.raises(DetectError) as e:  # waits ~0.5 s for the worker, then would need 0.5 s more: > 0.9 s
            client.detect(None, SMALL_DEPTH, SMALL_CAM, timeout=0.9)
        elapsed = time.perf_counter() - t0
        holder.join(WAIT)
    assert e.value.code == "expired" and "typically takes" in e.value.message
    assert elapsed < 0.9  # answered when the worker took it up, not left to time out
    assert slow.calls == 4  # and never computed


class SlowFirst(Counting):
    """Counting; its first detect takes ``first`` seconds more (a first compilation, seconds on a GPU)."""

    def __init__(self, first: float, delay: float):
        super().__init__(delay)
        self.first = first

    def detect(self, frame):
        if self.calls == 0:
            time.sleep(self.first)
        return super().detect(frame)


def test_one_slow_detect_does_not_expire_every_later_query():
    """A first detect longer than the clients' wait must not make every later query look too late to compute
    (none would then be computed to correct the estimate: on cuda:0 a service answered 10,260 queries in a row
    ``expired`` after its classifier's first compilation): the estimate ages out of ``typical_window_s``."""
    slow = SlowFirst(first=1.5, delay=0.01)
    with Serving([slow], queue=4, typical_window_s=1.0) as srv, \
            DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        client.detect(None, SMALL_DEPTH, SMALL_CAM)  # the slow one, waited for
        answered, expired, deadline = 0, 0, time.monotonic() + 4.0
        while answered < 3 and time.monotonic() < deadline:
            try:
                client.detect(None, SMALL_DEPTH, SMALL_CAM, timeout=1.0)
                answered += 1
            except DetectError as e:
                assert e.code == "expired"
                expired += 1
                time.sleep(0.05)
        typical = srv.service.typical_compute_s()
    assert answered == 3, f"{expired} expired, none computed after the slow detect"
    assert expired >= 1  # the estimate did hold them back while it was fresh
    assert typical < 0.5


class Held(Quick):
    """Quick, and while ``hold`` is set each detect then waits for ``release``."""

    def __init__(self, delay: float):
        super().__init__(delay)
        self.hold, self.release = threading.Event(), threading.Event()

    def detect(self, frame):
        out = super().detect(frame)
        if self.hold.is_set():
            self.release.wait(WAIT)
        return out


def test_busy_says_when_to_come_back_and_the_client_waits_that_long():
    slow = Held(0.3)
    with Serving([slow], queue=1) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client, \
            open_session(connect=[srv.endpoint]) as raw:
        client.wait_for_service(WAIT)
        payload = encode_frame(None, SMALL_DEPTH, SMALL_CAM)
        assert srv.service.retry_after_ms() is None  # nothing timed yet: a busy reply could not say when
        for _ in range(2):
            client.detect_payload(payload)
        assert 0.3 <= srv.service.typical_compute_s() < 0.3 + WAIT
        slow.hold.set()
        holders = [threading.Thread(target=client.detect_payload, args=(payload,)) for _ in range(2)]
        for h in holders:
            h.start()
        deadline = time.monotonic() + 3 * WAIT
        while srv.service.waiting < 1 and time.monotonic() < deadline:  # one held in the worker, one waiting: full
            time.sleep(0.005)
        assert srv.service.waiting == 1, "the two holding queries did not reach the service"
        _, err = get(raw, "geomdet/cam0/detect", payload=payload)
        assert err["code"] == "busy" and 300 <= err["retry_after_ms"] < 1000 * (0.3 + WAIT)  # one worker: typical
        assert f"retry in {err['retry_after_ms']} ms" in err["message"]
        busy0 = srv.service.stats.snapshot()["counters"]["busy"]
        threading.Timer(0.6, slow.release.set).start()  # full for 0.6 s more
        t0 = time.perf_counter()
        client.detect_payload(payload, timeout=WAIT)
        elapsed = time.perf_counter() - t0
        tries = srv.service.stats.snapshot()["counters"]["busy"] - busy0
        for h in holders:
            h.join(WAIT)
    assert elapsed >= 0.6
    assert 1 <= tries <= 3, f"{tries} busy replies: the client came back sooner than it was told"  # 5 ms backoff: ~8


def test_a_busy_pause_honours_retry_after_with_jitter_and_the_deadline():
    with DetectClient(connect=[free_endpoint()], timeout=WAIT) as client:
        t0 = time.perf_counter()
        pauses = np.array([client._pause(0, t0, 1e6, retry_after=0.3) for _ in range(400)])
        assert pauses.min() >= 0.3 and pauses.max() <= 0.6 and len(np.unique(pauses)) == len(pauses)
        assert client._pause(0, time.perf_counter(), 0.25, retry_after=0.3) is None  # past the deadline: give up
    from geomdet.clients.wire import decode_retry_after, encode_error
    assert decode_retry_after(encode_error("busy", "x", 250)) == 0.25
    assert decode_retry_after(encode_error("busy", "x")) is None
    assert decode_retry_after(b'{"code": "busy", "message": "x", "retry_after_ms": 1e400}') is None
    assert decode_retry_after(b'{"code": "busy", "message": "x", "retry_after_ms": -5}') is None
    assert decode_retry_after(b'{"code": "busy", "message": "x", "retry_after_ms": 86400000}') == 10.0


def test_backoff_pauses_are_jittered_and_grow():
    with DetectClient(connect=[free_endpoint()], timeout=WAIT) as client:
        t0 = time.perf_counter()
        pauses = np.array([[client._pause(k, t0, 1e6) for k in range(8)] for _ in range(400)])
    means = pauses.mean(axis=0)
    assert np.all(np.diff(means[:5]) > 0) and means[-1] <= 0.25 / 2 * 1.2
    assert len(np.unique(pauses[:, 3])) == len(pauses)  # drawn, not fixed


# -- 7. the smaller ones -----------------------------------------------------------------------------------------


def test_a_huge_stamp_is_a_bad_header_on_detect_and_on_frames():
    huge = rewrite(encode_frame(None, SMALL_DEPTH, SMALL_CAM), lambda h: h.update(stamp=10 ** 400))
    assert b"1" + b"0" * 400 in huge
    with Serving([Quick()]) as srv, open_session(connect=[srv.endpoint]) as s:
        ok, err = get(s, srv.service.keys.detect, huge)
        assert err["code"] == "bad_header" and "stamp" in err["message"]
        s.put(srv.service.keys.frames, huge)
        deadline = time.monotonic() + WAIT
        while srv.service.stats.snapshot()["counters"]["frames_rejected"] < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert srv.service.stats.snapshot()["counters"]["frames_rejected"] == 1


def test_a_camera_less_frame_does_not_replace_the_latest_good_one():
    with Serving([Quick()]) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        client.publish_frame(None, SMALL_DEPTH, SMALL_CAM, frame_id="good")
        deadline = time.monotonic() + WAIT
        while srv.service.latest.age() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        client.publish_frame(None, SMALL_DEPTH, None, frame_id="no camera")
        while srv.service.stats.snapshot()["counters"]["frames"] < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.1)
        assert client.detect_latest().frame_id == "good"
        assert srv.service.stats.snapshot()["counters"]["frames_rejected"] == 1


def test_client_config_file_endpoints_are_dialled(tmp_path):
    with Serving([Quick()]) as srv:
        cfg = tmp_path / "zenoh.json5"
        cfg.write_text(json.dumps({"connect": {"endpoints": [srv.endpoint]}}))
        with DetectClient(config=str(cfg), timeout=WAIT) as client:
            assert client.wait_for_service(WAIT) == [srv.service.instance]
            assert client.detect(None, SMALL_DEPTH, SMALL_CAM).objects == ()


def test_internal_errors_name_no_paths_of_the_service_host():
    boom = RuntimeError("OpenCV(5.1.0) /io/opencv/modules/core/src/alloc.cpp:73: error: (-4:Insufficient memory)")
    with Serving([Quick(fail=boom)]) as srv, DetectClient(connect=[srv.endpoint], timeout=WAIT) as client:
        client.wait_for_service(WAIT)
        with pytest.raises(DetectError) as e:
            client.detect(None, SMALL_DEPTH, SMALL_CAM)
        assert e.value.code == "internal" and "RuntimeError" in e.value.message
        assert "/" not in e.value.message and "alloc" not in e.value.message


def test_queries_during_shutdown_get_shutting_down():
    gate = Gate()
    srv = Serving([gate])
    with open_session(connect=[srv.endpoint]) as s:
        payload = encode_frame(None, SMALL_DEPTH, SMALL_CAM)
        first = []
        asker = threading.Thread(target=lambda: first.append(get(s, srv.service.keys.detect, payload)))
        asker.start()
        assert gate.entered.acquire(timeout=WAIT)
        closer = threading.Thread(target=srv.service.close)
        closer.start()
        deadline = time.monotonic() + WAIT
        while list(s.liveliness().get(srv.service.keys.alive_all, timeout=1.0)) and time.monotonic() < deadline:
            time.sleep(0.02)
        ok, err = get(s, srv.service.keys.detect, payload)
        assert err is not None and err["code"] == "shutting_down"
        gate.release.set()
        for t in (asker, closer):
            t.join(WAIT)
        assert first[0][1] is None  # the accepted query was still answered
    srv.session.close()


# -- 8. make checks open3d's system libraries first ---------------------------------------------------------------


@pytest.mark.parametrize("target", ["test", "demo"])
def test_make_names_the_missing_system_library_within_a_second(target, tmp_path):
    venv = tmp_path / "venv"
    t = time.perf_counter()
    out = subprocess.run(["make", "-s", target, "OPEN3D_LIBS=libgeomdet-absent.so.9 libc.so.6", f"VENV={venv}",
                          f"OUT={tmp_path / 'out'}"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    elapsed = time.perf_counter() - t
    assert out.returncode != 0 and elapsed < 1.0 + 2.0  # a shared 2-core machine: one second plus headroom
    assert "libgeomdet-absent.so.9" in out.stderr
    assert "sudo apt-get install -y libusb-1.0-0 libgl1 libgomp1" in out.stderr
    assert not venv.exists() and not (tmp_path / "out").exists()  # stopped before building anything
    ok = subprocess.run([sys.executable, "tools/check_syslibs.py"], capture_output=True, text=True, timeout=30,
                        cwd=ROOT)
    assert ok.returncode == 0, ok.stderr  # this machine has them (.ci/run installs them)
