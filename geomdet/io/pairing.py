"""Colour/depth pairing by header stamp, for recorded (bags) and live (ROS 2) streams.

Events arrive in log order; a new event takes the other kind's pending event nearest in stamp within the
tolerance. Pending events the other stream has passed by more than the tolerance can no longer pair: they are
counted as unpaired, never silently dropped.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Iterator


@dataclass
class PairStats:
    """Messages seen and paired; unpaired ones are counted, never silently dropped."""

    color: int = 0
    depth: int = 0
    paired: int = 0
    unpaired_color: int = 0
    unpaired_depth: int = 0
    worst_gap_s: float = 0.0
    smallest_miss_s: float | None = None
    notes: list[str] = field(default_factory=list)

    def summary(self, tolerance_s: float) -> str:
        s = f"{self.paired} frames from {self.depth} depth and {self.color} colour messages"
        if self.unpaired_color or self.unpaired_depth:
            s += (f"; {self.unpaired_depth} depth and {self.unpaired_color} colour messages had no partner within "
                  f"{tolerance_s * 1e3:g} ms")
        return s


class StampPairer:
    """Incremental pairing: ``push(kind, stamp_s, item)`` returns the pairs it completes as
    (depth_stamp, depth_item, color_stamp, color_item); ``finish()`` counts what is left as unpaired.
    Not thread-safe: one producer (or a lock) per pairer."""

    def __init__(self, tolerance_s: float, stats: PairStats | None = None, max_pending: int = 64):
        self.tolerance_s = tolerance_s
        self.stats = stats if stats is not None else PairStats()
        self.max_pending = max_pending
        self._pending = {"color": deque(), "depth": deque()}
        self._latest = {"color": -math.inf, "depth": -math.inf}

    def _unpaired(self, kind: str, n: int = 1) -> None:
        setattr(self.stats, f"unpaired_{kind}", getattr(self.stats, f"unpaired_{kind}") + n)

    def push(self, kind: str, stamp: float, item) -> list[tuple]:
        if kind not in self._pending:
            raise ValueError(f"kind must be 'color' or 'depth', got {kind!r}")
        other = "depth" if kind == "color" else "color"
        st = self.stats
        setattr(st, kind, getattr(st, kind) + 1)
        self._latest[kind] = max(self._latest[kind], stamp)
        queue = self._pending[other]
        best = min(range(len(queue)), key=lambda i: abs(queue[i][0] - stamp), default=None)
        if best is not None and abs(queue[best][0] - stamp) <= self.tolerance_s:
            for _ in range(best):
                queue.popleft()
                self._unpaired(other)
            o_stamp, o_item = queue.popleft()
            st.paired += 1
            st.worst_gap_s = max(st.worst_gap_s, abs(o_stamp - stamp))
            return [(stamp, item, o_stamp, o_item) if kind == "depth" else (o_stamp, o_item, stamp, item)]
        if best is not None:
            gap = abs(queue[best][0] - stamp)
            st.smallest_miss_s = gap if st.smallest_miss_s is None else min(st.smallest_miss_s, gap)
        mine = self._pending[kind]
        mine.append((stamp, item))
        if len(mine) > self.max_pending:
            mine.popleft()
            self._unpaired(kind)
        for k in ("color", "depth"):
            q, passed = self._pending[k], self._latest["depth" if k == "color" else "color"]
            while q and q[0][0] < passed - self.tolerance_s:
                q.popleft()
                self._unpaired(k)
        return []

    def finish(self) -> None:
        for k, q in self._pending.items():
            self._unpaired(k, len(q))
            q.clear()


def pair_by_stamp(stream: Iterable[tuple], tolerance_s: float, stats: PairStats) -> Iterator[tuple]:
    """Pair ("color" | "depth", stamp_s, item) events of a finite stream; yields
    (depth_stamp, depth_item, color_stamp, color_item) and leaves the counts in ``stats``."""
    pairer = StampPairer(tolerance_s, stats, max_pending=1 << 30)
    for kind, stamp, item in stream:
        yield from pairer.push(kind, stamp, item)
    pairer.finish()
