"""`geomdet loadtest`: drive a running service with real frames and measure rate, latency and losses.

N asyncio tasks share one zenoh session (or, with ``--processes P``, P spawned processes with a session each run
every P-th task and their samples make one report); ``--rate`` is the total open-loop rate (each task sends on its own
schedule and does not wait for replies), ``--rate max`` makes every task send its next query as soon as the
previous one is answered. A query without any reply before ``--timeout`` is *lost*; an error reply (e.g. ``busy``)
is an *error*. Service CPU comes from the instances' ``info`` (process CPU seconds) before and after the run.
"""
from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import astuple, dataclass
from pathlib import Path

import numpy as np

import geomdet

from .client import AsyncDetectClient
from .results import DetectError, DetectTimeout
from .session import DEFAULT_ENDPOINT
from .wire import encode_frame

BUNDLED_FRAMES = Path(geomdet.__file__).resolve().parent / "data" / "mosd"


@dataclass(frozen=True)
class LoadConfig:
    """clients: concurrent tasks; rate: total queries per second (None = as fast as replies come);
    duration/warmup/timeout: seconds; encoding: "raw" or "compressed" (JPEG colour + PNG depth)."""

    clients: int = 4
    rate: float | None = 30.0
    duration: float = 60.0
    warmup: float = 2.0
    timeout: float = 1.0
    encoding: str = "raw"


@dataclass
class Sample:
    """One query: send time (seconds since the measured start), latency (ms, None when lost), outcome
    ("ok", an error code, or "lost"), answering instance."""

    t: float
    latency_ms: float | None
    outcome: str
    instance: str = ""
    timing_ms: dict | None = None


def load_payloads(folder: str | Path, camera: str | Path | None, encoding: str) -> tuple[list[bytes], tuple[int, int]]:
    """Encode every frame of a folder once: (messages, (width, height))."""
    from .replay import load_frames

    cam, frames = load_frames(folder, camera)
    enc = dict(color_encoding="jpeg", depth_encoding="png") if encoding == "compressed" else {}
    payloads = [encode_frame(c, d, cam, frame_id=name, **enc) for name, c, d in frames]
    return payloads, (frames[0][2].shape[1], frames[0][2].shape[0])


async def _one(client: AsyncDetectClient, payload: bytes, t0: float, timeout: float, out: list[Sample]) -> None:
    t = time.perf_counter()
    try:
        r = await client.detect_payload(payload, timeout=timeout)
        out.append(Sample(t - t0, r.latency_ms, "ok", r.instance, r.timing_ms))
    except DetectTimeout:
        out.append(Sample(t - t0, None, "lost"))
    except DetectError as e:
        out.append(Sample(t - t0, (time.perf_counter() - t) * 1e3, e.code))


async def _task(client, payloads, k: int, cfg: LoadConfig, t0: float, t_end: float, out: list, pending: set):
    """Client k of cfg.clients (numbered over all processes): open loop, query j of the whole schedule
    (j = k, k + clients, ...) at t0 + j / rate, or closed loop for rate None."""
    i = k
    if cfg.rate is None:
        while time.perf_counter() < t_end:
            await _one(client, payloads[i % len(payloads)], t0, cfg.timeout, out)
            i += cfg.clients
        return
    sends = round((t_end - t0) * cfg.rate)  # query j of all goes at t0 + j / rate: exactly rate x seconds of them
    for j in range(k, sends, cfg.clients):
        await asyncio.sleep(max(0.0, t0 + j / cfg.rate - time.perf_counter()))
        job = asyncio.create_task(_one(client, payloads[j % len(payloads)], t0, cfg.timeout, out))
        pending.add(job)
        job.add_done_callback(pending.discard)


