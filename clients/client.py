"""Clients of the geomdet service: `DetectClient` (blocking) and `AsyncDetectClient` (asyncio).

    from geomdet.clients import DetectClient
    with DetectClient(camera="cam0", connect=["tcp/127.0.0.1:7447"]) as client:
        client.wait_for_service(timeout=10)
        result = client.detect(color, depth, camera_json)
        for obj in result.objects:
            print(obj.label, obj.position)
"""
from __future__ import annotations

import asyncio
import functools
import json
import random
import threading
import time
import weakref
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import zenoh

from .results import DetectError, DetectResult, DetectTimeout, ServiceBusy, ServiceInfo, error_for
from .session import DEFAULT_ENDPOINT, file_endpoints, zenoh_config
from .wire import Keys, decode_error, decode_retry_after, encode_frame

DEFAULT_TIMEOUT = 2.0
"""Seconds a query waits for its reply."""

BACKOFF_S = (0.005, 0.25)
"""First and largest pause (seconds) before asking again when every instance answered ``busy``; each pause is
drawn uniformly below min(largest, first * 2**attempt) ("full jitter"), so clients that were refused together
do not come back together."""


SEND_THREADS = 2
"""Threads that hand an `AsyncDetectClient`'s frame messages to zenoh. Sending a 1.5 MB frame blocks its caller
until zenoh has queued all of it (milliseconds, more while the service's process waits for a core); on the event
loop, that wait would hold back every reply that arrives meanwhile and every other task."""
SEND_OFF_LOOP_BYTES = 64 * 1024
"""Payloads at least this large (bytes: one zenoh batch) are sent from those threads; smaller ones at once."""


class _Instances:
    """Live service instances (seen through their liveliness tokens) and this client's queries in flight to each.

    zenoh sends a query on the shared ``detect`` key to one fixed instance (they are declared complete), so the
    client spreads its queries itself: each goes to ``detect/<instance>`` of the instance with the fewest of this
    client's queries in flight (ties in turn)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._load: dict[str, int] = {}
        self._turn = 0

    def on_token(self, sample: zenoh.Sample) -> None:
        instance = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._load.setdefault(instance, 0)
                self._cond.notify_all()
            else:
                self._load.pop(instance, None)

    def names(self) -> list[str]:
        with self._cond:
            return sorted(self._load)

    def wait(self, timeout: float) -> list[str]:
        with self._cond:
            self._cond.wait_for(lambda: self._load, timeout)
            return sorted(self._load)

    def acquire(self, exclude: Sequence[str]) -> str | None:
        with self._cond:
            free = [k for k in self._load if k not in exclude]
            if not free:
                return None
            low = min(self._load[k] for k in free)
            ties = sorted(k for k in free if self._load[k] == low)
            self._turn += 1
            instance = ties[self._turn % len(ties)]
            self._load[instance] += 1
            return instance

    def untried(self, tried: Sequence[str]) -> bool:
        with self._cond:
            return any(k not in tried for k in self._load)

    def release(self, instance: str | None) -> None:
        with self._cond:
            if instance in self._load:
                self._load[instance] = max(0, self._load[instance] - 1)


class _Base:
    def __init__(self, camera: str = "cam0", connect: Sequence[str] | None = None, *,
                 listen: Sequence[str] = (), multicast: bool = False, config: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT, session: zenoh.Session | None = None):
        self.keys = Keys(camera)
        self.timeout = float(timeout)
        self._own_session = session is None
        if session is None:
            cfg = zenoh_config(listen=listen, connect=connect, multicast=multicast, config_file=config)
            if not connect and not file_endpoints(cfg, "connect"):
                cfg = zenoh_config(listen=listen, connect=[DEFAULT_ENDPOINT], multicast=multicast,
                                   config_file=config)
            session = zenoh.open(cfg)
        self.session = session
        self._instances = _Instances()
        self._random = random.Random()
        self._tokens = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, _direct(self._instances.on_token), history=True)
        # closes the session at interpreter exit (or when the client is collected) if close() was never called:
        # an open zenoh session would keep the process from exiting
        self._finalizer = weakref.finalize(self, _release, self.session, self._tokens, self._own_session)

    def close(self) -> None:
        """Stop watching the service's instances; close the zenoh session if this client opened it."""
        self._finalizer()

    def _pause(self, attempt: int, t0: float, timeout: float, retry_after: float | None = None) -> float | None:
        """Seconds to wait before asking again after ``busy``, or None when the query's time would run out first:
        drawn from [retry_after, 2 retry_after] where the service said when to come back (the clients it refused
        at once spread over that window instead of returning together), else a jittered pause growing with each
        attempt (see BACKOFF_S)."""
        first, largest = BACKOFF_S
        if retry_after is not None:
            pause = self._random.uniform(retry_after, 2.0 * retry_after)
        else:
            pause = self._random.uniform(0.0, min(largest, first * 2 ** min(attempt, 16)))
        left = timeout - (time.perf_counter() - t0)
        return pause if pause + first < left else None

    @property
    def instances(self) -> list[str]:
        """Ids of the service instances currently alive."""
        return self._instances.names()

    def _timeout(self, timeout: float | None) -> float:
        return self.timeout if timeout is None else float(timeout)

    def _selector(self, instance: str | None, params: dict[str, str], left: float):
        """The query's selector; ``_wait_ms`` tells the service how long this client will wait (milliseconds), so
        it skips a query still queued after that instead of computing a reply nobody reads."""
        key = self.keys.detect if instance is None else self.keys.detect_on(instance)
        return zenoh.Selector(key, {**params, "_wait_ms": str(max(1, int(left * 1e3)))})

    def _next(self, outcome: DetectError, instance: str | None, tried: list[str], attempt: int, t0: float,
              timeout: float) -> float | None:
        """After a failed attempt: seconds to wait before the next one (0: try another instance now), or None to
        give up and raise ``outcome``. A ``busy`` instance or one that vanished is retried on another live
        instance; when every one was busy the query waits a jittered pause and starts over, within its timeout."""
        if not (isinstance(outcome, ServiceBusy) or (instance is not None and isinstance(outcome, DetectTimeout))):
            return None
        if instance is not None:
            tried.append(instance)
            if time.perf_counter() - t0 < 0.95 * timeout and self._instances.untried(tried):
                return 0.0
        if not isinstance(outcome, ServiceBusy):
            return None
        tried.clear()
        return self._pause(attempt, t0, timeout, outcome.retry_after)


