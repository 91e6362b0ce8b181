"""lineslam's ROS node against a real master, fed by ``rosbag play`` of the shared real bags.

What is checked:

* on the SENA bag (real scans and odometry, laser 0.78 m ahead of the base), the node's path
  and final pose on /lineslam/pose equal ``lineslam.jobs.runner.run`` over the same bag read by
  ``lineslam.sources`` — to 1e-6 m and 1e-6 rad (the node feeds the filter the identical record
  sequence, so equality is expected; any lost, reordered or misconverted message would show) —
  while markers, path and map→odom keep flowing during playback;
* on a Mines bag rewritten with dropped, repeated, out-of-order and late messages, scans with no
  valid reading (all inf, all NaN, all below range_min, zero beams) and without /tf_static, the
  node stays up, warns, uses the fallback laser pose, and keeps publishing poses to the end.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import dataset
from tests.node_checks import (
    MAP,
    OUTPUTS,
    PATH,
    POSE,
    assert_final_pose_matches,
    assert_markers_flowed,
    run_offline,
    settle,
)
from tests.ros_harness import (
    RosSession,
    ros,  # noqa: F401  (pytest fixture)
)

pytestmark = pytest.mark.ros

OUTPUTS = {**OUTPUTS, "/tf": "tf2_msgs/TFMessage"}
#: The node and `lineslam run` see the same records, so they agree to rounding.
POSITION_TOL_M = 1e-6
ANGLE_TOL_RAD = 1e-6


def start_node(session: RosSession, *args: str) -> Any:
    """The node, subscribed to /odom and /scan, with a probe on its outputs."""
    node = session.node(list(args))
    session.wait_for_subscriber("/scan", timeout=60)
    session.wait_for_subscriber("/odom", timeout=60)
    return node


def play_and_wait(session: RosSession, bag: Path, rate: float) -> tuple[float, float]:
    """Play ``bag`` once the node is connected; return the wall times playback ran between."""
    start = time.time()
    player = session.play(bag, rate=rate, extra=["--wait-for-subscribers", "-d", "0.5"])
    code = player.wait(timeout=180)
    assert code == 0, player.tail()
    return start, time.time()


def test_node_matches_lineslam_run_on_a_real_bag(ros: RosSession, data_dir: Path) -> None:  # noqa: F811
    bag = dataset(data_dir, "mrpt-sena/sena.bag")
    expected = run_offline(bag)  # exactly what `lineslam run sena.bag` computes

    node = start_node(ros)
    probe = ros.probe(OUTPUTS)
    time.sleep(1.0)  # let the probe's connections to the node's publishers come up
    start, end = play_and_wait(ros, bag, rate=5.0)
    settle(probe, POSE, quiet=2.5, timeout=60.0)
    assert node.running(), node.tail()

    poses = probe.messages(POSE)
    assert len(poses) == expected.steps
    final = poses[-1]
    assert_final_pose_matches(final, expected, POSITION_TOL_M, ANGLE_TOL_RAD)
    np.testing.assert_allclose(
        final["cov_diag"], np.diag(expected.covariances[-1]), rtol=1e-6, atol=1e-12
    )

    # The whole path, not only its end: the path is latched, so a new probe gets it whole.
    path = ros.probe({PATH: OUTPUTS[PATH]}, name="path_probe", full=True).wait_for(PATH)[-1]
    assert path["length"] == expected.steps
    np.testing.assert_allclose(np.array(path["poses"])[:, :2], expected.poses[:, :2], atol=1e-6)

    # Markers kept flowing during playback, not in one burst at the end.
    assert_markers_flowed(probe.messages(MAP), expected, start, end, during_share=0.5)

    # map→odom on /tf, as the map frame's link to the odometry frame.
    map_to_odom = [
        t
        for row in probe.messages("/tf")
        for t in row["transforms"]
        if t["parent"] == "map" and t["child"] == "odom"
    ]
    assert len(map_to_odom) >= 0.9 * expected.steps


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def _bad_bag(source_bag: Path, out: Path, seconds: float = 25.0) -> dict[str, Any]:
    """Rewrite the first ``seconds`` of a bag with every kind of trouble a robot's topics have.

    Written with Debian's rosbag API; bag time (the playback order) is what differs from the
    header stamps for the out-of-order and late messages. Returns what was done, for the checks.
    """
    import rosbag
    import rospy

    with rosbag.Bag(str(source_bag)) as bag:
        messages = [
            (topic, msg, t) for topic, msg, t in bag.read_messages(topics=["/scan", "/odom", "/tf"])
        ]
    t0 = messages[0][2].to_sec()
    messages = [m for m in messages if m[2].to_sec() - t0 <= seconds]
    scans = [i for i, m in enumerate(messages) if m[0] == "/scan"]
    odoms = [i for i, m in enumerate(messages) if m[0] == "/odom"]
    plan: dict[str, Any] = {"dropped": 0, "empty": 0, "late": 0, "reordered": 0, "repeated": 0}
    drop = set(scans[10::7]) | set(odoms[12::5])
    plan["dropped"] = len(drop)
    empty_kinds = {scans[20]: "inf", scans[30]: "nan", scans[40]: "below_min", scans[50]: "none"}
    swap = {odoms[60]: odoms[61], odoms[61]: odoms[60]}
    late_source = scans[55]
    late_at = scans[70]
    repeat_at = odoms[80]

    with rosbag.Bag(str(out), "w") as bag:
        for i, (topic, msg, t) in enumerate(messages):
            if i in drop:
                continue
            if i in swap:  # odometry k+1 is sent before odometry k
                topic, msg = messages[swap[i]][0], messages[swap[i]][1]
                plan["reordered"] += 1
            if i in empty_kinds:
                msg = copy.deepcopy(msg)
                kind = empty_kinds[i]
                n = len(msg.ranges)
                if kind == "inf":
                    msg.ranges = [math.inf] * n
                elif kind == "nan":
                    msg.ranges = [math.nan] * n
                elif kind == "below_min":
                    msg.ranges = [0.5 * msg.range_min] * n
                else:
                    msg.ranges = []
                    msg.intensities = []
                plan["empty"] += 1
            bag.write(topic, msg, t)
            if i == late_at:  # an old scan, delivered long after its time
                bag.write("/scan", messages[late_source][1], t + rospy.Duration(0, 1000))
                plan["late"] += 1
            if i == repeat_at:  # the same odometry twice
                bag.write(topic, msg, t + rospy.Duration(0, 1000))
                plan["repeated"] += 1
    plan["last_scan_stamp"] = max(messages[i][1].header.stamp.to_sec() for i in scans)
    plan["scans_sent"] = len([i for i in scans if i not in drop])
    return plan


def test_node_survives_dropped_late_out_of_order_and_empty_messages(
    ros: RosSession,  # noqa: F811
    data_dir: Path,
) -> None:
    real = dataset(data_dir, "mines/exp1.bag")
    bad = ros.workdir / "bad.bag"
    plan = _bad_bag(real, bad)
    assert plan["empty"] == 4 and plan["late"] == 1 and plan["reordered"] == 2

    node = start_node(ros, "_tf_timeout:=0.5", "_laser_pose:=[0.145, 0.0, 0.0]")
    probe = ros.probe(OUTPUTS)
    time.sleep(1.0)
    play_and_wait(ros, bad, rate=5.0)
    settle(probe, POSE, quiet=2.5, timeout=60.0)

    assert node.running(), node.tail()
    log = node.output()
    assert "no tf from base_link to laser" in log and "[0.145, 0.0, 0.0]" in log
    assert "dropped a" in log and "out of order" in log
    assert "skipped a" not in log, "the filter raised on a message:\n" + node.tail(60)

    poses = probe.messages(POSE)
    # one step per scan that got through, less the late and out-of-order ones
    assert len(poses) >= plan["scans_sent"] - 3
    stamps = [p["stamp"] for p in poses]
    assert stamps == sorted(stamps)
    assert stamps[-1] == pytest.approx(plan["last_scan_stamp"], abs=1e-6)
    assert all(np.all(np.isfinite(p["pose"])) for p in poses)
    maps = probe.messages(MAP)
    assert maps and maps[-1]["namespaces"].get("ids", 0) > 0