async def _phase(client, payloads, cfg: LoadConfig, seconds: float, progress=None, tasks: Sequence[int] | None = None,
                 t0: float | None = None) -> tuple[list[Sample], float]:
    """Run ``seconds`` of load from perf_counter time ``t0`` (default now) with the clients ``tasks`` (default all
    of cfg.clients: this process is the whole load generator)."""
    out: list[Sample] = []
    pending: set = set()
    t0 = time.perf_counter() if t0 is None else t0
    await asyncio.sleep(max(0.0, t0 - time.perf_counter()))
    t_end = t0 + seconds
    ks = range(cfg.clients) if tasks is None else tasks
    jobs = [asyncio.create_task(_task(client, payloads, k, cfg, t0, t_end, out, pending)) for k in ks]
    while not all(t.done() for t in jobs):
        await asyncio.sleep(0.25)
        if progress is not None:
            progress(out, time.perf_counter() - t0)
    await asyncio.gather(*jobs)
    while pending:
        await asyncio.gather(*list(pending))
    return out, t0


async def measure(client: AsyncDetectClient, payloads: list[bytes], cfg: LoadConfig,
                  progress=None) -> tuple[dict, list[Sample]]:
    """Warm up, then run cfg.duration seconds of load; returns (report (see `summarize`), samples)."""
    if cfg.warmup > 0:
        await _phase(client, payloads, cfg, cfg.warmup)
    before = {i.instance: i.raw for i in await client.infos()}
    wall0, cpu0 = time.time(), os.times()
    samples, _ = await _phase(client, payloads, cfg, cfg.duration, progress)
    wall1, cpu1 = time.time(), os.times()
    after = {i.instance: i.raw for i in await client.infos()}
    report = summarize(samples, cfg)
    _add_cpu(report, before, after, _cpu_s(cpu0, cpu1), wall1 - wall0)
    report["processes"] = 1
    return report, samples


def _cpu_s(t0: os.times_result, t1: os.times_result) -> float:
    """This process's CPU seconds (user + system) between two ``os.times()``."""
    return (t1.user + t1.system) - (t0.user + t0.system)


READY_TIMEOUT_S = 90.0
"""Seconds a load-generator process may take to start (spawn, imports, encoding the frames, finding the service)."""


def _share(clients: int, processes: int) -> list[list[int]]:
    """The client numbers each of ``processes`` runs: round robin, so that their open-loop sends interleave."""
    return [list(range(p, clients, processes)) for p in range(processes)]


def _generator_process(conn, opts: dict, cfg: LoadConfig, tasks: list[int]) -> None:
    """One process of ``--processes``: its own session and the clients ``tasks``; talks to the parent over
    ``conn`` ("ready" after its warm-up, then "progress" counts and "done" with its samples, or "error")."""
    try:
        asyncio.run(_generator(conn, opts, cfg, tasks))
    except BaseException as e:  # Ctrl-C and a missing service too: the parent is told, and this process ends
        try:
            conn.send(("error", e.message if isinstance(e, DetectError) else f"{type(e).__name__}: {e}"))
        except OSError:
            pass


async def _generator(conn, opts: dict, cfg: LoadConfig, tasks: list[int]) -> None:
    payloads, _ = load_payloads(opts["frames"], opts["camera"], cfg.encoding)
    gc.collect()
    gc.freeze()
    async with AsyncDetectClient(opts["camera_id"], connect=opts["connect"], config=opts["config"],
                                 timeout=cfg.timeout) as client:
        await client.wait_for_service(timeout=15.0)
        if cfg.warmup > 0:
            await _phase(client, payloads, cfg, cfg.warmup, tasks=tasks)
        conn.send(("ready", None))
        if not await asyncio.to_thread(conn.poll, READY_TIMEOUT_S + cfg.warmup):
            raise TimeoutError("the parent process never said when to start")
        kind, start_wall = conn.recv()
        if kind != "go":
            return
        last = [0.0]

        def progress(samples: list[Sample], elapsed: float) -> None:
            if elapsed - last[0] >= 1.0:
                last[0] = elapsed
                conn.send(("progress", _counts(samples)))

        cpu0 = os.times()
        t0 = time.perf_counter() + (start_wall - time.time())
        samples, _ = await _phase(client, payloads, cfg, cfg.duration, progress, tasks=tasks, t0=t0)
        cpu1 = os.times()
        conn.send(("done", ([astuple(s) for s in samples],
                            _cpu_s(cpu0, cpu1), len(client.instances))))


