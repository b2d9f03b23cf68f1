"""Shared by the zenoh tests: a free loopback endpoint, the bundled frames, the bound on waits, pipeline
stand-ins, wire helpers and a `geomdet serve` subprocess."""
import json
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from geomdet.clients import wire
from geomdet.result import Detection

MOSD = Path(__file__).resolve().parent.parent / "geomdet" / "data" / "mosd"
WAIT = 20.0  # generous bound for anything that should happen "soon"; never a measured time
CAMERA = json.loads((MOSD / "camera.json").read_text())
SMALL_CAM = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
SMALL_DEPTH = np.full((48, 64), 800, np.uint16)


def free_endpoint() -> str:
    """A zenoh TCP endpoint on 127.0.0.1 at a port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class Gate:
    """A pipeline stand-in that blocks every detect until released, then returns no objects."""

    def __init__(self):
        self.entered = threading.Semaphore(0)
        self.release = threading.Event()
        self.device = "cpu"

    def detect(self, frame):
        self.entered.release()
        self.release.wait(WAIT)
        return Detection([], None, {"total": 0.0})


def get(session, key, payload=None, timeout=WAIT, **params):
    """(ok JSON or None, error JSON or None) of the first reply; fails the test when there is none."""
    sel = zenoh.Selector(key, {k: str(v) for k, v in params.items()}) if params else key
    for reply in session.get(sel, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes()), None
        return None, json.loads(reply.err.payload.to_bytes())
    pytest.fail(f"no reply on {key}")


def rewrite(payload: bytes, edit, body: bytes | None = None) -> bytes:
    """The message with its header JSON changed by ``edit(header)`` (and optionally another body)."""
    _, _, _, hlen = wire.PREFIX.unpack_from(payload)
    header = json.loads(payload[12:12 + hlen])
    edit(header)
    h = json.dumps(header).encode()
    return wire.PREFIX.pack(wire.MAGIC, 1, 0, len(h)) + h + (payload[12 + hlen:] if body is None else body)


class Quick:
    """A pipeline stand-in that answers after ``delay`` seconds with no objects."""

    device = "cpu"

    def __init__(self, delay: float = 0.0, fail: Exception | None = None):
        self.delay, self.fail = delay, fail

    def detect(self, frame):
        time.sleep(self.delay)
        if self.fail is not None:
            raise self.fail
        return Detection([], None, {"total": 0.0})


class ServeProcess:
    """A running `geomdet serve` (``proc``) on ``endpoint``; ``output`` is everything it printed so far (stdout and
    stderr together, read by a thread so that the process never blocks on a full pipe)."""

    def __init__(self, cmd: list[str], endpoint: str):
        self.endpoint = endpoint
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self._lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self._lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()

    @property
    def output(self) -> str:
        return "".join(self._lines)

    def finish(self) -> None:
        """Kill the process if it still runs, and wait for the rest of its output."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(WAIT)
        self._reader.join(WAIT)


@contextmanager
def serve_process(*args, endpoint: str | None = None, argv: list[str] | None = None):
    """`geomdet serve --listen ENDPOINT ARGS...` as a subprocess (``argv``: the command line up to and including
    ``serve`` instead of ``python -m geomdet.cli serve``); yields a `ServeProcess`. Whatever happens in the block,
    a process still running at its end is killed, so a failing test leaves no service behind."""
    endpoint = endpoint or free_endpoint()
    cmd = [*(argv or [sys.executable, "-m", "geomdet.cli", "serve"]), "--listen", endpoint, *map(str, args)]
    served = ServeProcess(cmd, endpoint)
    try:
        yield served
    finally:
        served.finish()