class DetectClient(_Base):
    """Blocking client for one camera's service, ``geomdet/<camera>/...``; safe to share between threads.

    connect: zenoh endpoints of the service (default: the config file's, else tcp/127.0.0.1:7447); listen:
    endpoints to accept connections on (default none: no other host can connect to the client); multicast:
    discover by scouting; config: a zenoh JSON5 config file (TLS, user/password; docs/service.md); timeout: default
    seconds per query, retries included; session: reuse an open zenoh session. Queries are spread over the live
    instances; a ``busy`` or vanished instance is retried on another one, and when all are busy the query waits a
    jittered, growing pause (BACKOFF_S) and asks again while its timeout allows. A client that is not closed is
    closed at interpreter exit.
    Errors from the service raise `DetectError` (`ServiceBusy` when busy, `DetectTimeout` without a reply);
    arrays that cannot be sent raise `geomdet.clients.wire.WireError` (a ValueError) before anything is sent.
    """

    def __enter__(self) -> "DetectClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def detect(self, color: np.ndarray | None, depth: np.ndarray, camera=None, *, timeout: float | None = None,
               frame_id: str = "", stamp: float | None = None, classes: Sequence[str] | None = None,
               min_score: float | None = None, frame: str | None = None,
               color_encoding: str = "raw", depth_encoding: str = "raw"
               ) -> DetectResult:
        """Detect objects in one frame.

        color: HxWx3 uint8 RGB (or None); depth: HxW uint16 (camera depth_scale units) or float32 metres, 0 = invalid;
        camera: camera.json dict or `geomdet.CameraModel` (None: the service's stored calibration);
        classes/min_score: keep only these labels / scores at or above; frame: "base" for positions, boxes and plane
        in the robot's base frame (the camera needs ``camera_to_base``), "camera" or None for the depth camera's;
        *_encoding: "raw", "png" or "jpeg" (colour).
        """
        payload = encode_frame(color, depth, camera, frame_id=frame_id, stamp=stamp, color_encoding=color_encoding,
                               depth_encoding=depth_encoding)
        return self._detect(_params(classes, min_score, None, frame), payload, timeout)

    def detect_payload(self, payload: bytes, *, timeout: float | None = None, classes: Sequence[str] | None = None,
                       min_score: float | None = None, frame: str | None = None) -> DetectResult:
        """Detect on an already encoded frame message (`geomdet.clients.wire.encode_frame`)."""
        return self._detect(_params(classes, min_score, None, frame), payload, timeout)

    def detect_latest(self, *, timeout: float | None = None, classes: Sequence[str] | None = None,
                      min_score: float | None = None, max_age: float | None = None,
                      frame: str | None = None) -> DetectResult:
        """Detect on the latest frame a camera driver published on ``geomdet/<camera>/frames``; ``max_age``
        (seconds) refuses an older frame. The result's ``age_s`` says how old the frame was."""
        return self._detect(_params(classes, min_score, max_age, frame), b"", timeout)

    def publish_frame(self, color: np.ndarray | None, depth: np.ndarray, camera=None, *, frame_id: str = "",
                      stamp: float | None = None, color_encoding: str = "raw", depth_encoding: str = "raw") -> None:
        """Publish a frame on ``geomdet/<camera>/frames`` (what a camera driver does)."""
        self.session.put(self.keys.frames, encode_frame(color, depth, camera, frame_id=frame_id, stamp=stamp,
                                                        color_encoding=color_encoding, depth_encoding=depth_encoding))

    def info(self, *, timeout: float | None = None) -> ServiceInfo:
        """Version, model, classes, parameters, device and counters of one service instance."""
        infos = self.infos(timeout=timeout)
        if not infos:
            raise DetectTimeout("timeout", f"no service answered on {self.keys.info} within {self._timeout(timeout)} s")
        return infos[0]

    def infos(self, *, timeout: float | None = None) -> list[ServiceInfo]:
        """`info` of every reachable instance."""
        replies = self.session.get(self.keys.info, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=self._timeout(timeout))
        return [ServiceInfo.from_dict(json.loads(r.ok.payload.to_bytes())) for r in replies if r.ok is not None]

    def wait_for_service(self, timeout: float = 10.0) -> list[str]:
        """Block until at least one service instance is alive (its liveliness token is seen); returns the ids of
        the live instances. Raises `DetectTimeout` after ``timeout`` seconds."""
        names = self._instances.wait(timeout)
        if not names:
            raise DetectTimeout("timeout", f"no geomdet service for camera {self.keys.camera_id!r} appeared within "
                                           f"{timeout} s (liveliness {self.keys.alive_all})")
        return names

    def _detect(self, params: dict[str, str], payload: bytes, timeout: float | None) -> DetectResult:
        timeout = self._timeout(timeout)
        t0 = time.perf_counter()
        tried: list[str] = []
        for attempt in range(1 << 30):
            instance = self._instances.acquire(tried)
            try:
                outcome = self._ask(instance, params, payload, t0, timeout)
            finally:
                self._instances.release(instance)
            if isinstance(outcome, DetectResult):
                return outcome
            pause = self._next(outcome, instance, tried, attempt, t0, timeout)
            if pause is None:
                raise outcome
            time.sleep(pause)
        raise AssertionError("unreachable")

    def _ask(self, instance: str | None, params: dict[str, str], payload: bytes, t0: float,
             timeout: float) -> DetectResult | DetectError:
        """One query; waits on an Event (so Ctrl-C interrupts it) for the first reply or the query's end."""
        left = max(1e-3, timeout - (time.perf_counter() - t0))
        sel = self._selector(instance, params, left)
        first: list = []
        done = threading.Event()

        def on_reply(reply: zenoh.Reply) -> None:
            if not first:
                first.append((reply, time.perf_counter()))
            done.set()

        self.session.get(sel, _direct(on_reply, done.set), payload=payload, timeout=left)
        done.wait(left + 1.0)
        if not first or _zenoh_timeout(first[0][0]):
            return _no_reply(str(sel), time.perf_counter() - t0, timeout)
        try:
            return _result(*first[0], t0, instance)
        except DetectError as e:
            return e