def _counts(samples: list[Sample]) -> tuple[int, int, int]:
    """(sent, answered, lost)."""
    return len(samples), sum(s.outcome == "ok" for s in samples), sum(s.outcome == "lost" for s in samples)


async def _receive(conn, proc, deadline: float, want: str, on_progress=None):
    """The next message ``want`` from one load-generator process (progress messages go to ``on_progress``);
    RuntimeError on its error, its death or the deadline (time.monotonic())."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise RuntimeError(f"a load-generator process sent no {want!r} in time")
        if not await asyncio.to_thread(conn.poll, min(0.25, left)):
            if not proc.is_alive() and not conn.poll():
                raise RuntimeError(f"a load-generator process exited (status {proc.exitcode}) before {want!r}")
            continue
        kind, body = conn.recv()
        if kind == "error":
            raise RuntimeError(f"a load-generator process failed: {body}")
        if kind == want:
            return body
        if kind == "progress" and on_progress is not None:
            on_progress(body)


async def measure_processes(client: AsyncDetectClient, opts: dict, cfg: LoadConfig, processes: int,
                            progress=None) -> tuple[dict, list[Sample], int]:
    """`measure` with the load split over ``processes`` spawned processes, each with its own zenoh session (from
    ``opts``: camera_id, connect, config, frames, camera) and its share of the clients and so of the rate; they
    warm up, start the measured run at one wall-clock time, and their samples make one report (see `summarize`;
    the load generator's CPU is theirs and this process's). ``client`` (this process's session) only reads the
    instances' ``info`` before and after. ``progress((sent, answered, lost), elapsed)``. Returns (report,
    samples, instances seen)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # zenoh's threads do not survive a fork
    links = []
    try:
        for tasks in _share(cfg.clients, processes):
            ours, theirs = ctx.Pipe()
            proc = ctx.Process(target=_generator_process, args=(theirs, opts, cfg, tasks), daemon=True,
                               name="geomdet-loadtest")
            proc.start()
            theirs.close()
            links.append((ours, proc))
        deadline = time.monotonic() + READY_TIMEOUT_S + 2 * cfg.warmup + cfg.timeout
        for conn, proc in links:
            await _receive(conn, proc, deadline, "ready")
        before = {i.instance: i.raw for i in await client.infos()}
        wall0, cpu0 = time.time(), os.times()
        start = wall0 + 0.2
        for conn, _ in links:
            conn.send(("go", start))
        counts = [(0, 0, 0)] * len(links)
        done = []
        deadline = time.monotonic() + 0.2 + cfg.duration + cfg.timeout + 30.0
        for n, (conn, proc) in enumerate(links):
            def on_progress(c, n=n):
                counts[n] = c
                if progress is not None:
                    progress(tuple(map(sum, zip(*counts))), time.time() - start)
            done.append(await _receive(conn, proc, deadline, "done", on_progress))
        wall1, cpu1 = time.time(), os.times()
        after = {i.instance: i.raw for i in await client.infos()}
    finally:
        for conn, _ in links:
            conn.close()  # a process still waiting for "go" reads the end of its pipe and exits
        for _, proc in links:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5.0)
    samples = [Sample(*t) for rows, _, _ in done for t in rows]
    generator_cpu_s = sum(c for _, c, _ in done) + _cpu_s(cpu0, cpu1)
    report = summarize(samples, cfg)
    _add_cpu(report, before, after, generator_cpu_s, wall1 - wall0)
    report["processes"] = processes
    return report, samples, max(n for _, _, n in done)


def _add_cpu(report: dict, before: dict, after: dict, generator_cpu_s: float, wall_s: float) -> None:
    """The CPU entries of a report from the instances' ``info`` before and after the run and the load generator's
    own CPU seconds over it."""
    report["service_cpu_pct"] = {k: round(100 * (after[k]["cpu_s"] - before[k]["cpu_s"])
                                          / max(1e-9, after[k]["uptime_s"] - before[k]["uptime_s"]), 1)
                                 for k in after if k in before}
    report["service_cpu_pct_total"] = round(sum(report["service_cpu_pct"].values()), 1)
    report["client_cpu_pct"] = round(100 * generator_cpu_s / max(1e-9, wall_s), 1)
    report["cpu_count"] = os.cpu_count()
    report["cpu_ms_per_reply"] = cpu_per_reply(before, after, generator_cpu_s, report["replies"])


