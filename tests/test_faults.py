"""The fault campaign of issue 16 against `geomdet serve` processes on loopback: a mutation fuzzer over the wire
format, the memory and CPU bound per query, clients killed mid-query, a service restarted under load, two instances
with one killed, a zenoh router between the processes, overload, and sessions that come and go. Each test prints
one ``FAULTS`` line (docs/service.md, *Fault campaign*, has the table); run with ``pytest -m slow -s
tests/test_faults.py``."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geomdet.clients import DetectClient, DetectError, DetectTimeout, open_session
from geomdet.clients.wire import ERROR_CODES, PREFIX, encode_frame
from geomdet.frame import read_color, read_depth
from loopback import CAMERA, MOSD, WAIT, free_endpoint, rewrite

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
COLOR, DEPTH = read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png")
GOOD = encode_frame(COLOR, DEPTH, CAMERA, frame_id="good")
START = 180.0  # seconds a service may take to start on a loaded 2-core machine


class Serve:
    """A `geomdet serve` process; stderr is kept (and drained, so the process never blocks on it)."""

    def __init__(self, *args: str, endpoint: str | None = None):
        self.endpoint = endpoint or free_endpoint()
        listen = [] if "--connect" in args else ["--listen", self.endpoint]
        self.proc = subprocess.Popen([sys.executable, "-m", "geomdet.cli", "serve", *listen, *args],
                                     stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.log: list[str] = []
        self.ready = threading.Event()
        threading.Thread(target=self._drain, daemon=True).start()
        assert self.ready.wait(START), "".join(self.log)
        assert self.proc.poll() is None, "".join(self.log)

    def _drain(self):
        for line in self.proc.stderr:
            self.log.append(line)
            if " serving " in line:
                self.instance = line.split(" as instance ")[1].split(";")[0]
                self.ready.set()

    def pids(self) -> list[int]:
        """The service process and its worker processes."""
        return [self.proc.pid, *_children(self.proc.pid)]

    def rss_mb(self) -> float:
        return sum(_status(p, "VmRSS") for p in self.pids()) / 1024

    def peak_mb(self) -> float:
        """Sum of each process's peak (at least the peak of their sum)."""
        return sum(_status(p, "VmHWM") for p in self.pids()) / 1024

    def cpu_s(self) -> float:
        """CPU seconds of the service and its workers, those it has collected (restarted ones) included."""
        total = 0
        for p in self.pids():
            fields = open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()
            total += sum(int(f) for f in fields[11:15 if p == self.proc.pid else 13])
        return total / os.sysconf("SC_CLK_TCK")

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(WAIT)


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                if int(open(f"/proc/{name}/stat").read().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(name))
            except (OSError, IndexError, ValueError):  # ended meanwhile
                continue
    return out


def _status(pid: int, key: str) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def report(name: str, **numbers) -> None:
    print(f"\nFAULTS {name}: " + ", ".join(f"{k}={v}" for k, v in numbers.items()), flush=True)


@pytest.fixture(scope="module")
def served():
    srv = Serve()
    yield srv
    assert srv.stop() == 0


def ask(session, key: str, payload: bytes, timeout: float = WAIT) -> tuple[dict | None, dict | None]:
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes()), None
        return None, json.loads(reply.err.payload.to_bytes())
    return None, None


def objects(body: dict) -> list:
    return [(o["label"], o["box"], o["n_points"]) for o in body["objects"]]


# -- mutation fuzzer ----------------------------------------------------------------------------------------------

NUMBERS = st.one_of(st.integers(-2 ** 70, 2 ** 70), st.floats(allow_nan=False, allow_infinity=False),
                    st.sampled_from([0, -1, 1, 0.5, 2 ** 31, 2 ** 63, 10 ** 400, 1e308, -1e-300]))
VALUES = st.one_of(NUMBERS, st.none(), st.booleans(), st.text(max_size=20),
                   st.lists(st.integers(-5, 5000), max_size=4), st.dictionaries(st.text(max_size=4), st.integers()))
SMALL = encode_frame(None, np.full((48, 64), 800, np.uint16),
                     {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5})