class AsyncDetectClient(_Base):
    """asyncio client: the same methods as `DetectClient`, as coroutines; many queries may be in flight at once.
    Replies are delivered by zenoh callbacks, so no thread is blocked per query."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._sender = ThreadPoolExecutor(SEND_THREADS, thread_name_prefix="geomdet-send")
        self._stop_sender = weakref.finalize(self, self._sender.shutdown, wait=False)  # before the session's

    def close(self) -> None:
        """Stop the send threads, then as `DetectClient.close`."""
        self._stop_sender()
        super().close()

    async def __aenter__(self) -> "AsyncDetectClient":
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    async def detect(self, color: np.ndarray | None, depth: np.ndarray, camera=None, *,
                     timeout: float | None = None, frame_id: str = "", stamp: float | None = None,
                     classes: Sequence[str] | None = None, min_score: float | None = None, frame: str | None = None,
                     color_encoding: str = "raw", depth_encoding: str = "raw") -> DetectResult:
        """See `DetectClient.detect`."""
        payload = encode_frame(color, depth, camera, frame_id=frame_id, stamp=stamp, color_encoding=color_encoding,
                               depth_encoding=depth_encoding)
        return await self._detect(_params(classes, min_score, None, frame), payload, timeout)

    async def detect_payload(self, payload: bytes, *, timeout: float | None = None,
                             classes: Sequence[str] | None = None, min_score: float | None = None,
                             frame: str | None = None) -> DetectResult:
        """See `DetectClient.detect_payload`."""
        return await self._detect(_params(classes, min_score, None, frame), payload, timeout)

    async def detect_latest(self, *, timeout: float | None = None, classes: Sequence[str] | None = None,
                            min_score: float | None = None, max_age: float | None = None,
                            frame: str | None = None) -> DetectResult:
        """See `DetectClient.detect_latest`."""
        return await self._detect(_params(classes, min_score, max_age, frame), b"", timeout)

    async def info(self, *, timeout: float | None = None) -> ServiceInfo:
        """See `DetectClient.info`."""
        infos = await self.infos(timeout=timeout)
        if not infos:
            raise DetectTimeout("timeout", f"no service answered on {self.keys.info}")
        return infos[0]

    async def infos(self, *, timeout: float | None = None) -> list[ServiceInfo]:
        """See `DetectClient.infos`."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        replies: list[zenoh.Reply] = []
        self.session.get(self.keys.info, _direct(replies.append, lambda: _resolve_threadsafe(loop, done, None)),
                         target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                         timeout=self._timeout(timeout))
        await done
        return [ServiceInfo.from_dict(json.loads(r.ok.payload.to_bytes())) for r in replies if r.ok is not None]

    async def wait_for_service(self, timeout: float = 10.0) -> list[str]:
        """See `DetectClient.wait_for_service`."""
        deadline = time.monotonic() + timeout
        while not (names := self._instances.names()):
            if time.monotonic() >= deadline:
                raise DetectTimeout("timeout", f"no geomdet service for camera {self.keys.camera_id!r} appeared "
                                               f"within {timeout} s (liveliness {self.keys.alive_all})")
            await asyncio.sleep(0.02)
        return names

    async def _detect(self, params: dict[str, str], payload: bytes, timeout: float | None) -> DetectResult:
        timeout = self._timeout(timeout)
        t0 = time.perf_counter()
        tried: list[str] = []
        for attempt in range(1 << 30):
            instance = self._instances.acquire(tried)
            try:
                outcome = await self._ask(instance, params, payload, t0, timeout)
            finally:
                self._instances.release(instance)
            if isinstance(outcome, DetectResult):
                return outcome
            pause = self._next(outcome, instance, tried, attempt, t0, timeout)
            if pause is None:
                raise outcome
            await asyncio.sleep(pause)
        raise AssertionError("unreachable")

    async def _ask(self, instance: str | None, params: dict[str, str], payload: bytes, t0: float,
                   timeout: float) -> DetectResult | DetectError:
        left = max(1e-3, timeout - (time.perf_counter() - t0))
        sel = self._selector(instance, params, left)
        reply = await self._first_reply(sel, payload, left)
        if reply is None or _zenoh_timeout(reply[0]):
            return _no_reply(str(sel), time.perf_counter() - t0, timeout)
        try:
            return _result(*reply, t0, instance)
        except DetectError as e:
            return e

    async def _first_reply(self, sel, payload: bytes, timeout: float):
        """(first reply, its arrival time) or None when the query ended without one."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()

        def on_reply(reply: zenoh.Reply) -> None:
            _resolve_threadsafe(loop, done, (reply, time.perf_counter()))

        def on_end() -> None:
            _resolve_threadsafe(loop, done, None)

        get = functools.partial(self.session.get, sel, _direct(on_reply, on_end), payload=payload, timeout=timeout)
        try:
            sent = loop.run_in_executor(self._sender, get) if len(payload) >= SEND_OFF_LOOP_BYTES else None
        except RuntimeError:  # the client is closed: get() raises zenoh's own error for its closed session
            sent = None
        if sent is None:
            get()
        else:
            await sent
        return await done


def _direct(callback, drop=None) -> zenoh.handlers.Callback:
    """A zenoh callback run on zenoh's own thread. The default (``indirect``) runs each in a Python thread of its
    own, which the interpreter joins at exit before any atexit hook could close the session: the process would
    never exit. Every callback given here is a few list/lock/Event operations."""
    return zenoh.handlers.Callback(callback, drop, indirect=False)


def _resolve_threadsafe(loop: asyncio.AbstractEventLoop, fut: asyncio.Future, value) -> None:
    def resolve():
        if not fut.done():
            fut.set_result(value)

    try:
        loop.call_soon_threadsafe(resolve)
    except RuntimeError:  # the loop was closed while the query was in flight
        pass


def _params(classes, min_score, max_age, frame) -> dict[str, str]:
    params = {}
    if frame is not None:
        if frame not in ("camera", "base"):
            raise ValueError(f"frame must be 'camera' or 'base', got {frame!r}")
        params["frame"] = frame
    if classes is not None:
        classes = [classes] if isinstance(classes, str) else list(classes)
        if any("," in c or ";" in c for c in classes):
            raise ValueError(f"class names may not contain ',' or ';': {classes}")
        params["classes"] = ",".join(classes)
    if min_score is not None:
        params["min_score"] = repr(float(min_score))
    if max_age is not None:
        params["max_age"] = repr(float(max_age))
    return params


def _result(reply: zenoh.Reply, t_reply: float, t_sent: float, instance: str | None = None) -> DetectResult:
    """The reply as a result or a DetectError. A query addressed to one instance accepts only that instance's
    reply: another peer answering for it (a spoofed result) is refused as ``foreign_reply``."""
    replier = str(reply.replier_id.zid) if reply.replier_id is not None else None
    if instance is not None and replier != instance:
        raise DetectError("foreign_reply", f"a reply for instance {instance} came from {replier}; refused")
    if reply.ok is None:
        err = reply.err.payload.to_bytes()
        raise error_for(*decode_error(err), retry_after=decode_retry_after(err))
    try:
        body = json.loads(reply.ok.payload.to_bytes())
        if instance is not None and body.get("instance") != instance:
            raise ValueError(f"it names instance {str(body.get('instance'))[:40]!r}, not {instance}")
        return DetectResult.from_dict(body, latency_ms=(t_reply - t_sent) * 1e3)
    except (ValueError, KeyError, TypeError) as e:
        raise DetectError("bad_reply", f"the reply is not a detect result: {str(e)[:200]}") from None


def _release(session: zenoh.Session, tokens, own_session: bool) -> None:
    """Undeclare the liveliness subscriber and close an owned session (the client's finalizer)."""
    if session.is_closed():
        return
    try:
        tokens.undeclare()
    except zenoh.ZError:
        pass
    if own_session:
        session.close()


def _zenoh_timeout(reply: zenoh.Reply) -> bool:
    """zenoh itself answers ``Timeout`` (as plain bytes, not a geomdet JSON error) when a query's time is up."""
    return reply.ok is None and reply.err.encoding != zenoh.Encoding.APPLICATION_JSON and \
        reply.err.payload.to_bytes() == b"Timeout"


def _no_reply(key: str, elapsed: float, timeout: float) -> DetectTimeout:
    if elapsed < timeout * 0.95:
        why = f"the query ended after {elapsed:.2f} s without a reply: no service is reachable, or it went away"
    else:
        why = f"no reply within the {timeout:g} s timeout"
    return DetectTimeout("timeout", f"{key}: {why}")


__all__ = ["AsyncDetectClient", "DetectClient", "DetectError", "DEFAULT_TIMEOUT"]