def cpu_per_reply(before: dict, after: dict, client_cpu_s: float, replies: int) -> dict:
    """CPU milliseconds per answered query over the measured run, summed over the instances: ``service`` (the
    service processes: zenoh, callbacks, reply threads), ``workers`` (their worker processes), ``load_generator``
    (this process) and ``total``. Far less sensitive than latency to other programs sharing the cores; error
    replies and lost queries cost CPU too, so a run with them shows more per reply."""
    service = workers = 0.0
    for k in after:
        if k in before:
            service += after[k].get("service_cpu_s", after[k]["cpu_s"]) - before[k].get("service_cpu_s",
                                                                                       before[k]["cpu_s"])
            workers += sum(a - b if a >= b else a  # less than before: a worker restarted, counted from then
                           for a, b in zip(after[k].get("worker_cpu_s", []), before[k].get("worker_cpu_s", [])))
    n = max(1, replies)
    out = {"service": service, "workers": workers, "load_generator": client_cpu_s}
    out["total"] = sum(out.values())
    return {k: round(v * 1e3 / n, 2) for k, v in out.items()}


def summarize(samples: list[Sample], cfg: LoadConfig) -> dict:
    """The report: achieved_hz (answered queries per second, first send to last reply), sent, replies, errors
    (error replies, by code), lost (no reply before the timeout), latency_ms of answered queries."""
    ok = [s for s in samples if s.outcome == "ok"]
    lat = np.asarray([s.latency_ms for s in ok], dtype=np.float64)
    span = max((s.t + s.latency_ms / 1e3 for s in ok), default=0.0) - min((s.t for s in samples), default=0.0)
    errors: dict[str, int] = {}
    instances: dict[str, int] = {}
    for s in samples:
        if s.outcome not in ("ok", "lost"):
            errors[s.outcome] = errors.get(s.outcome, 0) + 1
        if s.outcome == "ok":
            instances[s.instance] = instances.get(s.instance, 0) + 1
    pct = (lambda q: round(float(np.percentile(lat, q)), 2)) if lat.size else (lambda q: None)
    return {"achieved_hz": round(len(ok) / span, 2) if span > 0 else 0.0,
            "target_hz": cfg.rate, "duration_s": cfg.duration, "clients": cfg.clients, "timeout_s": cfg.timeout,
            "encoding": cfg.encoding, "sent": len(samples), "replies": len(ok), "errors": sum(errors.values()),
            "errors_by_code": errors, "lost": sum(s.outcome == "lost" for s in samples),
            "latency_ms": {"p50": pct(50), "p90": pct(90), "p99": pct(99),
                           "max": round(float(lat.max()), 2) if lat.size else None,
                           "mean": round(float(lat.mean()), 2) if lat.size else None},
            "replies_by_instance": instances, "breakdown_ms": breakdown(ok)}


def breakdown(ok: list[Sample]) -> dict:
    """Where an answered query's time went, p50 and p99 (ms) of each part: ``queue`` (waiting for a worker),
    ``decode`` (the frame message), ``detect`` (the pipeline, classification included), ``service`` (arrival to
    reply built), ``transport`` (the client's latency minus ``service``: sending, zenoh, both processes' callback
    threads and this event loop)."""
    parts: dict[str, list[float]] = {k: [] for k in ("queue", "decode", "detect", "service", "transport")}
    for s in ok:
        t = s.timing_ms or {}
        if "service" not in t:
            continue
        for k, v in (("queue", t.get("queue")), ("decode", t.get("decode")), ("detect", t.get("total")),
                     ("service", t["service"]), ("transport", s.latency_ms - t["service"])):
            if v is not None:
                parts[k].append(float(v))
    return {k: {"p50": round(float(np.percentile(v, 50)), 2), "p99": round(float(np.percentile(v, 99)), 2)}
            for k, v in parts.items() if v}


