"""ROS message ↔ record conversions: the node must see a bag exactly as ``lineslam run`` does.

Uses Debian's message classes and rosbag reader (no master needed).
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np
import pytest

from tests.conftest import dataset
from tests.ros_harness import require_ros

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def convert() -> ModuleType:
    require_ros()
    from lineslam.ros import convert as module

    return module


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, math.pi - 1e-9, -math.pi + 1e-9, 2.5])
def test_yaw_survives_a_quaternion(convert: ModuleType, yaw: float) -> None:
    q = convert.quaternion_from_yaw(yaw)
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    back = convert.yaw_from_quaternion(q)
    assert abs(math.remainder(back - yaw, 2 * math.pi)) < 1e-12


def test_planar_covariance_goes_to_x_y_yaw_of_the_6x6(convert: ModuleType) -> None:
    planar = np.array([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]])
    full = np.array(convert.covariance_6x6(planar)).reshape(6, 6)
    assert full[0, 0] == 1.0 and full[1, 1] == 2.0 and full[5, 5] == 3.0
    assert full[0, 5] == 0.2 and full[5, 1] == 0.3
    assert np.all(full[2:5, :] == 0.0) and np.all(full[:, 2:5] == 0.0)
    np.testing.assert_array_equal(convert.planar_covariance(list(full.reshape(-1))), planar)


def test_lateral_sigma_matches_sampled_lines(convert: ModuleType) -> None:
    """The band width at a point is the spread of sampled lines across that point."""
    rng = np.random.default_rng(4)
    line = np.array([3.0, 0.7])
    cov = np.array([[0.02**2, 0.3 * 0.02 * 0.01], [0.3 * 0.02 * 0.01, 0.01**2]])
    normal = np.array([math.cos(line[1]), math.sin(line[1])])
    direction = np.array([-math.sin(line[1]), math.cos(line[1])])
    points = np.array([line[0] * normal + s * direction for s in (-4.0, 0.0, 2.5)])
    sigma = convert.lateral_sigma(line, cov, points)
    assert math.isclose(sigma[1], 0.02, rel_tol=1e-12)  # at the normal's foot: σ_ρ alone
    samples = rng.multivariate_normal(line, cov, size=40000)
    n = np.stack([np.cos(samples[:, 1]), np.sin(samples[:, 1])], axis=1)
    offsets = points @ n.T - samples[:, 0]  # signed distance of each point to each line
    np.testing.assert_allclose(offsets.std(axis=1), sigma, rtol=0.03)


def test_laser_scan_round_trips_through_ros_serialization(convert: ModuleType) -> None:
    import rospy
    from sensor_msgs.msg import LaserScan

    from lineslam.records import ScanRecord

    ranges = np.array([1.5, np.inf, np.nan, 0.01, 79.99], dtype=np.float32).astype(float)
    record = ScanRecord(
        stamp=1234.5,
        angle_min=float(np.float32(-1.5)),
        angle_increment=float(np.float32(0.01)),
        ranges=ranges,
        range_min=float(np.float32(0.1)),
        range_max=80.0,
    )
    msg = convert.laser_scan_msg(record, convert.header(rospy.Time.from_sec(1234.5), "laser"))
    buffer = io.BytesIO()
    msg.serialize(buffer)
    back_msg = LaserScan()
    back_msg.deserialize(buffer.getvalue())
    back = convert.scan_record(back_msg, np.array([0.1, 0.0, 0.0]))
    np.testing.assert_array_equal(back.ranges, record.ranges)  # NaN == NaN here
    assert back.stamp == pytest.approx(1234.5, abs=1e-9)
    assert (back.angle_min, back.angle_increment) == (record.angle_min, record.angle_increment)
    assert (back.range_min, back.range_max) == (record.range_min, record.range_max)
    np.testing.assert_array_equal(back.laser_pose, [0.1, 0.0, 0.0])


def test_node_conversion_equals_the_bag_reader(convert: ModuleType, data_dir: Path) -> None:
    """Messages as rospy delivers them convert to exactly the records RosbagSource yields."""
    import rosbag

    from lineslam.records import OdometryRecord, ScanRecord
    from lineslam.sources import SourceOptions, open_source

    bag_path = dataset(data_dir, "mrpt-sena/sena.bag")
    with open_source(bag_path, SourceOptions()) as source:
        reader_records = list(source)
        laser_pose = source.laser_pose
    reader_scans = [r for r in reader_records if isinstance(r, ScanRecord)]
    reader_odom = [r for r in reader_records if isinstance(r, OdometryRecord)]
    node_scans, node_odom = [], []
    with rosbag.Bag(str(bag_path)) as bag:
        for topic, msg, _ in bag.read_messages(topics=["/scan", "/odom"]):
            if topic == "/scan":
                node_scans.append(convert.scan_record(msg, laser_pose))
            else:
                node_odom.append(convert.odometry_record(msg))
    assert len(node_scans) == len(reader_scans) == 225
    assert len(node_odom) == len(reader_odom) == 224
    for ours, theirs in zip(node_scans, reader_scans, strict=True):
        assert ours.stamp == pytest.approx(theirs.stamp, abs=1e-9)
        np.testing.assert_array_equal(ours.ranges, theirs.ranges)
        assert ours.angle_min == theirs.angle_min
        assert ours.angle_increment == theirs.angle_increment
        assert (ours.range_min, ours.range_max) == (theirs.range_min, theirs.range_max)
        np.testing.assert_array_equal(ours.laser_pose, theirs.laser_pose)
    for ours, theirs in zip(node_odom, reader_odom, strict=True):
        assert ours.stamp == pytest.approx(theirs.stamp, abs=1e-9)
        np.testing.assert_allclose(ours.pose, theirs.pose, rtol=0, atol=1e-12)


def test_map_markers_show_segments_bands_and_ids(convert: ModuleType) -> None:
    import rospy
    from visualization_msgs.msg import Marker

    snapshot = SimpleNamespace(
        ids=np.array([4, 7]),
        lines=np.array([[1.0, 0.0], [2.0, math.pi / 2]]),
        covariances=np.array([np.diag([1e-4, 1e-5]), np.diag([4e-4, 1e-5])]),
        extents=np.array([[[1.0, -1.0], [1.0, 1.0]], [[np.nan, np.nan], [np.nan, np.nan]]]),
    )
    observed = np.array([[[1.0, -0.5], [1.0, 0.5]]])
    hdr = convert.header(rospy.Time.from_sec(10.0), "map")
    array = convert.map_markers(snapshot, hdr, observed_segments=observed)
    first, *rest = array.markers
    assert first.action == Marker.DELETEALL
    by_ns = {m.ns: m for m in rest}
    assert set(by_ns) == {"segments", "uncertainty", "ids", "observations"}
    segments = by_ns["segments"]
    assert [(p.x, p.y) for p in segments.points] == [(1.0, -1.0), (1.0, 1.0)]  # NaN extent left out
    band = by_ns["uncertainty"].points
    assert len(band) == 4
    # ±2σ across the line x = 1: σ at (1, ±1) = sqrt(σρ² + 1·σφ²)
    half = 2.0 * math.sqrt(1e-4 + 1e-5)
    assert sorted({round(p.x, 9) for p in band}) == [round(1 - half, 9), round(1 + half, 9)]
    assert by_ns["ids"].text == "4"
    assert len(by_ns["observations"].points) == 2
    assert all(m.header.frame_id == "map" for m in array.markers)
