"""The service's queue of accepted detect queries: bounded, first come first served, and handed to the worker that
became idle *last*.

A worker process that computed the previous query still has its pipeline's arrays, the classifier's weights and
the code in its core's caches; at 30 Hz on two workers, taking turns (what `queue.Queue` does: the worker that has
waited longest is woken) leaves each one idle twice as long, so every detect starts cold. Handing a query to the
most recently idle worker keeps one worker warm and lets the other step in when queries overlap.
"""
from __future__ import annotations

import queue
import threading
from collections import deque


class Slot:
    """One worker's place in the queue: where it waits, and the job handed to it."""

    def __init__(self):
        self.ready = threading.Event()
        self.job = None


class JobQueue:
    """At most ``maxsize`` jobs waiting; a job put while a worker waits goes straight to the one that waited least.

    `put_nowait` raises `queue.Full` when ``maxsize`` jobs already wait; `put` never refuses (for the end-of-work
    sentinels); `get(slot)` blocks the calling worker until a job is there for it.
    """

    def __init__(self, maxsize: int):
        self.maxsize = max(1, int(maxsize))
        self._lock = threading.Lock()
        self._waiting: deque = deque()
        self._idle: list[Slot] = []

    def put_nowait(self, job) -> None:
        self._put(job, bounded=True)

    def put(self, job) -> None:
        self._put(job, bounded=False)

    def _put(self, job, bounded: bool) -> None:
        with self._lock:
            if self._idle:
                slot = self._idle.pop()  # the worker that became idle last
                slot.job = job
                slot.ready.set()
                return
            if bounded and len(self._waiting) >= self.maxsize:
                raise queue.Full
            self._waiting.append(job)

    def get(self, slot: Slot):
        """The oldest waiting job, or wait (without limit: the service's close puts a sentinel for every worker)
        for the next one."""
        with self._lock:
            if self._waiting:
                return self._waiting.popleft()
            slot.job = None
            slot.ready.clear()
            self._idle.append(slot)
        slot.ready.wait()
        return slot.job

    def qsize(self) -> int:
        """Jobs waiting for a worker."""
        with self._lock:
            return len(self._waiting)
