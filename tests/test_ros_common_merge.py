"""The node's time-ordering buffer (plain Python: these run without ROS).

The property that matters: whatever order two in-order streams arrive in, the merger releases
the same sequence a bag reader yields (sorted by stamp, ties in stream order), and it drops
rather than reorders what can no longer be placed.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lineslam.ros_common.merge import RateLimiter, TimeOrderedMerger


class FakeClock:
    """A wall clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def stamps(released: list) -> list[tuple[str, float]]:
    return [(r.stream, r.stamp) for r in released]


def test_releases_when_every_stream_has_a_message() -> None:
    clock = FakeClock()
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom", "scan"), clock=clock)
    assert merger.push("scan", 1.0, "s1") is None
    assert merger.pop_ready() == []  # odometry before t = 1 could still come
    assert merger.push("odom", 0.9, "o1") is None
    assert stamps(merger.pop_ready()) == [("odom", 0.9)]
    assert merger.push("odom", 1.1, "o2") is None
    assert stamps(merger.pop_ready()) == [("scan", 1.0)]
    assert merger.pending() == 1


def test_equal_stamps_release_in_stream_order() -> None:
    """A scan and the odometry of its own instant: odometry first, as the bag reader sorts."""
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom", "scan"), clock=FakeClock())
    merger.push("scan", 2.0, "s")
    merger.push("odom", 2.0, "o")
    merger.push("odom", 3.0, "o2")
    merger.push("scan", 3.5, "s2")
    assert stamps(merger.pop_ready()) == [("odom", 2.0), ("scan", 2.0), ("odom", 3.0)]


def test_a_silent_stream_delays_by_at_most_max_wait() -> None:
    clock = FakeClock()
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom", "scan"), 0.5, clock=clock)
    merger.push("scan", 1.0, "s1")
    clock.now = 0.49
    assert merger.pop_ready() == []
    clock.now = 0.5
    assert stamps(merger.pop_ready()) == [("scan", 1.0)]


def test_late_out_of_order_and_bad_stamps_are_dropped_and_counted() -> None:
    clock = FakeClock()
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom", "scan"), 0.1, clock=clock)
    merger.push("odom", 1.0, "o1")
    merger.push("odom", 2.0, "o2")
    clock.now = 0.2  # the scans are silent: odometry goes out after max_wait
    assert stamps(merger.pop_ready()) == [("odom", 1.0), ("odom", 2.0)]
    assert merger.released_until == 2.0
    assert merger.push("scan", 1.5, "late") == "late"
    assert merger.push("odom", 2.0, "repeat") == "out_of_order"
    assert merger.push("odom", 1.9, "older") == "out_of_order"
    assert merger.push("scan", math.nan, "nan") == "bad_stamp"
    assert merger.push("scan", math.inf, "inf") == "bad_stamp"
    drops = merger.drops
    assert (drops.late, drops.out_of_order, drops.bad_stamp, drops.total) == (1, 2, 2, 5)
    assert merger.push("scan", 2.5, "s") is None  # the stream goes on
    assert merger.push("odom", 3.0, "o3") is None
    assert stamps(merger.pop_ready()) == [("scan", 2.5)]


def test_a_flooding_stream_is_bounded() -> None:
    merger: TimeOrderedMerger[int] = TimeOrderedMerger(("odom", "scan"), 10.0, 5, FakeClock())
    for k in range(5):
        merger.push("odom", float(k), k)
    released = merger.pop_ready()
    assert [r.item for r in released] == [0]
    assert merger.pending() == 4


def test_flush_releases_everything_in_order() -> None:
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom", "scan"), clock=FakeClock())
    merger.push("scan", 3.0, "s")
    merger.push("scan", 4.0, "s2")
    merger.push("odom", 3.5, "o")
    assert [r.stamp for r in merger.flush()] == [3.0, 3.5, 4.0]
    assert merger.pending() == 0


def test_rejects_unknown_streams_and_bad_settings() -> None:
    with pytest.raises(ValueError, match="at least one stream"):
        TimeOrderedMerger(())
    with pytest.raises(ValueError, match="max_wait"):
        TimeOrderedMerger(("a",), max_wait=-1.0)
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom",))
    with pytest.raises(KeyError, match="unknown stream"):
        merger.push("scan", 1.0, "x")


@settings(max_examples=200, deadline=None)
@given(
    odom=st.lists(st.integers(0, 60), unique=True, max_size=25),
    scan=st.lists(st.integers(0, 60), unique=True, max_size=25),
    interleave=st.lists(st.booleans(), min_size=50, max_size=50),
)
def test_any_interleaving_of_in_order_streams_gives_the_sorted_sequence(
    odom: list[int], scan: list[int], interleave: list[bool]
) -> None:
    """Arrival order across streams never changes the output (no time-outs involved)."""
    clock = FakeClock()
    merger: TimeOrderedMerger[str] = TimeOrderedMerger(("odom", "scan"), 1.0, clock=clock)
    queues = {"odom": sorted(odom), "scan": sorted(scan)}
    out = []
    turn = iter(interleave)
    while queues["odom"] or queues["scan"]:
        pick = "odom" if next(turn, True) else "scan"
        if not queues[pick]:
            pick = "scan" if pick == "odom" else "odom"
        stamp = queues[pick].pop(0)
        assert merger.push(pick, float(stamp), f"{pick}{stamp}") is None
        out.extend(merger.pop_ready())
    out.extend(merger.flush())
    expected = sorted(
        [("odom", float(t)) for t in odom] + [("scan", float(t)) for t in scan],
        key=lambda item: (item[1], 0 if item[0] == "odom" else 1),
    )
    assert stamps(out) == expected
    assert merger.drops.total == 0


def test_rate_limiter_counts_what_it_suppresses() -> None:
    clock = FakeClock()
    limiter = RateLimiter(period=5.0, clock=clock)
    assert limiter.ready()
    assert not limiter.ready() and not limiter.ready()
    clock.now = 5.0
    assert limiter.ready()
    assert limiter.take_suppressed() == 2
    assert limiter.take_suppressed() == 0
