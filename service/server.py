"""`geomdet serve`: the zenoh perception service.

Under ``geomdet/<camera-id>/`` it declares ``detect`` (queryable: a frame in, the detect JSON out; an empty
payload means "the latest published frame"), ``frames`` (subscriber: a camera driver publishes frames here),
``info`` (queryable: version, model, classes, parameters, device, counters) and the liveliness token
``alive/<instance>``. Detect queries go to a bounded queue served by one worker thread per pipeline (`geomdet serve`:
each thread hands its queries to a worker process, service/workers.py); a full queue answers ``busy`` at once.
docs/service.md describes the service, docs/wire.md the messages.
"""
from __future__ import annotations

import argparse
import copy
import gc
import json
import logging
import os
import queue
import re
import signal
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import zenoh

from geomdet import __version__
from geomdet.camera import CameraModel
from geomdet.clients.replay import load_frames, replay
from geomdet.clients.session import DEFAULT_ENDPOINT, file_endpoints, is_wildcard, zenoh_config
from geomdet.clients.wire import VERSION as WIRE_VERSION
from geomdet.clients.wire import Keys, WireError, WireLimits, decode_frame, encode_error
from geomdet.io.rerun_view import ViewerError, open_viewer

from .handling import LatestFrame, RequestError, Stats, client_wait, parse_params, to_frame
from .workers import InlineWorker, Job, PipelineSpec, ProcessWorker

log = logging.getLogger("geomdet.service")
STALL_CLOSE_MS = 500
"""A peer that stops reading its socket holds a blocking message (a reply, a declaration) at most this long (ms)
before zenoh closes its link, instead of zenoh's 5 s, so it cannot hold up a worker and every other client."""
JSON = zenoh.Encoding.APPLICATION_JSON
REPLY_THREADS = 8
"""Threads that send the workers' replies: a reply blocked by a peer that stops reading holds one of them (until
zenoh closes that link), never a worker, so other clients' queries go on being computed and answered."""
LATEST_REPLIES = 16
"""Distinct parameter sets (classes, min_score, frame) whose detect_latest reply is kept for the latest frame."""


@dataclass(frozen=True)
class ServiceConfig:
    """camera_id: the key chunk in ``geomdet/<camera_id>/...``; queue: detect queries (>= 1) that may wait for a
    worker before new ones get ``busy`` (a refusal is not free: the whole frame has crossed the network first, so
    the default lets 8 closed-loop clients of 2 workers wait rather than be refused and resend); limits: wire-format
    bounds (bytes, pixels); model: model directory (reported by ``info``)."""

    camera_id: str = "cam0"
    queue: int = 8
    limits: WireLimits = field(default_factory=WireLimits)
    model: str | None = None
    typical_window_s: float = 5.0
    """How long (seconds) an answered query's compute time counts in `DetectService.typical_compute_s`: an
    estimate older than this is dropped, so one slow detect (a first compilation) cannot make every later
    query look too late to compute, with no new answer to correct it. A busy service answers many queries in
    this time; an idle one needs no estimate."""


