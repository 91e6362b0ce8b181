"""Putting messages from several topics back into one time order, as the pipeline needs.

ROS delivers each topic on its own connection and thread, so an odometry message stamped after
a scan can arrive before it, messages can be lost, and a sender can repeat or reorder stamps.
The pipeline, like every source, wants records in time order. :class:`TimeOrderedMerger` holds
each topic's messages briefly and releases the oldest one once every required stream has
something queued (then nothing older can still come, assuming each stream is in order on its
own) or once it has waited ``max_wait`` seconds of wall time (a stream went quiet or a message
was dropped). A message stamped before what was already released is *late* and is dropped, as
is one older than its own stream's previous message (*out of order*) or one with a non-finite
stamp. Equal stamps release in the order of the stream list: the node lists odometry first, so
a scan is processed with the odometry of its own instant.

No ROS here: plain Python shared by the ROS 1 and ROS 2 nodes, unit-tested without either.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Released(Generic[T]):
    """One message let out of the merger, in time order."""

    stream: str
    stamp: float
    item: T


@dataclass
class DropCounts:
    """How many messages were dropped, and why (for warnings and diagnostics)."""

    late: int = 0
    out_of_order: int = 0
    bad_stamp: int = 0
    overflow: int = 0

    @property
    def total(self) -> int:
        return self.late + self.out_of_order + self.bad_stamp + self.overflow


@dataclass
class _Queued(Generic[T]):
    stamp: float
    arrived: float
    item: T


@dataclass
class TimeOrderedMerger(Generic[T]):
    """Merge per-stream messages into one stamp-ordered stream with a small wall-time buffer.

    ``streams`` names the streams in tie-break order. ``max_wait`` (s, wall clock) bounds how
    long a message waits for the other streams. ``max_queue`` bounds each stream's buffer: when
    a stream floods while another is silent, its oldest message is released early rather than
    memory growing without bound.
    """

    streams: Sequence[str]
    max_wait: float = 0.5
    max_queue: int = 1000
    clock: Callable[[], float] = time.monotonic
    drops: DropCounts = field(default_factory=DropCounts)
    _queues: dict[str, deque[_Queued[T]]] = field(init=False)
    _last_pushed: dict[str, float] = field(init=False)
    _released: float = field(init=False, default=-math.inf)

    def __post_init__(self) -> None:
        if not self.streams:
            raise ValueError("a merger needs at least one stream")
        if self.max_wait < 0.0:
            raise ValueError(f"max_wait must be ≥ 0, got {self.max_wait}")
        self._queues = {name: deque() for name in self.streams}
        self._last_pushed = {name: -math.inf for name in self.streams}

    @property
    def released_until(self) -> float:
        """The stamp of the newest message released so far (−inf before the first)."""
        return self._released

    def pending(self) -> int:
        """Messages held, over all streams."""
        return sum(len(q) for q in self._queues.values())

    def push(self, stream: str, stamp: float, item: T) -> str | None:
        """Queue one message. Returns None when accepted, else why it was dropped.

        The reasons are ``"bad_stamp"`` (NaN or infinite), ``"out_of_order"`` (not newer than
        the stream's previous message) and ``"late"`` (older than what was already released).
        """
        if stream not in self._queues:
            raise KeyError(f"unknown stream {stream!r}; known: {list(self.streams)}")
        if not math.isfinite(stamp):
            self.drops.bad_stamp += 1
            return "bad_stamp"
        if stamp <= self._last_pushed[stream]:
            self.drops.out_of_order += 1
            return "out_of_order"
        if stamp < self._released:
            self.drops.late += 1
            return "late"
        self._last_pushed[stream] = stamp
        self._queues[stream].append(_Queued(stamp, self.clock(), item))
        return None

    def pop_ready(self) -> list[Released[T]]:
        """Release, oldest first, every message that can no longer be preceded by another."""
        out: list[Released[T]] = []
        now = self.clock()
        while True:
            head = self._oldest_head()
            if head is None:
                return out
            name, queued = head
            complete = all(self._queues[s] for s in self.streams)
            waited = now - queued.arrived >= self.max_wait
            full = any(len(q) >= self.max_queue for q in self._queues.values())
            if not (complete or waited or full):
                return out
            self._queues[name].popleft()
            self._released = max(self._released, queued.stamp)
            out.append(Released(name, queued.stamp, queued.item))

    def flush(self) -> list[Released[T]]:
        """Release everything held, in time order (at shutdown)."""
        out: list[Released[T]] = []
        while (head := self._oldest_head()) is not None:
            name, queued = head
            self._queues[name].popleft()
            self._released = max(self._released, queued.stamp)
            out.append(Released(name, queued.stamp, queued.item))
        return out

    def _oldest_head(self) -> tuple[str, _Queued[T]] | None:
        best: tuple[str, _Queued[T]] | None = None
        for name in self.streams:  # stream order breaks ties
            queue = self._queues[name]
            if queue and (best is None or queue[0].stamp < best[1].stamp):
                best = (name, queue[0])
        return best


@dataclass
class RateLimiter:
    """Allow an action at most once per ``period`` seconds (for warnings that could flood)."""

    period: float = 5.0
    clock: Callable[[], float] = time.monotonic
    _last: float = field(init=False, default=-math.inf)
    suppressed: int = field(init=False, default=0)

    def ready(self) -> bool:
        """True when the action may run now; counts the suppressed calls in between."""
        now = self.clock()
        if now - self._last >= self.period:
            self._last = now
            return True
        self.suppressed += 1
        return False

    def take_suppressed(self) -> int:
        """How many calls were suppressed since the last time this was asked (then reset)."""
        count, self.suppressed = self.suppressed, 0
        return count
