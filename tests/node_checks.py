"""What the ROS 1 and ROS 2 node tests check alike (imports neither rospy nor rclpy).

Both feed lineslam's node a real bag and expect what ``lineslam run`` computes on the same bag:
the same steps, stamps and final pose, and markers that kept flowing during playback.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.proc_harness import Probe

POSE = "/lineslam/pose"
MAP = "/lineslam/map"
PATH = "/lineslam/path"
OUTPUTS = {
    POSE: "geometry_msgs/PoseWithCovarianceStamped",
    MAP: "visualization_msgs/MarkerArray",
    PATH: "nav_msgs/Path",
}


def run_offline(bag: Path) -> Any:
    """``lineslam run BAG`` with exactly the configuration the CLI picks for it."""
    from lineslam.configure import build_config
    from lineslam.jobs.runner import run
    from lineslam.sources import open_source

    config, kind = build_config(None, bag, {})
    assert kind == "rosbag"
    with open_source(bag, config.source) as source:
        expected = run(source, config, source_kind=kind)
    assert expected.steps > 200
    return expected


def settle(
    probe: Probe, topic: str, quiet: float, timeout: float, need_messages: bool = False
) -> None:
    """Wait until nothing new arrived on ``topic`` for ``quiet`` seconds (the node caught up).

    ``need_messages``: keep waiting while nothing at all arrived (a slow first message).
    """
    deadline = time.monotonic() + timeout
    last = (-1, time.monotonic())
    while time.monotonic() < deadline:
        count = probe.count(topic)
        if count != last[0]:
            last = (count, time.monotonic())
        elif (count > 0 or not need_messages) and time.monotonic() - last[1] > quiet:
            return
        time.sleep(0.25)
    raise TimeoutError(f"{topic} never went quiet (got {probe.count(topic)})")


def assert_final_pose_matches(
    final: dict[str, Any], expected: Any, position_tol: float, angle_tol: float
) -> None:
    """The node's last /lineslam/pose equals the offline run's last pose (m, rad)."""
    assert final["frame"] == "map"
    assert final["stamp"] == pytest.approx(expected.stamps[-1], abs=1e-6)
    np.testing.assert_allclose(final["pose"][:2], expected.poses[-1, :2], atol=position_tol)
    assert abs(math.remainder(final["pose"][2] - expected.poses[-1, 2], math.tau)) < angle_tol


def assert_markers_flowed(
    maps: list[dict[str, Any]],
    expected: Any,
    start: float,
    end: float,
    during_share: float,
    share: float = 0.9,
) -> None:
    """Markers came for at least ``share`` of the steps, ``during_share`` of them while the
    bag played, and the last ones show the offline run's map."""
    assert len(maps) >= share * expected.steps, (len(maps), expected.steps)
    during = [m for m in maps if start <= m["received"] <= end]
    assert len(during) >= during_share * expected.steps, (len(during), expected.steps)
    assert maps[-1]["namespaces"].get("segments") == 1
    assert maps[-1]["namespaces"].get("ids", 0) == len(expected.map)