def plot(samples: list[Sample], report: dict, path: str | Path) -> None:
    """Latency over time, one colour per instance, errors and lost queries marked; written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
    names = sorted({s.instance for s in samples if s.outcome == "ok"})
    for name in names:
        pts = [(s.t, s.latency_ms) for s in samples if s.outcome == "ok" and s.instance == name]
        ax.scatter(*zip(*pts), s=4, alpha=0.6, label=f"instance {name[:8]}" if len(names) > 1 else "reply")
    top = max([s.latency_ms for s in samples if s.latency_ms is not None] or [1.0])
    bad = [s for s in samples if s.outcome != "ok"]
    if bad:
        ax.scatter([s.t for s in bad], [top * 1.05] * len(bad), marker="x", color="red", s=12,
                   label=f"error/lost ({len(bad)})")
    for key, style in (("p50", ":"), ("p99", "--")):
        if report["latency_ms"][key] is not None:
            ax.axhline(report["latency_ms"][key], linestyle=style, color="gray", linewidth=1,
                       label=f"{key} {report['latency_ms'][key]:.1f} ms")
    rate = "max" if report["target_hz"] is None else f"{report['target_hz']:g} Hz"
    ax.set(xlabel="time since start (s)", ylabel="latency (ms)",
           title=f"geomdet loadtest: {rate} target, {report['achieved_hz']:.1f} Hz achieved, "
                 f"{report['clients']} clients, {report['errors']} errors, {report['lost']} lost")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _progress_bar(duration: float, enabled: bool):
    """A tqdm bar over the measured seconds; returns (update(samples, elapsed), update_counts((sent, answered,
    lost), elapsed), close())."""
    from tqdm import tqdm

    bar = tqdm(total=round(duration), unit="s", desc="loadtest", disable=not enabled, file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s {postfix}")

    def update_counts(counts: tuple[int, int, int], elapsed: float, p50: str = "") -> None:
        sent, ok, lost = counts
        bar.n = min(bar.total, max(0.0, elapsed))
        bar.set_postfix_str(f"sent {sent} ok {ok} err {sent - ok - lost} lost {lost}{p50}", refresh=True)

    def update(samples: list[Sample], elapsed: float) -> None:
        ok = [s.latency_ms for s in samples if s.outcome == "ok"]
        update_counts(_counts(samples), elapsed, f" p50 {np.median(ok) if ok else 0:.1f} ms")

    return update, update_counts, bar.close


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LoadConfig()
    parser.add_argument("--connect", nargs="*", default=None, metavar="ENDPOINT",
                        help=f"zenoh endpoints of the service instance(s) (default: the --config file's, else "
                             f"{DEFAULT_ENDPOINT})")
    parser.add_argument("--config", metavar="FILE", help="zenoh JSON5 config file")
    parser.add_argument("--camera-id", default="cam0", help="which service: geomdet/<id>/detect (default cam0)")
    parser.add_argument("--clients", type=int, default=d.clients, help="concurrent client tasks (default %(default)s)")
    parser.add_argument("--processes", type=int, default=1,
                        help="split the clients and the rate over this many processes, each with its own zenoh "
                             "session, for more load than one process's event loop can send (default %(default)s)")
    parser.add_argument("--rate", default=str(d.rate), help="total queries per second over all clients, or 'max' "
                                                            "(default %(default)s)")
    parser.add_argument("--duration", type=float, default=d.duration, help="measured seconds (default %(default)s)")
    parser.add_argument("--warmup", type=float, default=d.warmup, help="unmeasured seconds first (default %(default)s)")
    parser.add_argument("--timeout", type=float, default=d.timeout, help="seconds before a query counts as lost "
                                                                         "(default %(default)s)")
    parser.add_argument("--frames", default=str(BUNDLED_FRAMES), metavar="DIR",
                        help="folder of NAME-color.png / NAME-depth.png + camera.json (default: bundled mOSD frames)")
    parser.add_argument("--camera", metavar="JSON", help="camera.json (default DIR/camera.json)")
    parser.add_argument("--encoding", choices=("raw", "compressed"), default=d.encoding,
                        help="raw arrays, or JPEG colour + PNG depth (default %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--plot", metavar="PNG", help="write latency over time to this PNG")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        rate = None if args.rate == "max" else float(args.rate)
        if rate is not None and not rate > 0:
            raise ValueError("--rate must be positive or 'max'")
        if args.clients < 1 or not args.duration > 0 or not args.timeout > 0:
            raise ValueError("--clients must be >= 1, --duration and --timeout positive")
        if not 1 <= args.processes <= args.clients:
            raise ValueError(f"--processes must be between 1 and --clients ({args.clients}), not {args.processes}")
        cfg = LoadConfig(args.clients, rate, args.duration, max(0.0, args.warmup), args.timeout, args.encoding)
        payloads, size = load_payloads(args.frames, args.camera, args.encoding)
        gc.collect()
        gc.freeze()  # a full collection of the imports mid-run would show up as the service's latency
    except (ValueError, OSError) as e:
        print(f"geomdet loadtest: error: {e}", file=sys.stderr)
        return 2
    return asyncio.run(_main(args, cfg, payloads, size))


async def _main(args, cfg: LoadConfig, payloads: list[bytes], size: tuple[int, int]) -> int:
    async with AsyncDetectClient(args.camera_id, connect=args.connect, config=args.config,
                                 timeout=cfg.timeout) as client:
        try:
            await client.wait_for_service(timeout=15.0)
        except DetectTimeout as e:
            print(f"geomdet loadtest: error: {e.message}", file=sys.stderr)
            return 1
        update, update_counts, close = _progress_bar(cfg.duration, not args.no_progress)
        try:
            if args.processes > 1:
                opts = dict(camera_id=args.camera_id, connect=args.connect, config=args.config, frames=args.frames,
                            camera=args.camera)
                report, samples, seen = await measure_processes(client, opts, cfg, args.processes, update_counts)
            else:
                report, samples = await measure(client, payloads, cfg, update)
                seen = len(client.instances)
        except RuntimeError as e:
            print(f"geomdet loadtest: error: {e}", file=sys.stderr)
            return 1
        finally:
            close()
        report["instances_seen"] = seen
    report["frame_size"] = list(size)
    report["payload_bytes"] = int(np.mean([len(p) for p in payloads]))
    if args.plot:
        plot(samples, report, args.plot)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
    return 0


def format_report(r: dict) -> str:
    lat = r["latency_ms"]
    rate = "max" if r["target_hz"] is None else f"{r['target_hz']:g} Hz"
    rows = [("target rate", rate), ("achieved", f"{r['achieved_hz']:.1f} Hz"),
            ("clients / processes", f"{r['clients']} / {r.get('processes', 1)}"),
            ("sent / replies", f"{r['sent']} / {r['replies']}"),
            ("errors", f"{r['errors']} {r['errors_by_code'] or ''}".strip()), ("lost", str(r["lost"])),
            ("latency p50 / p90 / p99 / max", " / ".join("-" if lat[k] is None else f"{lat[k]:.1f}"
                                                         for k in ("p50", "p90", "p99", "max")) + " ms"),
            ("service CPU", f"{r['service_cpu_pct_total']:.0f} % of one core ({r['cpu_count']} cores)"),
            ("load generator CPU", f"{r['client_cpu_pct']:.0f} %"),
            ("CPU per reply", ", ".join(f"{k} {v:.1f}" for k, v in r.get("cpu_ms_per_reply", {}).items()) + " ms"),
            ("where the time went p50 / p99", ", ".join(f"{k} {v['p50']:.1f} / {v['p99']:.1f}"
                                                       for k, v in r.get("breakdown_ms", {}).items()) + " ms"),
            ("replies by instance", ", ".join(f"{k[:8]}: {v}" for k, v in r["replies_by_instance"].items())),
            ("frames", f"{r['frame_size'][0]}x{r['frame_size'][1]}, {r['encoding']}, {r['payload_bytes']} B")]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
