"""ROS 2 message conversions (no DDS): the node must see a bag exactly as ``lineslam run`` does.

Messages go the whole way a subscriber's do: read by rosbags, copied into rclpy messages by the
player's converters, serialized to CDR by rclpy and deserialized again, then converted by the
shared code into records that must equal what lineslam's bag reader yields.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import dataset
from tests.ros2.bags import convert_to_ros2
from tests.ros2.harness import require_ros2

pytestmark = pytest.mark.ros2


@pytest.fixture(scope="module")
def sena_ros2(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    require_ros2()
    bag = dataset(data_dir, "mrpt-sena/sena.bag")
    return convert_to_ros2(bag, tmp_path_factory.mktemp("bags") / "sena")


def _through_cdr(msg: object) -> object:
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


def test_played_messages_convert_to_the_bag_readers_records(sena_ros2: Path) -> None:
    from lineslam.records import OdometryRecord, ScanRecord
    from lineslam.ros2 import convert
    from lineslam.ros2.player import bag_laser_pose, bag_messages
    from lineslam.ros_common import messages
    from lineslam.sources import SourceOptions, open_source

    with open_source(sena_ros2, SourceOptions()) as source:
        expected = list(source)
    laser = bag_laser_pose(sena_ros2)
    scans, odoms = [], []
    for item in bag_messages(sena_ros2):
        msg = _through_cdr(item.msg)
        stamp = convert.stamp_seconds(msg.header.stamp)  # type: ignore[attr-defined]
        if item.topic == "/scan":
            scans.append(messages.scan_record(msg, stamp, laser))
        else:
            odoms.append(messages.odometry_record(msg, stamp))
    want_scans = [r for r in expected if isinstance(r, ScanRecord)]
    want_odoms = [r for r in expected if isinstance(r, OdometryRecord)]
    assert len(scans) == len(want_scans) == 225 and len(odoms) == len(want_odoms) == 224
    for ours, theirs in zip(scans, want_scans, strict=True):
        assert ours.stamp == pytest.approx(theirs.stamp, abs=1e-9)
        np.testing.assert_array_equal(ours.ranges, theirs.ranges)
        assert (ours.angle_min, ours.angle_increment) == (theirs.angle_min, theirs.angle_increment)
        assert (ours.range_min, ours.range_max) == (theirs.range_min, theirs.range_max)
        np.testing.assert_array_equal(ours.laser_pose, theirs.laser_pose)
    for ours, theirs in zip(odoms, want_odoms, strict=True):
        assert ours.stamp == pytest.approx(theirs.stamp, abs=1e-9)
        np.testing.assert_allclose(ours.pose, theirs.pose, rtol=0, atol=1e-12)


def test_published_messages_carry_the_estimate() -> None:
    require_ros2()
    from lineslam.records import ScanRecord
    from lineslam.ros2 import convert
    from lineslam.ros_common import messages

    build = convert.BUILD
    stamp = convert.time_msg(1137834225.713386)
    # a float holds a 2006 wall-clock stamp to ~0.2 µs: that is all the rounding there is
    assert stamp.sec == 1137834225 and abs(stamp.nanosec - 713386000) < 500
    hdr = build.header(stamp, "map")
    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.01]])
    msg = _through_cdr(build.pose_with_covariance(np.array([1.0, -2.0, 3.0]), cov, hdr))
    p = msg.pose.pose  # type: ignore[attr-defined]
    yaw = messages.yaw_from_quaternion(p.orientation)
    assert (p.position.x, p.position.y) == (1.0, -2.0) and yaw == pytest.approx(3.0, abs=1e-12)
    np.testing.assert_allclose(messages.planar_covariance(msg.pose.covariance), cov)  # type: ignore[attr-defined]

    record = ScanRecord(
        stamp=5.0,
        angle_min=-1.0,
        angle_increment=0.5,
        ranges=np.array([1.0, math.inf, math.nan, 3.0, 4.0]),
        range_min=0.1,
        range_max=10.0,
    )
    scan = _through_cdr(build.laser_scan_msg(record, build.header(convert.time_msg(5.0), "laser")))
    back = messages.scan_record(scan, 5.0, np.zeros(3))
    np.testing.assert_array_equal(back.ranges, record.ranges)
    assert scan.angle_max == pytest.approx(1.0)  # type: ignore[attr-defined]


def test_map_markers_bands_are_the_lateral_sigmas_at_each_end() -> None:
    require_ros2()
    from types import SimpleNamespace

    from lineslam.ros2 import convert
    from lineslam.ros_common import messages

    rng = np.random.default_rng(2)
    n = 40
    lines = np.c_[rng.uniform(0.5, 8.0, n), rng.uniform(-3.0, 3.0, n)]
    normal = np.c_[np.cos(lines[:, 1]), np.sin(lines[:, 1])]
    direction = np.c_[-np.sin(lines[:, 1]), np.cos(lines[:, 1])]
    s = np.sort(rng.uniform(-4.0, 4.0, (n, 2)), axis=1)
    ends = lines[:, 0, None, None] * normal[:, None, :] + s[:, :, None] * direction[:, None, :]
    ends[7] = np.nan  # a line never seen whole: not drawn
    a = rng.normal(size=(n, 2, 2)) * 0.01
    covs = a @ a.transpose(0, 2, 1) + 1e-6 * np.eye(2)
    snapshot = SimpleNamespace(ids=np.arange(n) + 100, lines=lines, covariances=covs, extents=ends)
    hdr = convert.BUILD.header(convert.time_msg(1.0), "map")
    array = convert.BUILD.map_markers(snapshot, hdr, sigmas=2.0)
    by_ns = {m.ns: m for m in array.markers if m.ns in ("segments", "uncertainty")}
    seg = np.array([[p.x, p.y] for p in by_ns["segments"].points]).reshape(-1, 2, 2)
    band = np.array([[p.x, p.y] for p in by_ns["uncertainty"].points]).reshape(-1, 2, 2, 2)
    shown = [k for k in range(n) if k != 7]
    np.testing.assert_allclose(seg, ends[shown])
    for row, k in enumerate(shown):
        sigma = 2.0 * messages.lateral_sigma(lines[k], covs[k], ends[k])
        np.testing.assert_allclose(band[row, 0], ends[k] + sigma[:, None] * normal[k], atol=1e-12)
        np.testing.assert_allclose(band[row, 1], ends[k] - sigma[:, None] * normal[k], atol=1e-12)
    labels = [m for m in array.markers if m.ns == "ids"]
    assert [m.id for m in labels] == [100 + k for k in shown]
    assert array.markers[0].action == array.markers[0].DELETEALL
