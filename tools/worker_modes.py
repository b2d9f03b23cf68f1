"""Benchmark: why `geomdet serve` computes detects in worker processes rather than threads.

    .venv/bin/python tools/worker_modes.py [--frames DIR] [--model default] [--count 40]

Prints, on the bundled 640x480 mOSD frames:
1. the median detect time alone, and beside a thread that only runs Python (the interpreter lock's convoy: a
   detect releases and re-takes the lock at every Warp launch, onnxruntime and OpenCV call, and waits up to the
   switch interval each time), with their ratio;
2. detects per second of two workers as threads of this process (`InlineWorker`) and as two worker processes
   (`ProcessWorker`), each fed the same encoded frames from two threads as the service does, with their ratio;
3. the frame handoff to a worker process: the time `ProcessWorker.answer` adds to the worker's own decode and
   detect (milliseconds, median / p90 / p99), with the message written into the worker's shared memory and, for
   comparison, pickled through the pipe; queries alternate between the two, so both see the same load.
4. two worker processes at 30 queries a second taking turns (what a FIFO queue of idle workers does) against
   the same one taking every query (a warm process, as handing each query to the worker idle last would give):
   detect and answer times, blocks of 21 queries alternating between the two orders.
The comparisons run in the same process one after the other, so run it more than once on a shared machine
(``--parts handoff`` or ``--parts turns`` runs one alone).
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geomdet.clients.replay import load_frames
from geomdet.clients.wire import WireLimits, decode_frame, encode_frame
from geomdet.service.handling import parse_params, to_frame
from geomdet.service.server import build_pipelines
from geomdet.service.workers import InlineWorker, Job, PipelineSpec, ProcessWorker

MOSD = Path(__file__).resolve().parents[1] / "geomdet" / "data" / "mosd"


def convoy(pipeline, frames, count: int) -> tuple[float, float]:
    """(median ms of a detect alone, beside a Python-only thread)."""
    def timed():
        out = []
        for i in tqdm(range(count), desc="detects", leave=False, file=sys.stderr):
            t = time.perf_counter()
            pipeline.detect(frames[i % len(frames)])
            out.append((time.perf_counter() - t) * 1e3)
        return float(np.median(out))

    alone = timed()
    stop = threading.Event()

    def spin():
        n = 0
        while not stop.is_set():
            n += 1

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    try:
        beside = timed()
    finally:
        stop.set()
        spinner.join()
    return alone, beside


def rate(workers, payloads, count: int) -> float:
    """Detects per second of the workers, one feeding thread each (as the service's worker threads)."""
    params = parse_params([])
    bar = tqdm(total=count * len(workers), desc="queries", leave=False, file=sys.stderr)

    def feed(worker, k):
        for i in range(count):
            worker.answer(Job(params, payloads[(i + k) % len(payloads)], None))
            bar.update()

    feeders = [threading.Thread(target=feed, args=(w, k)) for k, w in enumerate(workers)]
    t = time.perf_counter()
    for f in feeders:
        f.start()
    for f in feeders:
        f.join()
    bar.close()
    return count * len(workers) / (time.perf_counter() - t)


def handoff(shared, piped, payloads, count: int) -> dict[str, np.ndarray]:
    """Milliseconds each answer took beyond the worker's decode and detect, by handoff, queries alternating."""
    params = parse_params([])
    extra = {"shared memory": [], "pipe": []}
    for i in tqdm(range(count), desc="handoffs", leave=False, file=sys.stderr):
        for name, worker in (("shared memory", shared), ("pipe", piped))[::1 if i % 2 else -1]:
            t = time.perf_counter()
            body, decode_ms = worker.answer(Job(params, payloads[i % len(payloads)], None))
            extra[name].append((time.perf_counter() - t) * 1e3 - decode_ms - body["timing_ms"]["total"])
    return {k: np.asarray(v) for k, v in extra.items()}


def turns(workers, payloads, blocks: int, hz: float = 30.0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(detect ms, answer ms) per order: workers taking turns, or the same (warm) one whenever it is free."""
    params = parse_params([])
    out = {"taking turns": ([], []), "idle last": ([], [])}
    i = 0
    for block in tqdm(range(blocks), desc="blocks", leave=False, file=sys.stderr):
        name = ("taking turns", "idle last")[block % 2]
        for j in range(21):
            worker = workers[j % 2] if name == "taking turns" else workers[0]
            t = time.perf_counter()
            body, _ = worker.answer(Job(params, payloads[i % len(payloads)], None))
            i += 1
            out[name][0].append(body["timing_ms"]["total"])
            out[name][1].append((time.perf_counter() - t) * 1e3)
            time.sleep(max(0.0, 1 / hz - (time.perf_counter() - t)))
    return {k: (np.asarray(a), np.asarray(b)) for k, (a, b) in out.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", default=str(MOSD), help="folder of NAME-color.png / NAME-depth.png + camera.json")
    ap.add_argument("--model", default="default", help="model directory or shipped name; 'none' for no classifier")
    ap.add_argument("--count", type=int, default=40, help="detects per measurement and worker (default 40)")
    ap.add_argument("--parts", choices=("all", "handoff", "turns"), default="all", help="what to measure (default all)")
    args = ap.parse_args()
    model = None if args.model == "none" else args.model
    cam, recorded = load_frames(args.frames)
    payloads = [encode_frame(c, d, cam, frame_id=n) for n, c, d in recorded]
    limits = WireLimits()
    spec = PipelineSpec("cpu", model, None, 1)
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.1f}; model {model or 'none'}; {len(payloads)} frames")
    if args.parts == "turns":
        pair = [ProcessWorker(spec, None, limits).start() for _ in range(2)]
        try:
            for w in pair:
                w.answer(Job(parse_params([]), payloads[0], None))
            timed = turns(pair, payloads, max(2, args.count // 5 * 2))
        finally:
            for w in pair:
                w.close()
        for name, (detect, answer) in timed.items():
            print(f"30 Hz, {name:<13} detect {' / '.join(f'{v:.1f}' for v in np.percentile(detect, [50, 90, 99]))} ms, "
                  f"answer {' / '.join(f'{v:.1f}' for v in np.percentile(answer, [50, 90, 99]))} ms "
                  f"(median / p90 / p99 of {detect.size}); load average now {os.getloadavg()[0]:.1f}")
        return 0
    pair = [ProcessWorker(spec, None, limits, shared=shared).start() for shared in (True, False)]
    try:
        for w in pair:
            w.answer(Job(parse_params([]), payloads[0], None))
        extra = handoff(*pair, payloads, 3 * args.count)
    finally:
        for w in pair:
            w.close()
    for name, ms in extra.items():
        p50, p90, p99 = np.percentile(ms, [50, 90, 99])
        print(f"handoff, {name:<14}          {p50:8.2f} / {p90:.2f} / {p99:.2f} ms (median / p90 / p99 of {ms.size})")
    ratio = np.median(extra["pipe"]) / np.median(extra["shared memory"])
    print(f"handoff median ratio pipe / shared memory: {ratio:.2f}x")
    if args.parts == "handoff":
        return 0

    one = build_pipelines(1, "cpu", model, threads=1)[0]
    frames = [to_frame(decode_frame(p, limits), None) for p in payloads]
    for f in frames:
        one.detect(f)
    alone, beside = convoy(one, frames, args.count)

    threads = [InlineWorker(p, None, limits) for p in build_pipelines(2, "cpu", model, threads=1)]
    procs = [ProcessWorker(spec, None, limits).start() for _ in range(2)]
    try:
        for w in threads + procs:  # warm
            w.answer(Job(parse_params([]), payloads[0], None))
        thread_rate = rate(threads, payloads, args.count)
        process_rate = rate(procs, payloads, args.count)
    finally:
        for w in procs:
            w.close()
    print(f"load average now {os.getloadavg()[0]:.1f}")
    print(f"detect alone                      {alone:8.1f} ms (median of {args.count})")
    print(f"detect beside a Python thread     {beside:8.1f} ms   ratio {beside / alone:.2f}x (a fair share: <= 2x)")
    print(f"2 worker threads                  {thread_rate:8.1f} detects/s")
    print(f"2 worker processes                {process_rate:8.1f} detects/s   ratio {process_rate / thread_rate:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
