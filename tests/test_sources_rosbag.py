"""ROS bag reader and writer: the shared bags, ROS 1/ROS 2 round trips built in tmp_path, and
bad bags failing with one line."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from lineslam.errors import OutputError, SourceError
from lineslam.geometry import compose
from lineslam.records import (
    MotionRecord,
    OdometryRecord,
    Record,
    ScanRecord,
    TruthRecord,
)
from lineslam.sources import SourceOptions
from lineslam.sources.rosbag import RosbagSource, write_bag, yaw_from_quaternion
from tests.conftest import dataset


def read(path: Path, **options: Any) -> tuple[RosbagSource, list[Record]]:
    source = RosbagSource(path, SourceOptions(**options))
    with source:
        return source, list(source)


def of_type(records: list[Record], kind: type) -> list[Any]:
    return [r for r in records if isinstance(r, kind)]


def one_line(err: pytest.ExceptionInfo[SourceError], *words: str) -> None:
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message


# -- the shared bags ---------------------------------------------------------------------------


def test_sena_bag(data_dir: Path) -> None:
    source, records = read(dataset(data_dir, "mrpt-sena/sena.bag"))
    scans, odom = of_type(records, ScanRecord), of_type(records, OdometryRecord)
    assert (len(scans), len(odom)) == (225, 224)
    assert {s.ranges.shape[0] for s in scans} == {361}
    np.testing.assert_allclose(source.laser_pose, [0.78, 0.0, 0.0])
    assert all(np.array_equal(s.laser_pose, source.laser_pose) for s in scans)
    assert source.laser_frame == "laser"
    assert scans[0].range_min == pytest.approx(0.1) and scans[0].range_max == 80.0
    assert np.degrees(scans[0].bearings[[0, -1]]) == pytest.approx([-90.0, 90.0], abs=1e-4)
    assert all(np.all(np.isinf(s.ranges) | (s.ranges < 80.0)) for s in scans)
    assert np.all(np.diff([r.stamp for r in records]) >= 0.0)
    assert scans[0].stamp == 1137834225 + 713386000 * 1e-9
    assert scans[-1].stamp - scans[0].stamp == pytest.approx(59.1, abs=0.05)
    poses = np.array([o.pose for o in odom])
    assert float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))) == pytest.approx(76.4, abs=0.1)


def test_mines_bag(data_dir: Path) -> None:
    source, records = read(dataset(data_dir, "mines/exp1.bag"))
    scans, odom = of_type(records, ScanRecord), of_type(records, OdometryRecord)
    assert (len(scans), len(odom)) == (756, 756)
    assert {s.ranges.shape[0] for s in scans} == {682}
    np.testing.assert_allclose(source.laser_pose, [0.145, 0.0, 0.0])
    assert math.degrees(scans[0].angle_min) == pytest.approx(-120.0, abs=1e-4)
    assert np.all(np.diff([r.stamp for r in records]) >= 0.0)
    assert scans[-1].stamp - scans[0].stamp == pytest.approx(74.6, abs=0.05)
    # the 1–19 mm error codes fall below range_min, so they are invalid
    codes = sum(int(np.sum((s.ranges > 0.0005) & (s.ranges < 0.0195))) for s in scans)
    below = sum(int(np.sum(s.ranges <= s.range_min)) for s in scans)
    assert codes > 0 and below >= codes


def test_max_valid_range_and_window(data_dir: Path) -> None:
    path = dataset(data_dir, "mines/exp1.bag")
    _, records = read(path, max_valid_range_m=3.0, max_scans=5, start=213.0)
    scans = of_type(records, ScanRecord)
    assert len(scans) == 5 and all(s.range_max == 3.0 for s in scans)
    assert all(r.stamp >= 213.0 for r in records)


# -- ROS 1 round trip through write_bag ------------------------------------------------------


def synthetic_records(
    n: int = 12, laser_pose: tuple[float, ...] = (0.3, -0.1, 0.2)
) -> list[Record]:
    rng = np.random.default_rng(3)
    out: list[Record] = []
    pose = np.zeros(3)
    for k in range(n):
        stamp = 1_700_000_000.0 + 0.1 * k + 0.000123
        pose = compose(pose, [0.1, 0.0, 0.05])
        out.append(OdometryRecord(stamp, pose.copy()))
        out.append(TruthRecord(stamp, pose + 0.01))
        ranges = rng.uniform(0.2, 9.0, 90).astype(np.float32).astype(np.float64)
        ranges[::17] = np.inf
        ranges[5] = np.nan
        out.append(
            ScanRecord(
                stamp=stamp,
                angle_min=-math.pi / 2,
                angle_increment=math.pi / 89,
                ranges=ranges,
                range_min=0.1,
                range_max=10.0,
                laser_pose=np.array(laser_pose),
            )
        )
    return out


def test_write_bag_round_trip(tmp_path: Path) -> None:
    written = synthetic_records()
    path = write_bag(tmp_path / "sim.bag", written, truth_topic="/truth", laser_frame="laser_front")
    source, back = read(path, truth_topic="/truth")
    assert [type(r) for r in back] == [type(r) for r in written]
    np.testing.assert_allclose(source.laser_pose, [0.3, -0.1, 0.2], atol=1e-12)
    for a, b in zip(written, back, strict=True):
        assert b.stamp == pytest.approx(a.stamp, abs=1e-9)
        if isinstance(a, ScanRecord):
            assert isinstance(b, ScanRecord)
            np.testing.assert_array_equal(a.ranges, b.ranges)  # float32-exact values, inf, NaN
            assert b.angle_increment == pytest.approx(a.angle_increment, rel=1e-6)
            np.testing.assert_allclose(b.laser_pose, a.laser_pose, atol=1e-12)
        else:
            assert isinstance(a, OdometryRecord | TruthRecord)
            assert isinstance(b, type(a))
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-12)


def test_write_bag_integrates_motion_and_replaces_atomically(tmp_path: Path) -> None:
    path = tmp_path / "motion.bag"
    path.write_text("old")
    motions = [MotionRecord(float(k + 1), np.array([1.0, 0.0, math.pi / 2])) for k in range(4)]
    scan = ScanRecord(4.5, -1.0, 0.5, np.ones(5), 0.0, 10.0)
    write_bag(path, [*motions, scan])
    _, back = read(path)
    odom = of_type(back, OdometryRecord)
    np.testing.assert_allclose(odom[0].pose, [1.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(odom[-1].pose[:2], [0.0, 0.0], atol=1e-9)  # a closed square
    assert not list(tmp_path.glob(".*tmp"))


def test_write_bag_errors(tmp_path: Path) -> None:
    with pytest.raises(OutputError) as err:
        write_bag(tmp_path / "missing" / "x.bag", synthetic_records(2))
    assert "x.bag" in str(err.value)
    with pytest.raises(OutputError):
        write_bag(tmp_path / "neg.bag", [OdometryRecord(-1.0, np.zeros(3))])


# -- ROS 2 bags built with rosbags' own writer ----------------------------------------------


class Ros2:
    """Builds ROS 2 messages with rosbags' Humble typestore (independent of write_bag)."""

    def __init__(self) -> None:
        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self.t = self.store.types

    def header(self, stamp: float, frame: str) -> Any:
        sec = math.floor(stamp)
        time = self.t["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9))
        return self.t["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    def quat(self, yaw: float) -> Any:
        return self.t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
        )

    def tf(self, stamp: float, parent: str, child: str, pose: tuple[float, float, float]) -> Any:
        t = self.t
        return t["tf2_msgs/msg/TFMessage"](
            transforms=[
                t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(stamp, parent),
                    child_frame_id=child,
                    transform=t["geometry_msgs/msg/Transform"](
                        translation=t["geometry_msgs/msg/Vector3"](x=pose[0], y=pose[1], z=0.0),
                        rotation=self.quat(pose[2]),
                    ),
                )
            ]
        )

    def odom(self, stamp: float, pose: tuple[float, float, float]) -> Any:
        t = self.t
        v0 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return t["nav_msgs/msg/Odometry"](
            header=self.header(stamp, "odom"),
            child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=0.0),
                    orientation=self.quat(pose[2]),
                ),
                covariance=np.zeros(36),
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=v0, angular=v0), covariance=np.zeros(36)
            ),
        )

    def pose_stamped(self, stamp: float, pose: tuple[float, float, float]) -> Any:
        t = self.t
        return t["geometry_msgs/msg/PoseStamped"](
            header=self.header(stamp, "map"),
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=0.0),
                orientation=self.quat(pose[2]),
            ),
        )

    def scan(self, stamp: float, frame: str, n: int = 10) -> Any:
        return self.t["sensor_msgs/msg/LaserScan"](
            header=self.header(stamp, frame),
            angle_min=-1.0,
            angle_max=-1.0 + 0.2 * (n - 1),
            angle_increment=0.2,
            time_increment=0.0,
            scan_time=0.0,
            range_min=0.05,
            range_max=12.0,
            ranges=np.full(n, stamp % 10.0, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        )


def write_ros2(
    path: Path, plugin: StoragePlugin, messages: list[tuple[str, str, float, Any]]
) -> None:
    """Write (topic, msgtype, bag time, msg) in the given (bag) order."""
    ros2 = Ros2()
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, _, _ in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ros2.store)
        for topic, msgtype, bag_time, msg in messages:
            data = ros2.store.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], int(bag_time * 1e9), data)


