"""Where a detect query is computed: in the service's own process (`InlineWorker`, a pipeline run by a worker
thread) or in a worker process of its own (`ProcessWorker`, the default of ``geomdet serve``).

Python runs one thread of a process at a time, so two worker threads and zenoh's callbacks take turns on the
interpreter lock: a detect whose Warp kernels, onnxruntime and numpy calls release and re-take the lock dozens of
times waits up to the switch interval (5 ms) at each turn while the other worker runs Python. A worker process has
its own interpreter, so two detects run on two cores at once and the service's callbacks never wait for a detect.
"""
from __future__ import annotations

import contextlib
import gc
import logging
import multiprocessing
import os
import threading
import time
from dataclasses import dataclass, replace
from multiprocessing import shared_memory

from geomdet.camera import CameraModel
from geomdet.clients.wire import WireError, WireFrame, WireLimits, decode_frame

from .handling import DetectParams, RequestError, detect_reply, to_frame

log = logging.getLogger("geomdet.service")
START_TIMEOUT_S = 300.0
"""Longest wait (seconds) for a worker process to build and warm up its pipeline (Warp may compile kernels)."""
SHARED_FRAME_BYTES = 4 << 20
"""Smallest shared-memory segment (bytes) a worker process gets for the frames handed to it (a raw 640x480 frame is
1.5 MB; a larger frame gets a larger segment)."""
JOB_TIMEOUT_S = 60.0
"""Longest wait (seconds) for one query's answer; past it the worker process is killed and started again. The
per-query bound keeps a detect within about a second of CPU, so only a hung process waits this long."""


@dataclass(frozen=True)
class Job:
    """One detect query for a worker: its parsed parameters, the frame (the message's bytes, or the latest frame
    already decoded) and that frame's age in seconds (None for a frame sent with the query)."""

    params: DetectParams
    frame: bytes | WireFrame
    age_s: float | None


@dataclass(frozen=True)
class SharedFrame:
    """A frame message the service wrote into the shared-memory segment ``name`` of a worker process: its first
    ``nbytes`` bytes (what the pipe carries instead of the message)."""

    name: str
    nbytes: int


class WorkerDied(RuntimeError):
    """A worker process ended while computing a query (it is restarted for the next one)."""


def compute(pipeline, job: Job, calibration: CameraModel | None, limits: WireLimits) -> tuple[dict, float]:
    """(reply body, decode milliseconds) for one job; the service adds its instance and times. Raises WireError
    and RequestError for bad requests, ValueError for frames the pipeline refuses."""
    t0 = time.perf_counter()
    wf = decode_frame(job.frame, limits) if isinstance(job.frame, (bytes, memoryview)) else job.frame
    frame = to_frame(wf, calibration)
    decode_ms = (time.perf_counter() - t0) * 1e3
    det = pipeline.detect(frame)
    body = detect_reply(det, wf, job.params, instance="", age_s=job.age_s, service_ms=0.0, camera=frame.camera)
    return body, decode_ms


def describe(pipeline) -> dict:
    """What ``info`` reports of a pipeline: device, classes and proposal parameters."""
    classifier = getattr(pipeline, "classifier", None)
    proposal = getattr(pipeline, "config", None)
    return {"device": str(getattr(pipeline, "device", "cpu")),
            "classes": list(getattr(classifier, "classes", [])) if classifier is not None else [],
            "params": proposal.to_dict() if hasattr(proposal, "to_dict") else {}}


class InlineWorker:
    """A pipeline run by a worker thread of the service process (one thread per pipeline)."""

    def __init__(self, pipeline, calibration: CameraModel | None, limits: WireLimits):
        self.pipeline, self.calibration, self.limits = pipeline, calibration, limits
        self.description = describe(pipeline)
        self.pid = os.getpid()

    def start(self) -> "InlineWorker":
        return self

    def answer(self, job: Job) -> tuple[dict, float]:
        return compute(self.pipeline, job, self.calibration, self.limits)

    def cpu_s(self) -> float:
        """CPU seconds of its own (none: they are the service process's)."""
        return 0.0

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class PipelineSpec:
    """How a worker process builds its pipeline: Warp device, model directory (None: no classifier), proposal
    parameters (ProposalConfig.to_dict()), onnxruntime threads."""

    device: str = "cpu"
    model: str | None = None
    proposal: dict | None = None
    threads: int = 1


BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def blas_threads(threads: int):
    """Environment for a worker process started inside: numpy's BLAS limited to the worker's share of the cores.
    Unbounded, each worker's BLAS spins a thread per core, and two workers on 2 cores ran a detect 2-3x slower
    (closed-loop capacity 25 Hz instead of 58 Hz). Variables the user set are kept."""
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARS}
    for k in BLAS_THREAD_VARS:
        os.environ.setdefault(k, str(max(1, int(threads))))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_SPAWNING = threading.Lock()
"""Held while a worker process starts: `blas_threads` changes the environment that the new process inherits, and
two threads that start workers at once (`start_workers`) restored it under each other's start, so a worker could
run without the limits (its BLAS spinning a thread per core) or be started while the environment was rewritten."""


def spawn(target, args: tuple, threads: int, name: str = "geomdet-worker"):
    """A started ``spawn`` process running ``target(*args)`` with numpy's BLAS limited to ``threads``
    (`blas_threads`); safe to call from several threads at once."""
    proc = multiprocessing.get_context("spawn").Process(target=target, args=args, name=name, daemon=True)
    with _SPAWNING, blas_threads(threads):
        proc.start()
    return proc


class ProcessWorker:
    """A pipeline in a worker process of its own (started with ``spawn``: zenoh's threads do not survive a fork).

    `answer` writes a query's frame message into a shared-memory segment of this worker and sends the job through a
    pipe (a 1.5 MB frame pickled through a pipe costs copies and a dozen wake-ups of both processes), then waits for
    the body (``shared=False``: the message goes through the pipe, as tools/worker_modes.py compares); the process
    exits when the pipe closes (the service stopped or died). A process that dies mid-query, or gives no answer
    within ``job_timeout`` seconds (then it is killed), costs that query (`WorkerDied`) and is started again.
    """

    def __init__(self, spec: PipelineSpec, calibration: CameraModel | None, limits: WireLimits,
                 start_timeout: float = START_TIMEOUT_S, job_timeout: float = JOB_TIMEOUT_S, shared: bool = True):
        self.spec, self.calibration, self.limits = spec, calibration, limits
        self.shared = shared
        self.start_timeout, self.job_timeout = start_timeout, job_timeout
        self.description: dict = {}
        self._proc = None
        self._conn = None
        self._shm: shared_memory.SharedMemory | None = None
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self) -> "ProcessWorker":
        """Start the process and wait until its pipeline is warm. Raises ValueError with the process's reason."""
        ours, theirs = multiprocessing.get_context("spawn").Pipe()
        proc = spawn(_child, (theirs, self.spec, self.calibration, self.limits), self.spec.threads)
        theirs.close()
        try:
            if not ours.poll(self.start_timeout):
                raise ValueError(f"a worker process did not build its pipeline within {self.start_timeout:g} s")
            kind, value = ours.recv()
        except (EOFError, OSError):
            kind, value = "failed", f"the worker process exited with status {proc.exitcode} while starting"
        except ValueError:
            proc.kill()
            proc.join(5)
            raise
        if kind != "ready":
            proc.join(5)
            raise ValueError(value)
        self._proc, self._conn, self.description = proc, ours, value
        return self

    def answer(self, job: Job) -> tuple[dict, float]:
        with self._lock:
            if not self._proc.is_alive():  # it died between queries (killed, out of memory): this one need not fail
                self._restart()
            if self.shared and isinstance(job.frame, bytes):
                job = replace(job, frame=self._share(job.frame))
            try:
                self._conn.send(job)
                if not self._conn.poll(self.job_timeout):
                    self._restart()  # kills it
                    raise WorkerDied(f"the worker process gave no answer within {self.job_timeout:g} s; restarted")
                kind, *value = self._conn.recv()
            except (EOFError, OSError):
                self._proc.join(1)
                code = self._proc.exitcode
                self._restart()
                raise WorkerDied(f"the worker process ended while computing the query (exit status {code})") \
                    from None
        if kind == "ok":
            return value[0], value[1]
        if kind == "request":
            raise RequestError(*value)
        if kind == "wire":
            raise WireError(*value)
        if kind == "value":
            raise ValueError(value[0])
        raise RuntimeError(value[0])

    def _share(self, message: bytes) -> SharedFrame:
        """Write a frame message into this worker's segment (a larger one replaces it when it does not fit); the
        caller holds the lock, and the process reads the segment only while computing that job."""
        if self._shm is None or self._shm.size < len(message):
            self._free_shared()
            self._shm = shared_memory.SharedMemory(create=True, size=max(SHARED_FRAME_BYTES, len(message)))
        self._shm.buf[:len(message)] = message
        return SharedFrame(self._shm.name, len(message))

    def _free_shared(self) -> None:
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def _restart(self) -> None:
        self._conn.close()
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        log.warning("worker process %s ended (status %s); starting another", self._proc.pid, self._proc.exitcode)
        self.start()

    def cpu_s(self) -> float:
        """CPU seconds (user + system) the process has used so far (Linux /proc; 0 where it cannot be read)."""
        try:
            with open(f"/proc/{self._proc.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, AttributeError, IndexError, ValueError):
            return 0.0

    def close(self, timeout: float = 10.0) -> None:
        """Ask the process to exit (it finishes its query first), kill it after ``timeout`` seconds."""
        if self._proc is None:
            return
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        self._conn.close()
        self._free_shared()


def _child(conn, spec: PipelineSpec, calibration: CameraModel | None, limits: WireLimits) -> None:
    """The worker process: build the pipeline, report ready, then answer jobs until None or the pipe closes."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the service stops us
    logging.basicConfig(level=logging.INFO, format="%(asctime)s geomdet serve worker: %(message)s")
    try:
        from geomdet.config import ProposalConfig

        from .server import build_pipelines

        config = ProposalConfig.from_dict(spec.proposal) if spec.proposal else None
        pipeline = build_pipelines(1, spec.device, spec.model, config, threads=spec.threads,
                                   calibration=calibration)[0]
    except Exception as e:  # the parent reports it and stops with status 2
        conn.send(("failed", str(e)))
        return
    gc.collect()
    gc.freeze()  # the ~150,000 objects of the imports and the warm-up: no collection walks them again mid-detect
    conn.send(("ready", describe(pipeline)))
    shared = _Attached()
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        try:
            if isinstance(job.frame, SharedFrame):
                job = replace(job, frame=shared.view(job.frame))
            reply = ("ok", *compute(pipeline, job, calibration, limits))
        except RequestError as e:
            reply = ("request", e.code, e.message)
        except WireError as e:
            reply = ("wire", e.code, e.message)
        except ValueError as e:
            reply = ("value", str(e))
        except Exception as e:  # a bug must cost one reply, never the worker
            log.exception("unexpected failure answering a detect query")
            reply = ("bug", type(e).__name__)
        try:
            conn.send(reply)
        except OSError:
            return


class _Attached:
    """The worker process's side of its shared-memory segment: attached once, again when the service replaces it."""

    def __init__(self):
        self._shm: shared_memory.SharedMemory | None = None

    def view(self, frame: SharedFrame) -> memoryview:
        """The frame message's bytes in the segment (decoding copies the arrays out of it)."""
        if self._shm is None or self._shm.name != frame.name:
            if self._shm is not None:
                try:
                    self._shm.close()
                except BufferError:  # a view of it still referenced somewhere: unmapped at exit instead
                    pass
            # attaching registers the name again with the resource tracker this process shares with the service
            # (a set: no change); the service unlinks it, or the tracker does if the service is killed
            self._shm = shared_memory.SharedMemory(frame.name)
        return self._shm.buf[:frame.nbytes]