class DetectService:
    """Serve detect/info/frames on an open zenoh session; one worker thread per pipeline.

    pipelines: objects with ``detect(frame) -> geomdet.result.Detection`` (e.g. `geomdet.pipeline.Pipeline`),
    one per worker, each used by one thread only, or started `ProcessWorker`s (a pipeline in a process of its
    own; closed with the service); calibration: the camera used for frames that carry none.
    """

    def __init__(self, session: zenoh.Session, pipelines: list, config: ServiceConfig = ServiceConfig(),
                 calibration: CameraModel | None = None):
        if not pipelines:
            raise ValueError("DetectService needs at least one pipeline")
        self.session = session
        self.config = config
        self.keys = Keys(config.camera_id)
        self.instance = str(session.zid())
        self.calibration = calibration
        self.stats = Stats()
        self.latest = LatestFrame()
        self._pipelines = [p if isinstance(p, ProcessWorker) else InlineWorker(p, calibration, config.limits)
                           for p in pipelines]
        self._jobs: queue.Queue = queue.Queue(maxsize=max(1, config.queue))
        self._lock = threading.Lock()
        self._closing = False
        self._declared: list = []
        self._workers: list[threading.Thread] = []
        self._replier = ThreadPoolExecutor(REPLY_THREADS, thread_name_prefix="geomdet-reply")
        self._started = time.time()
        self._compute_s: deque = deque(maxlen=64)  # (finished at, seconds a worker took) per answered query
        self._latest_replies: tuple = (None, {})  # (latest frame, {params: reply body}) of detect_latest

    def start(self) -> "DetectService":
        """Start the workers, declare the key expressions, then the liveliness token."""
        for i, pipe in enumerate(self._pipelines):
            t = threading.Thread(target=self._work, args=(pipe,), name=f"geomdet-worker-{i}", daemon=True)
            t.start()
            self._workers.append(t)
        s = self.session
        shared, own = self.keys.detect, self.keys.detect_on(self.instance)
        # complete=True: a query on the shared key goes to one instance, not to all (see docs/service.md)
        self._declared = [s.declare_queryable(shared, lambda q: self._on_detect(q, shared), complete=True),
                          s.declare_queryable(own, lambda q: self._on_detect(q, own), complete=True),
                          s.declare_queryable(self.keys.info, self._on_info),
                          s.declare_subscriber(self.keys.frames, self._on_frame),
                          s.liveliness().declare_token(self.keys.alive(self.instance))]
        return self

    def close(self, timeout: float = 30.0) -> None:
        """Withdraw the token, answer every accepted query (new ones get ``shutting_down``), stop the workers,
        then withdraw the key expressions. Waits at most ``timeout`` seconds for the workers."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
        self._undeclare(self._declared[-1:])  # the liveliness token first: clients stop choosing this instance
        for _ in self._workers:
            self._jobs.put(None)
        deadline = time.monotonic() + timeout
        for t in self._workers:
            t.join(max(0.0, deadline - time.monotonic()))
        if any(t.is_alive() for t in self._workers):
            log.warning("a worker is still busy after %g s; closing anyway", timeout)
        self._replier.shutdown(wait=True)  # every computed reply sent (a stalled link holds one STALL_CLOSE_MS)
        self._undeclare(reversed(self._declared[:-1]))
        for worker in self._pipelines:
            worker.close()

    @staticmethod
    def _undeclare(entities) -> None:
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as e:  # the session is already closed
                log.debug("undeclare: %s", e)

    def _latest_body(self, job: Job) -> dict | None:
        """The reply body already computed for this latest frame with these parameters (a copy, its age updated),
        or None: detect_latest queries that come faster than the camera publishes cost one detect per frame and
        filter (``max_age`` changes no reply)."""
        with self._lock:
            frame, bodies = self._latest_replies
            done = bodies.get(replace(job.params, max_age=None)) if frame is job.frame else None
        if done is None:
            return None
        body = copy.deepcopy(done)
        body["frame"]["age_s"] = round(job.age_s, 4)
        return body

    def _keep_latest(self, job: Job, body: dict) -> None:
        """Remember a detect_latest reply for `_latest_body` (the caller holds the lock); a new frame forgets the
        last one's, and at most LATEST_REPLIES are kept."""
        frame, bodies = self._latest_replies
        if frame is not job.frame:
            self._latest_replies = frame, bodies = job.frame, {}
        if len(bodies) < LATEST_REPLIES:
            bodies[replace(job.params, max_age=None)] = copy.deepcopy(body)

    def typical_compute_s(self) -> float:
        """The median time (seconds) a worker took for the queries answered in the last ``typical_window_s``
        (0 if none): a query that has waited so long that this would take it past its client's wait is answered
        ``expired`` at once."""
        since = time.perf_counter() - self.config.typical_window_s
        with self._lock:
            recent = sorted(s for done, s in self._compute_s if done >= since)
        return recent[len(recent) // 2] if recent else 0.0

    def retry_after_ms(self) -> int | None:
        """When a refused query should come back (ms): the time the workers, at the typical pace of recent
        detects, take to start one more waiting query and so free a place in the queue; None before the first."""
        typical = self.typical_compute_s()
        return max(1, round(typical * 1e3 / len(self._workers))) if typical > 0 else None

    @property
    def waiting(self) -> int:
        """Accepted detect queries waiting for a worker."""
        return self._jobs.qsize()

    def __enter__(self) -> "DetectService":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- zenoh callbacks: quick, never raise -------------------------------------------------------------

    def _on_detect(self, query: zenoh.Query, key: str) -> None:
        self.stats.count("queries")
        with self._lock:
            closing = self._closing
            if not closing:
                try:
                    self._jobs.put_nowait((query, key, time.perf_counter()))
                    return
                except queue.Full:
                    pass
        if closing:
            self._reply_err(query, "shutting_down", "the service is stopping")
        else:
            self.stats.count("busy")
            after = self.retry_after_ms()
            self._reply_err(query, "busy", f"all {len(self._workers)} workers busy and {self._jobs.maxsize} "
                                           f"queries waiting; retry "
                                           + (f"in {after} ms" if after is not None else "later"),
                            retry_after_ms=after)

    def _on_info(self, query: zenoh.Query) -> None:
        self._reply(query, self.keys.info, json.dumps(self.info()).encode())

    def _on_frame(self, sample: zenoh.Sample) -> None:
        n = self.stats.count("frames")
        try:
            wf = decode_frame(sample.payload.to_bytes(), self.config.limits)
            to_frame(wf, self.calibration)  # a frame that detect_latest could not use must not replace a good one
        except (WireError, RequestError, ValueError) as e:
            self._reject_frame(n, str(e))
        except Exception as e:  # a bug must cost one frame, never the subscriber
            log.exception("unexpected failure decoding frame %d", n)
            self._reject_frame(n, f"unexpected failure ({type(e).__name__})")
        else:
            self.latest.put(wf)

    def _reject_frame(self, n: int, why: str) -> None:
        bad = self.stats.count("frames_rejected")
        if bad == 1 or bad % 100 == 0:
            log.warning("rejected frame %d on %s (%d rejected so far): %s", n, self.keys.frames, bad, why)

    # -- workers ---------------------------------------------------------------------------------------

    def _work(self, worker) -> None:
        while (job := self._jobs.get()) is not None:
            query, key, t_arrival = job
            try:
                self._answer(worker, query, key, t_arrival)
            except Exception as e:  # a bug must cost one reply, never the worker
                log.exception("unexpected failure answering a detect query")
                # the exception's text stays in the log: it may name files and build paths of this host
                self._send(self._reply_err, query, "internal",
                           f"unexpected failure ({type(e).__name__}); see the service log")
            finally:
                del query, job  # dropping the query finalizes it (zenoh ends the client's wait)

    def _answer(self, worker, query: zenoh.Query, key: str, t_arrival: float) -> None:
        waited = time.perf_counter() - t_arrival
        wait = client_wait(query.parameters)
        typical = self.typical_compute_s()
        if wait is not None and waited + typical > wait:  # under overload, work only for replies that can arrive
            self.stats.count("expired")
            return self._send(self._reply_err, query, "expired",
                              f"the query waited {waited:.3f} s for a worker; with the {typical:.3f} s a detect "
                              f"typically takes here, its reply would come after the {wait:g} s its client waits")
        try:
            params = parse_params(query.parameters)
            payload = query.payload
            if payload is None or len(payload) == 0:
                job = Job(params, *self.latest.get(params.max_age))
                body, decode_ms = self._latest_body(job), 0.0
            else:
                job, body = Job(params, payload.to_bytes(), None), None
            if body is None:
                t_work = time.perf_counter()
                body, decode_ms = worker.answer(job)
                done = time.perf_counter()
                with self._lock:
                    self._compute_s.append((done, done - t_work))
                    if not isinstance(job.frame, bytes):
                        self._keep_latest(job, body)
        except (WireError, RequestError) as e:
            return self._send(self._reply_err, query, e.code, e.message)
        except ValueError as e:  # FrameError and the pipeline's own checks
            return self._send(self._reply_err, query, "bad_frame", str(e))
        ms = (time.perf_counter() - t_arrival) * 1e3
        body["instance"] = self.instance
        body["timing_ms"].update(service=round(ms, 3), queue=round(waited * 1e3, 3), decode=round(decode_ms, 3))
        self._send(self._reply_detect, query, key, json.dumps(body).encode(), ms)

    def _send(self, reply, query: zenoh.Query, *args) -> None:
        """Have a reply thread call ``reply(query, *args)``; the query is finalized (its client's wait ended) when
        that thread drops it. A worker never waits for a client's socket."""
        try:
            self._replier.submit(self._reply_logged, reply, query, *args)
        except RuntimeError:  # closed: a worker still busy past close's timeout replies itself
            self._reply_logged(reply, query, *args)

    @staticmethod
    def _reply_logged(reply, query: zenoh.Query, *args) -> None:
        try:
            reply(query, *args)
        except Exception:  # a bug must cost one reply, never a reply thread
            log.exception("unexpected failure sending a reply")

    def _reply_detect(self, query: zenoh.Query, key: str, payload: bytes, ms: float) -> None:
        if self._reply(query, key, payload):
            self.stats.replied(ms)

    def _reply(self, query: zenoh.Query, key: str, payload: bytes) -> bool:
        try:
            query.reply(key, payload, encoding=JSON)
            return True
        except zenoh.ZError as e:
            log.warning("could not reply on %s: %s", key, e)
            return False

    def _reply_err(self, query: zenoh.Query, code: str, message: str, retry_after_ms: int | None = None) -> None:
        self.stats.error(code)
        try:
            query.reply_err(encode_error(code, message, retry_after_ms), encoding=JSON)
        except zenoh.ZError as e:
            log.warning("could not send error reply %s: %s", code, e)

    def info(self) -> dict:
        """The ``info`` reply."""
        first = self._pipelines[0].description
        times = os.times()
        age = self.latest.age()
        return {"service": "geomdet", "version": __version__, "wire_version": WIRE_VERSION,
                "camera_id": self.config.camera_id, "instance": self.instance, "pid": os.getpid(),
                "device": first["device"], "model": self.config.model, "classes": first["classes"],
                "params": first["params"], "worker_pids": [w.pid for w in self._pipelines],
                "workers": len(self._workers), "queue": self._jobs.maxsize, "waiting": self.waiting,
                "max_payload_bytes": self.config.limits.max_payload_bytes,
                "stored_camera": self.calibration.to_dict() if self.calibration is not None else None,
                "latest_frame_age_s": None if age is None else round(age, 4),
                "uptime_s": round(time.time() - self._started, 3),
                "cpu_s": round(times.user + times.system + times.children_user + times.children_system
                               + sum(w.cpu_s() for w in self._pipelines), 3),
                "service_cpu_s": round(times.user + times.system, 3),
                "worker_cpu_s": [round(w.cpu_s(), 3) for w in self._pipelines],
                "cpu_count": os.cpu_count(),
                **self.stats.snapshot()}


# -- command line ----------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera-id", default="cam0", help="key chunk: serve geomdet/<id>/... (default cam0)")
    parser.add_argument("--model", metavar="DIR", help="trained model directory (labels.json + model.onnx); "
                                                       "without it every object is labelled 'object'")
    parser.add_argument("--device", default="cpu", help="Warp device for the pipeline: cpu or cuda:N")
    parser.add_argument("--listen", nargs="*", metavar="ENDPOINT", default=None,
                        help=f"zenoh endpoints to listen on (default: the --config file's, else {DEFAULT_ENDPOINT}); "
                             f"none at all needs --connect")
    parser.add_argument("--any-interface", action="store_true",
                        help="allow listening on every interface (tcp/0.0.0.0:..., tcp/[::]:...); refused otherwise")
    parser.add_argument("--connect", nargs="*", metavar="ENDPOINT", default=[], help="zenoh endpoints to connect to")
    parser.add_argument("--config", metavar="FILE", help="zenoh JSON5 config file (--listen/--connect override it)")
    parser.add_argument("--multicast", action="store_true", help="enable zenoh multicast scouting (off by default)")
    parser.add_argument("--camera", metavar="JSON", help="stored calibration (camera.json) for frames sent without one")
    parser.add_argument("--proposal-config", metavar="JSON",
                        help="ProposalConfig as a JSON object file: the nested form of ProposalConfig.to_dict() "
                             '(e.g. {"split": {"enabled": false}}; ProposalConfig.paper().to_dict() is the paper\'s '
                             'pipeline) or the flat keys of earlier versions (e.g. {"split": false}); '
                             "default: ProposalConfig()")
    parser.add_argument("--workers", type=int, default=2, help="detect queries processed at once, each in a worker "
                                                               "process of its own (default 2)")
    parser.add_argument("--worker-threads", action="store_true",
                        help="run the workers as threads of the service process instead (less memory, but they take "
                             "turns on Python's interpreter lock; always so with --rerun*)")
    parser.add_argument("--queue", type=int, default=8, help="queries that may wait for a worker (default 8)")
    parser.add_argument("--max-payload-mb", type=float, default=32.0, help="largest accepted frame message (MiB)")
    parser.add_argument("--stall-close-ms", type=int, default=STALL_CLOSE_MS,
                        help=f"close the link of a peer that has not read a blocking message for this long (ms; "
                             f"default {STALL_CLOSE_MS}, zenoh's own 5000)")
    parser.add_argument("--replay", metavar="PATH", help="also act as a camera driver: publish the NAME-color.png / "
                                                         "NAME-depth.png frames of folder PATH, or the colour/depth "
                                                         "pairs of ROS bag PATH, on geomdet/<id>/frames")
    parser.add_argument("--replay-fps", type=float, default=5.0, help="frames per second for --replay (default 5)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    from geomdet.io import bag, rerun_view, ros2_bridge

    bag.add_arguments(parser.add_argument_group("--replay of a ROS bag"))
    rerun_view.add_arguments(parser)
    ros2_bridge.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s geomdet serve: %(message)s")
    try:
        limits = WireLimits(max_payload_bytes=int(args.max_payload_mb * 1024 * 1024))
        config = ServiceConfig(camera_id=args.camera_id, queue=args.queue, limits=limits, model=args.model)
        if args.workers < 1 or args.queue < 1:
            raise ValueError("--workers and --queue must be at least 1")
        if getattr(args, "stall_close_ms", STALL_CLOSE_MS) < 1:
            raise ValueError("--stall-close-ms must be at least 1")
        calibration = CameraModel.load(args.camera) if args.camera else None
        if args.replay and not args.replay_fps > 0:
            raise ValueError("--replay-fps must be positive")
        recorded = load_recorded(args) if args.replay else None
        proposal = load_proposal_config(args.proposal_config)
        if args.config and not os.path.isfile(args.config):
            raise FileNotFoundError(f"zenoh config file not found: {args.config}")
        zconfig, listen, connect = session_config(args)  # before the slow part: endpoint mistakes end at once
        viewed = any(getattr(args, k, None) for k in ("rerun", "rerun_save", "rerun_connect"))
        in_process = getattr(args, "worker_threads", False) or viewed  # the viewer lives in this process
        pipelines = (build_pipelines(args.workers, args.device, args.model, proposal, calibration=calibration)
                     if in_process else
                     start_workers(args.workers, args.device, args.model, proposal, calibration, limits))
        session = zenoh.open(zconfig)
        try:
            viewer = open_viewer(args, "geomdet serve")
            if viewer is not None:
                pipelines = [ViewedPipeline(p, viewer) for p in pipelines]
            service = DetectService(session, pipelines, config, calibration)
            ros2 = (start_ros2(args, session, calibration, viewer, service.latest.put, proposal)
                    if args.ros2 else None)
        except BaseException:
            session.close()
            raise
    except (ValueError, OSError, ImportError, zenoh.ZError, ViewerError) as e:
        log.error("error: %s", re.sub(r" at /\S+\.rs:\d+\.?", "", str(e)))  # drop zenoh's Rust source locations
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    gc.collect()
    gc.freeze()  # what start-up built lives as long as the service: collections no longer walk it
    service.start()
    log.info("serving %s/{detect,frames,info} as instance %s; listening on %s, connecting to %s (%s, multicast "
             "%s); %d worker %s, queue %d, device %s, model %s", f"geomdet/{config.camera_id}", service.instance,
             ", ".join(listening_addresses(listen)) or "nothing", ", ".join(connect) or "nothing",
             json.loads(zconfig.get_json("mode")), "on" if args.multicast else "off", args.workers,
             "threads" if in_process else "processes", args.queue, service.info()["device"], args.model or "none")
    replayer = None
    if recorded is not None:
        count, publish = recorded
        replayer = threading.Thread(target=publish, name="geomdet-replay", daemon=True,
                                    args=(session, service.keys.frames, args.replay_fps, stop))
        replayer.start()
        log.info("replaying %d frames of %s at %g fps on %s", count, args.replay, args.replay_fps,
                 service.keys.frames)
    stop.wait()
    log.info("stopping: withdrawing the token, answering accepted queries")
    if replayer is not None:
        replayer.join()
    if ros2 is not None:
        ros2.close()
        log.info("ROS 2: %s", ros2.stats())
    service.close()
    session.close()
    if viewer is not None:
        viewer.close()
    snap = service.stats.snapshot()
    log.info("stopped after %d queries (%d errors)", snap["counters"]["queries"], snap["counters"]["errors"])
    return 0


def session_config(args: argparse.Namespace) -> tuple[zenoh.Config, list[str], list[str]]:
    """(zenoh config, listen endpoints, connect endpoints) for `geomdet serve`. Listen endpoints come from
    --listen, else the --config file, else DEFAULT_ENDPOINT; wildcard addresses need --any-interface, and a
    session that would neither listen nor connect is refused. Raises ValueError naming the fix."""
    listen = args.listen
    if listen is None and not args.config:
        listen = [DEFAULT_ENDPOINT]
    zconfig = zenoh_config(listen=listen or (), connect=args.connect, multicast=args.multicast,
                           config_file=args.config,
                           stall_close_ms=getattr(args, "stall_close_ms", STALL_CLOSE_MS))
    listen, connect = file_endpoints(zconfig, "listen"), file_endpoints(zconfig, "connect")
    wild = [e for e in listen if is_wildcard(e)]
    if wild and not args.any_interface:
        raise ValueError(f"refusing to listen on every interface ({', '.join(wild)}): any host on the network could "
                         f"query the service or publish frames; name one address (e.g. {DEFAULT_ENDPOINT}), or pass "
                         f"--any-interface to allow it")
    if not listen and not connect and not args.multicast:
        raise ValueError("the service would neither listen nor connect: give --listen ENDPOINT, --connect ENDPOINT "
                         "(e.g. a router), or endpoints in the --config file")
    return zconfig, listen, connect


def listening_addresses(endpoints: list[str]) -> list[str]:
    """The endpoints with the port the OS chose for a ``:0`` one, read from this process's listening TCP sockets
    (Linux /proc); the configured text where that cannot be read."""
    if not any(e.rsplit(":", 1)[-1].split("#")[0] == "0" for e in endpoints):
        return list(endpoints)
    try:
        inodes = set()
        for fd in os.listdir("/proc/self/fd"):
            try:
                link = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:  # closed meanwhile (the listing's own descriptor)
                continue
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
        ports = []
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            with open(table) as f:
                for line in list(f)[1:]:
                    cols = line.split()
                    if cols[3] == "0A" and cols[9] in inodes:  # state LISTEN, owned by this process
                        ports.append(int(cols[1].rsplit(":", 1)[1], 16))
    except OSError:
        return list(endpoints)
    out = []
    for e in endpoints:
        proto, _, port = e.partition("#")[0].rpartition(":")
        out.extend([f"{proto}:{p}" for p in sorted(ports)] if port == "0" and ports else [e])
    return out


def load_proposal_config(path: str | None):
    """ProposalConfig from a JSON object file of its fields (None: the defaults). Raises ValueError naming the
    problem."""
    from geomdet.pipeline import ProposalConfig

    if path is None:
        return ProposalConfig()
    try:
        with open(path) as f:
            d = json.load(f)
    except OSError as e:
        raise ValueError(f"--proposal-config: cannot read {path}: {e}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"--proposal-config: {path} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise ValueError(f"--proposal-config: {path} must hold a JSON object of ProposalConfig fields")
    try:
        return ProposalConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"--proposal-config {path}: {e}") from None


def load_recorded(args):
    """(frame count, publish(session, key, fps, stop)) for --replay: a ROS bag's colour/depth pairs, streamed from
    the bag, or a folder's PNG pairs."""
    from geomdet.io import bag

    if bag.is_bag(args.replay):
        camera = CameraModel.load(args.camera) if args.camera else None
        source = bag.BagSource(args.replay, args.color_topic, args.depth_topic, args.info_topic, camera,
                               args.tolerance)
        return len(source), lambda session, key, fps, stop: bag.replay(source, session, key, fps, stop)
    camera, frames = load_frames(args.replay)
    return len(frames), lambda session, key, fps, stop: replay(session, key, camera, frames, fps, stop)


def start_ros2(args, session, calibration, viewer, on_frame, proposal=None):
    """The --ros2 node on the service's session, with pipelines of its own (ProposalConfig ``proposal``, None: the
    defaults); ``on_frame(WireFrame)`` gets every colour/depth pair (the service's latest frame, for detect_latest
    queries)."""
    from geomdet.io.ros2 import default_domain
    from geomdet.io.ros2_bridge import Ros2Detector, Ros2Topics

    if args.ros2_workers < 1:
        raise ValueError("--ros2-workers must be at least 1")
    pipelines = build_pipelines(args.ros2_workers, args.device, args.model, proposal)
    domain = default_domain() if args.domain is None else args.domain
    topics = Ros2Topics(args.ros2_color, args.ros2_depth, args.ros2_info, args.ros2_output)
    hook = (lambda frame, det: viewer.log_frame(frame, det, stamp=time.time())) if viewer is not None else None
    node = Ros2Detector(session, pipelines, topics=topics, domain=domain, camera=calibration,
                        on_detection=hook, on_frame=on_frame).start()
    log.info("ROS 2 node geomdet on domain %d: %s + %s + %s -> %s/{detections_3d,detections_2d,markers}", domain,
             topics.color, topics.depth, topics.info, topics.output)
    return node


class ViewedPipeline:
    """A pipeline whose every detection is also logged to a Rerun viewer (``serve --rerun``)."""

    def __init__(self, pipeline, viewer):
        self.pipeline, self.viewer = pipeline, viewer
        self.device, self.config = pipeline.device, pipeline.config
        self.classifier = getattr(pipeline, "classifier", None)

    def detect(self, frame):
        det = self.pipeline.detect(frame)
        self.viewer.log_frame(frame, det, stamp=time.time())
        return det


def threads_per_worker(n: int) -> int:
    """onnxruntime threads for each of n workers: the CPU cores split between them, at least one."""
    return max(1, (os.cpu_count() or 1) // n)


def build_pipelines(n: int, device: str, model: str | None, config=None, threads: int | None = None,
                    calibration: CameraModel | None = None) -> list:
    """n warmed-up pipelines on ``device`` with ProposalConfig ``config`` (None: defaults) sharing one classifier
    (or none) with ``threads`` onnxruntime threads (None: the CPU cores split between the workers), each warmed up
    by a detect on a synthetic frame of ``calibration``'s sizes (None: 640x480). Raises ValueError/ImportError
    with a message for the user."""
    from geomdet.pipeline import Pipeline, ProposalConfig

    config = config or ProposalConfig()
    threads = threads if threads is not None else threads_per_worker(n)
    classifier = load_classifier(model, threads=threads) if model else None
    try:
        pipelines = [Pipeline(config, device=device, classifier=classifier) for _ in range(n)]
    except Exception as e:  # Warp raises plain exceptions for unknown or unavailable devices
        raise ValueError(f"cannot use device {device!r}: {e}") from None
    for pipeline in pipelines:  # each its own first detect (voxel graph, buffers) before any client's
        pipeline.warmup(camera=calibration)
    return pipelines


def start_workers(n: int, device: str, model: str | None, config, calibration: CameraModel | None,
                  limits: WireLimits) -> list[ProcessWorker]:
    """n worker processes, each with a warmed-up pipeline whose classifier gets its share of the CPU cores
    (`threads_per_worker`), started side by side. Raises ValueError with the first one's reason when any fails to
    start."""
    spec = PipelineSpec(device, model, config.to_dict() if config is not None else None, threads_per_worker(n))
    workers = [ProcessWorker(spec, calibration, limits) for _ in range(n)]
    errors: list[Exception] = []

    def start(worker):
        try:
            worker.start()
        except Exception as e:  # any failure stops the service with its reason, never leaves a worker unstarted
            errors.append(e)

    starters = [threading.Thread(target=start, args=(w,), daemon=True) for w in workers]
    for t in starters:
        t.start()
    for t in starters:
        t.join()
    if errors:
        for worker in workers:
            worker.close()
        raise ValueError(str(errors[0]))
    return workers


def load_classifier(model_dir: str, threads: int):
    """geomdet.recognition.Classifier.load with ``threads`` onnxruntime threads, and a clear error when recognition
    is unavailable."""
    try:
        from geomdet.recognition import Classifier
    except ImportError as e:
        raise ImportError(f"--model needs geomdet.recognition.Classifier, which is not available ({e}); "
                          f"serve without --model to label every object 'object'") from None
    return Classifier.load(model_dir, threads=threads)