@st.composite
def mutated(draw):
    base = draw(st.sampled_from([GOOD, SMALL]))
    kind = draw(st.sampled_from(["camera", "header", "array", "bytes", "cut", "prefix"]))
    if kind == "camera":
        field = draw(st.sampled_from(["width", "height", "fx", "fy", "cx", "cy", "depth_scale", "color",
                                      "depth_to_color"]))
        value = draw(VALUES)
        return rewrite(base, lambda h: h["camera"].update({field: value}))
    if kind == "header":
        field = draw(st.sampled_from(["frame_id", "stamp", "camera", "arrays", "extra"]))
        value = draw(VALUES)
        return rewrite(base, lambda h: h.update({field: value}))
    if kind == "array":
        field = draw(st.sampled_from(["name", "shape", "dtype", "encoding", "nbytes"]))
        value = draw(st.one_of(VALUES, st.lists(st.integers(-3, 70000), min_size=2, max_size=3)))
        return rewrite(base, lambda h: h["arrays"][-1].update({field: value}))
    data = bytearray(base)
    if kind == "bytes":
        for _ in range(draw(st.integers(1, 16))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        return bytes(data)
    if kind == "cut":
        return bytes(data[:draw(st.integers(0, len(data) - 1))])
    magic, version, flags, hlen = PREFIX.unpack_from(data)
    field = draw(st.sampled_from(["version", "flags", "hlen"]))
    value = draw(st.integers(0, 2 ** 16 - 1 if field != "hlen" else 2 ** 32 - 1))
    values = {"version": version, "flags": flags, "hlen": hlen, field: value}
    return PREFIX.pack(magic, values["version"], values["flags"], values["hlen"]) + bytes(data[PREFIX.size:])


def test_fuzz_the_live_service(served):
    tried: dict[str, int] = {}
    with open_session(connect=[served.endpoint]) as s:
        key = "geomdet/cam0/detect"
        before, _ = ask(s, key, GOOD)
        rss0 = served.rss_mb()

        @settings(max_examples=int(os.environ.get("GEOMDET_FUZZ_EXAMPLES", "1500")), deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(mutated())
        def one(payload):
            ok, err = ask(s, key, payload)
            assert ok is not None or err is not None, "no reply"
            if err is not None:
                assert err["code"] in ERROR_CODES and err["code"] != "internal", err
                tried[err["code"]] = tried.get(err["code"], 0) + 1
            else:
                tried["ok"] = tried.get("ok", 0) + 1

        one()
        after, _ = ask(s, key, GOOD)
    assert objects(after) == objects(before)
    report("fuzz", inputs=sum(tried.values()), lost=0, internal=tried.get("internal", 0),
           by_code=json.dumps(tried, sort_keys=True), rss_mb=f"{rss0:.0f}->{served.rss_mb():.0f}")


# -- memory and CPU per query -------------------------------------------------------------------------------------


def hostile_frames() -> dict[str, bytes]:
    """Frames the service must accept or refuse within the bound: valid intrinsics at their limits, noise depth
    (the most voxels, planes and clusters per pixel), and the largest images the service accepts."""
    rng = np.random.default_rng(0)

    def cam(w, h, f, cx, cy):
        return {"width": w, "height": h, "fx": f, "fy": f, "cx": cx, "cy": cy}

    noise = rng.integers(200, 4000, (480, 640)).astype(np.uint16)
    big = rng.integers(200, 4000, (1080, 1920)).astype(np.uint16)
    return {
        "fx = fy = 1 (refused)": rewrite(GOOD, lambda h: h["camera"].update(fx=1.0, fy=1.0)),
        "cx = 2**31 (refused)": rewrite(GOOD, lambda h: h["camera"].update(cx=2.0 ** 31)),
        "widest view, corner principal point, noise depth": encode_frame(None, noise, cam(640, 480, 86.0, 0, 0)),
        "noise depth 640x480": encode_frame(COLOR, noise, CAMERA),
        "noise depth 1920x1080 (refused)": encode_frame(None, big, cam(1920, 1080, 1400.0, 960, 540), depth_encoding="png"),
        "noise depth 1280x1024 (refused)": encode_frame(None, big[:1024, :1280].copy(), cam(1280, 1024, 1000.0, 640, 512)),
        "noise depth 1024x1024": encode_frame(None, big[:1024, :1024].copy(), cam(1024, 1024, 800.0, 512, 512)),
        "flat 4096x4096 PNG (refused)": encode_frame(None, np.full((4096, 4096), 1000, np.uint16),
                                                     cam(4096, 4096, 3000.0, 2048, 2048), depth_encoding="png"),
    }


def test_memory_and_cpu_per_query_are_bounded():
    srv = Serve("--workers", "1")
    try:
        with open_session(connect=[srv.endpoint]) as s:
            key = "geomdet/cam0/detect"
            ask(s, key, GOOD)
            idle = srv.rss_mb()
            cpu = srv.cpu_s()
            for _ in range(5):
                assert ask(s, key, GOOD)[0] is not None
            valid_cpu = (srv.cpu_s() - cpu) / 5
            rows = []
            for name, payload in hostile_frames().items():
                cpu = srv.cpu_s()
                ok, err = ask(s, key, payload, timeout=60)
                assert ok is not None or (err is not None and err["code"] != "internal"), (name, err)
                extra = srv.cpu_s() - cpu - valid_cpu
                rows.append((name, "ok" if ok else err["code"], extra, srv.peak_mb() - idle))
                assert extra < 1.0, (name, extra)
            peak = srv.peak_mb() - idle
        for name, outcome, extra, grown in rows:
            report("bound", frame=repr(name), outcome=outcome, cpu_beyond_valid_s=f"{extra:.3f}",
                   peak_above_idle_mb=f"{grown:.0f}")
        report("bound summary", idle_mb=f"{idle:.0f}", valid_cpu_s=f"{valid_cpu:.3f}", peak_above_idle_mb=f"{peak:.0f}")
        assert peak < 300
    finally:
        assert srv.stop() == 0


# -- sessions that come and go -----------------------------------------------------------------------------------


def test_memory_stays_flat_over_200_sessions(served):
    with open_session(connect=[served.endpoint]) as s:
        ask(s, "geomdet/cam0/detect", GOOD)
    rss = []
    for i in range(200):
        config = zenoh.Config()  # zenoh's defaults, shared memory on: any client, not only ours
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("listen/endpoints", "[]")
        config.insert_json5("connect/endpoints", json.dumps([served.endpoint]))
        with zenoh.open(config) as s:
            ok, err = ask(s, "geomdet/cam0/detect", GOOD)
            assert ok is not None, err
        if i in (19, 199):
            time.sleep(0.5)
            rss.append(served.rss_mb())
    report("sessions", sessions=200, rss_after_20_mb=f"{rss[0]:.0f}", rss_after_200_mb=f"{rss[1]:.0f}")
    assert rss[1] - rss[0] < 50  # 16 MiB per session when shared memory was mapped per client


# -- clients killed mid-query, overload ------------------------------------------------------------------------------


CLIENT = """
import sys, numpy as np
from pathlib import Path
from geomdet.clients import DetectClient
from geomdet.frame import read_color, read_depth
m = Path("geomdet/data/mosd")
c, d = read_color(m / "learn0-color.png"), read_depth(m / "learn0-depth.png")
cam = __import__("json").loads((m / "camera.json").read_text())
client = DetectClient(connect=[sys.argv[1]], timeout=30)
client.wait_for_service(30)
print("up", flush=True)
while True:
    client.detect(c, d, cam)
"""


def test_clients_killed_mid_query_and_overload():
    served = Serve("--queue", "2")  # 7 closed-loop clients, 2 workers and 2 places: some are refused and retry
    procs = [subprocess.Popen([sys.executable, "-c", CLIENT, served.endpoint], stdout=subprocess.PIPE, text=True,
                              cwd=ROOT) for _ in range(6)]
    lost, answered, latencies = 0, 0, []
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "up"
        with DetectClient(connect=[served.endpoint], timeout=10.0) as client:
            client.wait_for_service(WAIT)
            expected = objects(client.detect(COLOR, DEPTH, CAMERA).raw)
            for round_ in range(len(procs)):
                t_end = time.monotonic() + 2.0
                while time.monotonic() < t_end:
                    t = time.perf_counter()
                    try:
                        assert objects(client.detect(COLOR, DEPTH, CAMERA).raw) == expected
                        answered += 1
                        latencies.append(time.perf_counter() - t)
                    except DetectTimeout:
                        lost += 1
                procs[round_].send_signal(signal.SIGKILL)  # mid-query: these clients always have one in flight
            info = client.info().counters
    finally:
        for p in procs:
            p.kill()
            p.wait(WAIT)
        assert served.stop() == 0
    report("killed clients + overload", killed=len(procs), answered=answered, lost=lost,
           p99_ms=f"{np.percentile(latencies, 99) * 1e3:.0f}", service_busy=info["busy"], service_errors=info["errors"])
    assert lost == 0 and info["busy"] > 0


# -- restarts, two instances, a router ----------------------------------------------------------------------------


def detect_loop(client: DetectClient, stop: threading.Event, events: list) -> None:
    """Detect until stopped; events get (end time, seconds taken, outcome, instance)."""
    while not stop.is_set():
        t = time.monotonic()
        try:
            r = client.detect(COLOR, DEPTH, CAMERA)
            events.append((time.monotonic(), time.monotonic() - t, "ok", r.instance))
        except DetectTimeout:
            events.append((time.monotonic(), time.monotonic() - t, "lost", ""))
            time.sleep(0.05)
        except DetectError as e:
            events.append((time.monotonic(), time.monotonic() - t, e.code, ""))


def test_two_instances_one_killed_and_a_restart_under_load():
    a, b = Serve(), Serve()
    stop, events = threading.Event(), []
    b2 = None
    try:
        with DetectClient(connect=[a.endpoint, b.endpoint], timeout=10.0) as client:
            client.wait_for_service(WAIT)
            deadline = time.monotonic() + WAIT
            while len(client.instances) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            loops = [threading.Thread(target=detect_loop, args=(client, stop, events)) for _ in range(3)]
            for t in loops:
                t.start()
            time.sleep(3.0)
            a.stop(signal.SIGKILL)  # killed with queries in flight: they go to b
            time.sleep(3.0)
            t_down = time.monotonic()
            b.stop(signal.SIGTERM)  # now nobody serves until b is back on its endpoint
            b2 = Serve(endpoint=b.endpoint)
            deadline = time.monotonic() + START  # zenoh re-dials with its own backoff (1, 2, 4, ... s; longer loaded)
            while b2.instance not in client.instances and time.monotonic() < deadline:
                time.sleep(0.01)
            assert b2.instance in client.instances, f"the client never saw the restarted instance within {START} s"
            t_up = time.monotonic()  # the client sees the restarted instance
            time.sleep(3.0)
            stop.set()
            for t in loops:
                t.join(WAIT)
            assert client.detect(COLOR, DEPTH, CAMERA).instance == b2.instance
    except BaseException:
        if b2 is not None:  # a failure above must not leave the restarted service running
            b2.stop(signal.SIGKILL)
        raise
    finally:
        stop.set()
        for s in (a, b):
            s.stop(signal.SIGKILL)
    assert b2.stop() == 0
    serving = [e for e in events if e[0] < t_down or e[0] - e[1] > t_up]  # ended before b stopped, or sent after
    gap = [e for e in events if e not in serving]                           # the client saw b's successor
    by_instance: dict[str, int] = {}
    for e in serving:
        by_instance[e[3]] = by_instance.get(e[3], 0) + 1
    report("two instances, one killed, restart", answered=sum(e[2] == "ok" for e in events),
           lost_while_an_instance_lived=sum(e[2] != "ok" for e in serving),
           failures_then=json.dumps(sorted({e[2] for e in serving if e[2] != "ok"})),
           gap_s=f"{t_up - t_down:.1f}", gap_outcomes=json.dumps(sorted({e[2] for e in gap})),
           longest_wait_in_gap_s=f"{max((e[1] for e in gap), default=0):.2f}", by_instance=json.dumps(by_instance))
    assert all(e[2] == "ok" for e in serving)  # a's death cost no query: they were retried on b
    assert {e[2] for e in gap} <= {"ok", "lost", "shutting_down"}
    assert max((e[1] for e in gap), default=0) <= 10.0 + 1.0  # nothing waited past its timeout


ROUTER = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", '["%s"]' % sys.argv[1])
c.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(c):
    print("routing", flush=True)
    sys.stdin.read()
"""


def test_a_router_between_the_processes():
    router_ep = free_endpoint()
    router = subprocess.Popen([sys.executable, "-c", ROUTER, router_ep], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().strip() == "routing"
        srv = Serve("--connect", router_ep)  # listens nowhere, reached through the router only
        try:
            with DetectClient(connect=[router_ep], timeout=WAIT) as client:
                assert client.wait_for_service(WAIT) == [srv.instance]
                results = [client.detect(COLOR, DEPTH, CAMERA) for _ in range(20)]
                assert all(objects(r.raw) == objects(results[0].raw) for r in results)
            report("router", queries=20, lost=0, note="a zenoh-python session in router mode (no zenohd on PyPI)")
        finally:
            assert srv.stop() == 0
    finally:
        router.stdin.close()
        router.wait(WAIT)
