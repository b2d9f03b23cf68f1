"""`geomdet loadtest --processes`: the load split over processes with a zenoh session each, one merged report
(real sessions on loopback, a real DetectService with detect stand-ins)."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from geomdet.clients import open_session
from geomdet.clients.loadtest import _share
from geomdet.service.server import DetectService, ServiceConfig
from loopback import Quick, free_endpoint


class PeerCounter(Quick):
    """A 10 ms detect that records how many zenoh peers the service's session has while it runs."""

    def __init__(self, session):
        super().__init__(0.01)
        self.session, self.seen, self.lock = session, [], threading.Lock()

    def detect(self, frame):
        with self.lock:
            self.seen.append(len(list(self.session.info.peers_zid())))
        return super().detect(frame)


def _loadtest(ep: str, *args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "geomdet.cli", "loadtest", "--connect", ep, "--json",
                           "--no-progress", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_two_processes_send_the_whole_schedule_from_two_sessions_and_report_it_merged():
    ep = free_endpoint()
    session = open_session(listen=[ep])
    pipes = [PeerCounter(session), PeerCounter(session)]
    service = DetectService(session, pipes, ServiceConfig()).start()
    try:
        before = service.stats.snapshot()["counters"]["replies"]
        proc = _loadtest(ep, "--clients", "4", "--processes", "2", "--rate", "20", "--duration", "3",
                         "--warmup", "0.5")
        served = service.stats.snapshot()["counters"]["replies"] - before
    finally:
        service.close()
        session.close()
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["processes"] == 2 and r["clients"] == 4
    assert r["sent"] == 60 and r["replies"] == 60 and r["errors"] == 0 and r["lost"] == 0  # 20 Hz for 3 s in all
    assert served == 60 + 10  # and both processes' 0.5 s warm-up: 10 in all
    assert r["achieved_hz"] == pytest.approx(20.0, rel=0.15)  # interleaved, not 2 x 20 Hz nor bunched
    seen = pipes[0].seen + pipes[1].seen
    assert max(seen) == 3  # this process's session (info) and one per load-generator process
    cpu = r["cpu_ms_per_reply"]
    assert cpu["load_generator"] > 0 and cpu["service"] > 0
    assert r["latency_ms"]["p50"] >= 10.0  # each detect sleeps 10 ms


def test_the_clients_are_shared_round_robin():
    assert _share(4, 2) == [[0, 2], [1, 3]]
    assert _share(5, 3) == [[0, 3], [1, 4], [2]]
    assert sorted(k for s in _share(8, 3) for k in s) == list(range(8))


@pytest.mark.slow
def test_more_processes_than_clients_is_refused_at_once():
    t = time.monotonic()
    proc = _loadtest(free_endpoint(), "--clients", "2", "--processes", "3", timeout=60)
    assert proc.returncode == 2 and "--processes" in proc.stderr, proc.stderr
    assert time.monotonic() - t < 30


@pytest.mark.slow
def test_processes_without_a_service_end_with_an_error_in_bounded_time():
    t = time.monotonic()
    proc = _loadtest(free_endpoint(), "--clients", "2", "--processes", "2", "--duration", "2", timeout=90)
    assert proc.returncode == 1 and "error" in proc.stderr, proc.stderr
    assert time.monotonic() - t < 60
