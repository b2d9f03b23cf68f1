"""The zenoh service over real sessions on loopback: error replies, busy, shutdown, two instances, the CLI."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import pytest

from geomdet.clients import DetectClient, DetectError, ServiceBusy, open_session
from geomdet.clients import wire
from geomdet.clients.wire import WireLimits, encode_frame
from geomdet.camera import CameraModel
from geomdet.frame import Frame, read_color, read_depth
from geomdet.pipeline import Pipeline, ProposalConfig
from geomdet.service.server import DetectService, ServiceConfig
from loopback import CAMERA, MOSD, WAIT, Gate, Quick, free_endpoint, get, rewrite, serve_process

@pytest.fixture(scope="module")
def frame():
    return read_color(MOSD / "learn0-color.png"), read_depth(MOSD / "learn0-depth.png")


@pytest.fixture(scope="module")
def pipelines():
    pipes = [Pipeline(ProposalConfig(), device="cpu") for _ in range(2)]
    pipes[0].warmup()
    return pipes


@contextmanager
def serving(pipes, camera_id="cam0", **config):
    """A DetectService on its own session listening on a fresh loopback port; yields (service, endpoint)."""
    endpoint = free_endpoint()
    session = open_session(listen=[endpoint])
    service = DetectService(session, pipes, ServiceConfig(camera_id=camera_id, **config)).start()
    try:
        yield service, endpoint
    finally:
        service.close()
        session.close()


@contextmanager
def connected(*endpoints):
    session = open_session(connect=list(endpoints))
    try:
        yield session
    finally:
        session.close()


def bad_payloads(color, depth):
    good = encode_frame(color, depth, CAMERA)

    def with_header(**fields):
        return rewrite(good, lambda h: h["arrays"][1].update(fields))

    nan_depth = depth.astype(np.float32) / 1000
    nan_depth[100:110, 200:210] = np.nan
    nan_msg = rewrite(encode_frame(color, np.zeros_like(nan_depth), CAMERA), lambda h: None,
                      color.tobytes() + nan_depth.tobytes())  # the encoder itself refuses NaN
    return {
        "truncated": (good[: len(good) // 2], "bad_payload"),
        "wrong shape": (with_header(shape=[480, 641]), "bad_array"),
        "wrong dtype": (with_header(dtype="int16"), "bad_array"),
        "absurd size": (with_header(shape=[2 ** 31, 2 ** 31]), "bad_array"),
        "garbage": (os.urandom(5000), "bad_payload"),
        "NaN depth": (nan_msg, "bad_depth"),
        "camera mismatch": (rewrite(good, lambda h: h["camera"].update(width=320)), "bad_camera"),
        "no camera": (encode_frame(color, depth, None), "no_camera"),
        "too large": (bytes(3 * 1024 * 1024), "too_large"),
    }


def test_malformed_payloads_get_error_replies_and_the_next_query_succeeds(pipelines, frame):
    color, depth = frame
    good = encode_frame(color, depth, CAMERA, frame_id="good")
    limits = WireLimits(max_payload_bytes=5 * 1024 * 1024 // 2)
    with serving(pipelines[:1], limits=limits) as (svc, ep), connected(ep) as s:
        for name, (payload, code) in bad_payloads(color, depth).items():
            ok, err = get(s, svc.keys.detect, payload)
            assert ok is None and err["code"] == code, name
            assert isinstance(err["message"], str) and err["message"], name
            ok, err = get(s, svc.keys.detect, good)
            assert err is None and ok["frame"]["id"] == "good" and len(ok["objects"]) >= 1, name
        for params, code in [({"min_score": "high"}, "bad_params"), ({"colour": "red"}, "bad_params"),
                             ({"max_age": "-1"}, "bad_params"), ({"classes": ","}, "bad_params")]:
            ok, err = get(s, svc.keys.detect, good, **params)
            assert err["code"] == code, params
        ok, err = get(s, svc.keys.detect, good, _anyke="")  # zenoh's own parameters are ignored
        assert err is None
        info, _ = get(s, svc.keys.info)
        assert info["counters"]["errors"] == len(bad_payloads(color, depth)) + 4
        assert info["errors_by_code"]["bad_array"] == 3


def test_full_queue_answers_busy_at_once_and_close_answers_accepted_queries():
    gate = Gate()
    depth = np.full((48, 64), 800, np.uint16)
    cam = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
    payload = encode_frame(None, depth, cam)
    endpoint = free_endpoint()
    session = open_session(listen=[endpoint])
    service = DetectService(session, [gate], ServiceConfig(queue=1)).start()
    replies: list = []
    with connected(endpoint) as s:
        def ask():
            replies.append(get(s, service.keys.detect, payload))

        first = threading.Thread(target=ask)
        first.start()
        assert gate.entered.acquire(timeout=WAIT)  # the only worker is now blocked in detect
        second = threading.Thread(target=ask)
        second.start()  # waits in the queue (capacity 1)
        while service.waiting < 1:
            threading.Event().wait(0.01)
        ok, err = get(s, service.keys.detect, payload)  # answered while the worker is still blocked
        assert ok is None and err["code"] == "busy" and "retry" in err["message"]
        with pytest.raises(ServiceBusy):
            DetectClient(session=s).detect(None, depth, cam)
        closer = threading.Thread(target=service.close)
        closer.start()  # stops accepting, then waits for the accepted queries
        gate.release.set()
        for t in (first, second, closer):
            t.join(WAIT)
        assert [err for _, err in replies] == [None, None] and all(ok["objects"] == [] for ok, _ in replies)
        assert not list(s.liveliness().get(service.keys.alive_all, timeout=2.0))  # token withdrawn
        assert not list(s.get(service.keys.detect, payload=payload, timeout=2.0))  # nobody serves any more
    session.close()


def test_two_instances_share_the_load(pipelines, frame):
    color, depth = frame
    payload = encode_frame(color, depth, CAMERA)
    with serving(pipelines[:1]) as (a, ep_a), serving(pipelines[1:]) as (b, ep_b), connected(ep_a, ep_b) as s:
        client = DetectClient(session=s)
        assert sorted(_wait_instances(client, 2)) == sorted([a.instance, b.instance])
        seen = [client.detect_payload(payload, timeout=WAIT).instance for _ in range(40)]
        assert set(seen) == {a.instance, b.instance}  # zenoh picks either; 40 all to one: p = 2 * 2**-40
        infos = {i.instance: i for i in client.infos()}
        assert {k: v.counters["replies"] for k, v in infos.items()} == {k: seen.count(k) for k in infos}


def _wait_instances(client, n):
    deadline = threading.Event()
    for _ in range(200):
        seen = {i.instance for i in client.infos(timeout=2.0)}
        if len(seen) >= n:
            return seen
        deadline.wait(0.05)
    pytest.fail(f"fewer than {n} instances answered info")


def test_frames_subscriber_rejects_bad_frames_and_keeps_the_last_good_one(pipelines, frame):
    color, depth = frame
    with serving(pipelines[:1]) as (svc, ep), connected(ep) as s:
        ok, err = get(s, svc.keys.detect, b"")
        assert err["code"] == "no_frame"
        frames = lambda: svc.stats.snapshot()["counters"]["frames"]  # noqa: E731
        good = encode_frame(color, depth, CAMERA, frame_id="first")
        deadline = time.monotonic() + WAIT
        while frames() == 0 and time.monotonic() < deadline:  # a put before the session knows the subscriber
            s.put(svc.keys.frames, good)                        # goes nowhere: repeat the good one until it lands
            threading.Event().wait(0.05)
        s.put(svc.keys.frames, b"not a frame")
        while svc.stats.snapshot()["counters"]["frames_rejected"] == 0 and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        ok, err = get(s, svc.keys.detect, b"")
        assert err is None and ok["frame"]["id"] == "first" and ok["frame"]["age_s"] >= 0
        info, _ = get(s, svc.keys.info)
        assert info["counters"]["frames_rejected"] == 1 and info["latest_frame_age_s"] is not None


def test_info_describes_the_instance(pipelines, frame):
    color, depth = frame
    with serving(pipelines[:1], camera_id="kitchen") as (svc, ep), connected(ep) as s:
        get(s, "geomdet/kitchen/detect", encode_frame(color, depth, CAMERA))
        info, _ = get(s, "geomdet/kitchen/info")
    assert info["camera_id"] == "kitchen" and info["instance"] == svc.instance and info["device"] == "cpu"
    assert info["version"] and info["wire_version"] == wire.VERSION and info["model"] is None
    assert info["classes"] == [] and info["params"] == ProposalConfig().to_dict()
    assert info["counters"]["queries"] == 1 and info["counters"]["replies"] == 1
    assert info["latency_ms"]["n"] == 1 and info["latency_ms"]["p50"] > 0
    assert info["cpu_s"] > 0 and info["workers"] == 1
    assert 0 < info["service_cpu_s"] <= info["cpu_s"] and info["worker_cpu_s"] == [0.0]  # a worker thread's: ours


@pytest.mark.slow
def test_geomdet_serve_stops_cleanly_on_sigterm(frame):
    color, depth = frame
    with serve_process("--camera-id", "sub", "--workers", "1", "--camera", MOSD / "camera.json") as served:
        with DetectClient("sub", connect=[served.endpoint]) as client:
            client.wait_for_service(timeout=120)
            result = client.detect(color, depth, None, timeout=WAIT)  # the stored calibration is used
            assert result.objects and result.instance
            served.proc.send_signal(signal.SIGTERM)
            assert served.proc.wait(timeout=60) == 0
            assert not list(client.session.liveliness().get(client.keys.alive_all, timeout=2.0))
    assert "stopped after" in served.output, served.output


def _parent(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("PPid:"):
            return int(line.split()[1])
    raise KeyError(pid)


def _running(pid: int) -> bool:
    """The process exists and is not a zombie whose threads have all ended (until they have, its parent cannot
    collect it: a killed worker still counts as running)."""
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        return state != "Z" or len(os.listdir(f"/proc/{pid}/task")) > 1
    except FileNotFoundError:
        return False


def _gone(pids, seconds: float = WAIT) -> bool:
    deadline = time.monotonic() + seconds
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not any(_running(p) for p in pids)


@pytest.mark.slow
def test_serve_worker_processes_answer_as_the_pipeline_does_and_a_killed_one_is_replaced(frame, pipelines):
    color, depth = frame
    want = [o.to_dict() for o in pipelines[0].detect(Frame.from_arrays(depth, color,
                                                                       CameraModel.from_dict(CAMERA))).objects]
    assert want

    def same(results):
        return all(r.raw["objects"] == want for r in results)

    with serve_process("--camera-id", "procs", "--workers", "2") as served, \
            DetectClient("procs", connect=[served.endpoint], timeout=WAIT) as client, ThreadPoolExecutor(2) as pool:
        client.wait_for_service(timeout=120)
        pids = client.info().raw["worker_pids"]
        assert len(set(pids)) == 2 and served.proc.pid not in pids
        assert all(_parent(p) == served.proc.pid for p in pids)
        ask = lambda _: client.detect(color, depth, CAMERA)  # noqa: E731
        assert same(pool.map(ask, range(8)))  # two at a time: both workers answer
        os.kill(pids[0], signal.SIGKILL)
        assert _gone([pids[0]])
        assert same(pool.map(ask, range(8)))  # the dead worker is started again before its next query
        now = client.info().raw["worker_pids"]
        assert pids[0] not in now and pids[1] in now and all(_parent(p) == served.proc.pid for p in now)
        assert client.info().counters["errors"] == 0
        served.proc.send_signal(signal.SIGTERM)
        assert served.proc.wait(timeout=60) == 0
    assert _gone(now), "worker processes outlived the service"
    assert "2 worker processes" in served.output and "stopped after" in served.output, served.output


@pytest.mark.slow
def test_a_killed_service_leaves_no_worker_process():
    with serve_process("--workers", "2") as served, DetectClient(connect=[served.endpoint]) as client:
        client.wait_for_service(timeout=120)
        pids = client.info().raw["worker_pids"]
        assert all(_running(p) for p in pids)
        served.proc.kill()  # no chance to stop them: they see their pipe close
        served.proc.wait(WAIT)
        assert _gone(pids), "worker processes outlived a killed service"


@pytest.mark.slow
def test_geomdet_serve_reports_a_missing_model(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "serve", "--listen", free_endpoint(),
                           "--model", str(tmp_path / "nope")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "nope" in proc.stderr, proc.stderr


def test_detect_error_carries_the_service_message(pipelines, frame):
    color, depth = frame
    with serving(pipelines[:1]) as (svc, ep), DetectClient(connect=[ep]) as client:
        client.wait_for_service(WAIT)
        with pytest.raises(DetectError) as e:
            client.detect(color, depth, None)
    assert e.value.code == "no_camera" and "stored calibration" in e.value.message


@pytest.mark.slow
def test_loadtest_counts_every_query_and_says_where_the_time_went():
    slow = Quick(0.02)
    with serving([slow, Quick(0.02)]) as (svc, ep):
        before = svc.stats.snapshot()["counters"]["replies"]
        proc = subprocess.run([sys.executable, "-m", "geomdet.cli", "loadtest", "--connect", ep, "--clients", "2",
                               "--rate", "20", "--duration", "3", "--warmup", "0.5", "--json", "--no-progress"],
                              capture_output=True, text=True, timeout=120)
        served = svc.stats.snapshot()["counters"]["replies"] - before
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["sent"] == 60 and r["replies"] == 60 and r["errors"] == 0 and r["lost"] == 0  # 20 Hz for 3 s
    assert served == 60 + 10  # and the 0.5 s warm-up's 10, all answered by the service
    b = r["breakdown_ms"]
    assert set(b) == {"queue", "decode", "detect", "service", "transport"}
    assert b["service"]["p50"] >= 20.0  # each detect sleeps 20 ms
    assert b["service"]["p50"] + b["transport"]["p50"] == pytest.approx(r["latency_ms"]["p50"], rel=0.5)
    assert all(v["p50"] >= 0 and v["p99"] >= v["p50"] for v in b.values())
    cpu = r["cpu_ms_per_reply"]
    assert cpu["workers"] == 0 and cpu["service"] > 0 and cpu["load_generator"] > 0  # worker threads: the service's
    assert cpu["total"] == pytest.approx(cpu["service"] + cpu["load_generator"], abs=0.02)


def test_cpu_per_reply_counts_each_process_over_the_run():
    from geomdet.clients.loadtest import cpu_per_reply

    before = {"a": {"cpu_s": 12.0, "service_cpu_s": 2.0, "worker_cpu_s": [4.0, 6.0]},
              "b": {"cpu_s": 1.0, "service_cpu_s": 1.0, "worker_cpu_s": [0.0]}}
    after = {"a": {"cpu_s": 15.0, "service_cpu_s": 2.5, "worker_cpu_s": [5.0, 0.5]},  # worker 2 restarted
             "b": {"cpu_s": 1.5, "service_cpu_s": 1.5, "worker_cpu_s": [0.0]},
             "c": {"cpu_s": 9.0, "service_cpu_s": 9.0, "worker_cpu_s": [0.0]}}  # appeared during the run: unknown
    out = cpu_per_reply(before, after, client_cpu_s=0.4, replies=100)
    assert out == {"service": 10.0, "workers": 15.0, "load_generator": 4.0, "total": 29.0}  # ms per reply


def test_breakdown_is_the_percentiles_of_each_part():
    from geomdet.clients.loadtest import Sample, breakdown

    rng = np.random.default_rng(1)
    service, queue, latency = rng.uniform(10, 50, 200), rng.uniform(0, 5, 200), rng.uniform(60, 90, 200)
    samples = [Sample(0.0, float(lat), "ok", "i", {"service": float(s), "queue": float(q), "decode": 1.0,
                                                      "total": float(s - q - 1)})
               for s, q, lat in zip(service, queue, latency)]
    samples.append(Sample(0.0, 5.0, "ok", "i", {}))  # a reply without timings is left out
    b = breakdown(samples)
    assert b["service"] == {"p50": round(float(np.percentile(service, 50)), 2),
                            "p99": round(float(np.percentile(service, 99)), 2)}
    assert b["transport"]["p50"] == round(float(np.percentile(latency - service, 50)), 2)
    assert b["detect"]["p99"] == round(float(np.percentile(service - queue - 1, 99)), 2)


@pytest.mark.slow
def test_a_worker_process_that_gives_no_answer_in_time_is_killed_and_replaced(frame, pipelines):
    from geomdet.service.handling import parse_params
    from geomdet.service.workers import Job, PipelineSpec, ProcessWorker, WorkerDied

    color, depth = frame
    job = Job(parse_params([]), encode_frame(color, depth, CAMERA), None)
    worker = ProcessWorker(PipelineSpec(), None, WireLimits(), job_timeout=WAIT).start()
    try:
        want, _ = worker.answer(job)
        assert want["objects"] == [o.to_dict() for o in pipelines[0].detect(
            Frame.from_arrays(depth, color, CameraModel.from_dict(CAMERA))).objects]
        first = worker.pid
        worker.job_timeout = 0.001  # no detect is that quick: the worker is taken for hung
        with pytest.raises(WorkerDied, match="no answer within"):
            worker.answer(job)
        assert _gone([first])
        assert worker.pid != first and _running(worker.pid)
        worker.job_timeout = WAIT
        assert worker.answer(job)[0]["objects"] == want["objects"]  # the new process answers
    finally:
        worker.close()
    assert _gone([worker.pid])


@pytest.mark.slow
def test_a_worker_process_reads_frames_from_shared_memory_and_leaves_none_behind(frame, pipelines):
    from geomdet.service.handling import parse_params
    from geomdet.service.workers import SHARED_FRAME_BYTES, Job, PipelineSpec, ProcessWorker

    color, depth = frame
    color_2x = {**CAMERA, **{k: CAMERA[k] * 2 for k in ("width", "height", "fx", "fy")},
                "cx": CAMERA["cx"] * 2 + 0.5, "cy": CAMERA["cy"] * 2 + 0.5}
    big_cam = {**CAMERA, "color": color_2x, "depth_to_color": np.eye(4).tolist()}  # a 1280x960 colour camera
    big_color, big_depth = np.repeat(np.repeat(color, 2, axis=0), 2, axis=1), depth
    small, big = encode_frame(color, depth, CAMERA), encode_frame(big_color, big_depth, big_cam)
    assert len(small) < SHARED_FRAME_BYTES < len(big)
    want = {m: [o.to_dict() for o in pipelines[0].detect(Frame.from_arrays(d, c, CameraModel.from_dict(cam))).objects]
            for m, (c, d, cam) in {"small": (color, depth, CAMERA), "big": (big_color, big_depth, big_cam)}.items()}
    assert want["small"] and want["big"]
    shared = ProcessWorker(PipelineSpec(), None, WireLimits()).start()
    piped = ProcessWorker(PipelineSpec(), None, WireLimits(), shared=False).start()
    try:
        params = parse_params([])
        for worker in (shared, piped):
            assert worker.answer(Job(params, small, None))[0]["objects"] == want["small"]
        first = shared._shm.name
        assert os.path.exists(f"/dev/shm/{first}")
        for worker in (shared, piped):  # a frame larger than the segment: a larger one replaces it
            assert worker.answer(Job(params, big, None))[0]["objects"] == want["big"]
        second = shared._shm.name
        assert second != first and not os.path.exists(f"/dev/shm/{first}")
        assert shared.answer(Job(params, small, None))[0]["objects"] == want["small"]  # read from the larger one
        assert piped._shm is None  # shared=False: the pipe carried the frames
    finally:
        shared.close()
        piped.close()
    assert not os.path.exists(f"/dev/shm/{second}")


def _report_env(conn):
    import os
    conn.send({k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")})


def test_worker_processes_start_with_blas_limited_to_their_share(monkeypatch):
    """A worker process sees numpy's BLAS limited to its threads (unbounded, two workers on 2 cores spun a thread
    per core each), a variable the user set is kept, and the service's own environment is left as it was."""
    import multiprocessing
    import os

    from geomdet.service.workers import blas_threads

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    ctx = multiprocessing.get_context("spawn")
    ours, theirs = ctx.Pipe()
    proc = ctx.Process(target=_report_env, args=(theirs,), daemon=True)
    with blas_threads(1):
        proc.start()
    assert ours.poll(60)
    seen = ours.recv()
    proc.join(10)
    assert seen == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "3"}
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["MKL_NUM_THREADS"] == "3"


def test_workers_started_at_once_all_get_the_blas_limits(monkeypatch):
    """Workers started from several threads at once (as `start_workers` does) each see the limits: the environment
    change and the start are one step, so one thread's restore cannot land under another's start. Without it, one
    of two workers of `geomdet serve` ran with unbounded BLAS, and a start whose exec read the environment while
    the other thread rewrote it ended with status 255 and no message (docs/service.md)."""
    import multiprocessing
    import os
    import threading

    from geomdet.service.workers import spawn

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    pipes = [multiprocessing.get_context("spawn").Pipe() for _ in range(8)]
    procs: list = [None] * len(pipes)

    def start(i):
        procs[i] = spawn(_report_env, (pipes[i][1],), 1)

    starters = [threading.Thread(target=start, args=(i,)) for i in range(len(pipes))]
    for t in starters:
        t.start()
    for t in starters:
        t.join(60)
    seen, codes = [], []
    for (ours, _), proc in zip(pipes, procs):
        seen.append(ours.recv() if ours.poll(60) else None)  # None: it ended without reporting
        proc.join(10)
        codes.append(proc.exitcode)
    assert codes == [0] * len(pipes)
    assert seen == [{"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}] * len(pipes)
    assert not any(k in os.environ for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"))