@pytest.mark.parametrize("plugin", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_ros2_bag_round_trip_sorted_by_header_and_tf_chain(
    tmp_path: Path, plugin: StoragePlugin
) -> None:
    ros2 = Ros2()
    mount, laser = (0.2, 0.1, 0.5), (0.05, 0.0, -0.2)
    messages: list[tuple[str, str, float, Any]] = [
        ("/tf_static", "tf2_msgs/msg/TFMessage", 10.0, ros2.tf(10.0, "base_link", "mount", mount)),
        ("/tf_static", "tf2_msgs/msg/TFMessage", 10.0, ros2.tf(10.0, "mount", "laser", laser)),
    ]
    scan_stamps = [10.10, 10.20, 10.30, 10.40]
    odom_stamps = [10.05, 10.15, 10.25, 10.35]
    # scans are received late: the bag holds them after odometry stamped later than them
    for k in range(4):
        messages.append(
            ("/odom", "nav_msgs/msg/Odometry", 10.5 + k, ros2.odom(odom_stamps[k], (k, 0.0, 0.1)))
        )
        messages.append(
            (
                "/pose",
                "geometry_msgs/msg/PoseStamped",
                10.5 + k,
                ros2.pose_stamped(scan_stamps[k], (k, 1.0, 0.2)),
            )
        )
    for k in range(4):
        messages.append(
            ("/scan", "sensor_msgs/msg/LaserScan", 20.0 + k, ros2.scan(scan_stamps[k], "/laser"))
        )
    path = tmp_path / "bag2"
    write_ros2(path, plugin, messages)
    source, records = read(path, truth_topic="/pose")
    stamps = [r.stamp for r in records]
    assert stamps == sorted(stamps)
    assert [type(r) for r in records[:3]] == [OdometryRecord, TruthRecord, ScanRecord]
    scans = of_type(records, ScanRecord)
    assert [s.stamp for s in scans] == pytest.approx(scan_stamps, abs=1e-9)
    np.testing.assert_allclose(source.laser_pose, compose(mount, laser), atol=1e-12)
    np.testing.assert_allclose(of_type(records, TruthRecord)[2].pose, [2.0, 1.0, 0.2], atol=1e-12)
    np.testing.assert_allclose(scans[1].ranges, np.full(10, np.float32(10.20 % 10.0)))
    storage = next(path.glob("*.db3" if plugin == StoragePlugin.SQLITE3 else "*.mcap"))
    _, direct = read(storage, truth_topic="/pose")  # the storage file alone reads the same
    assert [r.stamp for r in direct] == stamps


def test_ros2_tf_fallback_and_identity(tmp_path: Path) -> None:
    ros2 = Ros2()
    path = tmp_path / "dyn"
    write_ros2(
        path,
        StoragePlugin.SQLITE3,
        [
            ("/tf", "tf2_msgs/msg/TFMessage", 1.0, ros2.tf(1.0, "odom", "base_link", (5, 5, 1))),
            ("/tf", "tf2_msgs/msg/TFMessage", 1.0, ros2.tf(1.0, "base_link", "lidar", (0.4, 0, 0))),
            ("/odom", "nav_msgs/msg/Odometry", 1.0, ros2.odom(1.0, (0.0, 0.0, 0.0))),
            ("/scan", "sensor_msgs/msg/LaserScan", 1.1, ros2.scan(1.1, "lidar")),
        ],
    )
    source, _ = read(path)
    np.testing.assert_allclose(source.laser_pose, [0.4, 0.0, 0.0])
    same, _ = read(path, laser_frame="base_link")
    np.testing.assert_array_equal(same.laser_pose, np.zeros(3))


def test_missing_transform_is_an_error(tmp_path: Path) -> None:
    ros2 = Ros2()
    path = tmp_path / "notf"
    write_ros2(
        path,
        StoragePlugin.SQLITE3,
        [
            ("/odom", "nav_msgs/msg/Odometry", 1.0, ros2.odom(1.0, (0.0, 0.0, 0.0))),
            ("/scan", "sensor_msgs/msg/LaserScan", 1.1, ros2.scan(1.1, "laser")),
        ],
    )
    with pytest.raises(SourceError) as err:
        read(path)
    one_line(err, "notf", "no transform base_link → laser", "laser_frame")


# -- bad bags --------------------------------------------------------------------------------


def test_missing_topic_names_bag_topic_and_present_topics(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "few.bag", synthetic_records(2))
    with pytest.raises(SourceError) as err:
        RosbagSource(path, SourceOptions(scan_topic="/front_scan"))
    one_line(err, "few.bag", "/front_scan", "topics present", "/scan (sensor_msgs/msg/LaserScan)")
    with pytest.raises(SourceError) as err:
        RosbagSource(path, SourceOptions(truth_topic="/gt"))
    one_line(err, "few.bag", "/gt")


def test_wrong_message_type(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "swap.bag", synthetic_records(2))
    with pytest.raises(SourceError) as err:
        RosbagSource(path, SourceOptions(odom_topic="/scan"))
    one_line(err, "swap.bag", "/scan has type sensor_msgs/msg/LaserScan", "nav_msgs/msg/Odometry")


def test_truncated_copy_of_a_real_bag(data_dir: Path, tmp_path: Path) -> None:
    data = dataset(data_dir, "mrpt-sena/sena.bag").read_bytes()
    cut = tmp_path / "sena.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError) as err:
        read(cut)
    one_line(err, "sena.bag")


@pytest.mark.parametrize("name", ["noise.bag", "noise.db3", "noise.mcap"])
def test_random_bytes(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(5).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(SourceError) as err:
        read(path)
    one_line(err, name, "not a readable ROS bag")


def test_folder_without_metadata(tmp_path: Path) -> None:
    with pytest.raises(SourceError) as err:
        RosbagSource(tmp_path)
    one_line(err, "metadata.yaml")


def test_yaw_from_quaternion_matches_the_angle() -> None:
    for yaw in np.linspace(-math.pi + 1e-9, math.pi, 37):
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        assert yaw_from_quaternion(*q) == pytest.approx(yaw, abs=1e-12)
        assert yaw_from_quaternion(*(-c for c in q)) == pytest.approx(yaw, abs=1e-12)


def test_bag_cut_short_suggests_rosbag_reindex(data_dir: Path, tmp_path: Path) -> None:
    from lineslam.sources import open_source
    from tests.conftest import dataset

    cut = tmp_path / "cut.bag"
    cut.write_bytes(dataset(data_dir, "mrpt-sena/sena.bag").read_bytes()[:300_000])
    with pytest.raises(SourceError) as err, open_source(cut) as source:
        list(source)
    assert "cut.bag" in str(err.value) and "rosbag reindex" in str(err.value)
