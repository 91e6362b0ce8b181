"""What the ROS 1 and ROS 2 nodes share (lineslam.ros_common), without any ROS installed.

Messages are stood in for by plain objects with the message fields (the shared code reads
fields only), so these run in every venv.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from lineslam.records import OdometryRecord, ScanRecord
from lineslam.ros_common import messages
from lineslam.ros_common.core import ODOM, SCAN, CoreSettings, NodeCore, Stamps
from lineslam.ros_common.merge import Released
from lineslam.ros_common.profiles import node_config


def scan_msg(record: ScanRecord, frame: str = "laser", **changes: Any) -> SimpleNamespace:
    fields = {
        "header": SimpleNamespace(stamp=record.stamp, frame_id=frame),
        "angle_min": record.angle_min,
        "angle_increment": record.angle_increment,
        "range_min": record.range_min,
        "range_max": record.range_max,
        "ranges": record.ranges.astype(np.float32),
    }
    fields.update(changes)
    return SimpleNamespace(**fields)


def odom_msg(record: OdometryRecord) -> SimpleNamespace:
    x, y, theta = (float(v) for v in record.pose)
    q = SimpleNamespace(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))
    pose = SimpleNamespace(pose=SimpleNamespace(position=SimpleNamespace(x=x, y=y), orientation=q))
    return SimpleNamespace(header=SimpleNamespace(stamp=record.stamp), pose=pose)


SCAN_RECORD = ScanRecord(
    stamp=10.0,
    angle_min=float(np.float32(-1.5)),
    angle_increment=float(np.float32(0.01)),
    ranges=np.array([1.0, np.inf, np.nan, 2.0]),
    range_min=float(np.float32(0.1)),
    range_max=80.0,
)


def test_scan_fields_become_the_record_with_no_return_readings_kept() -> None:
    record = messages.scan_record(scan_msg(SCAN_RECORD), 10.0, np.array([0.2, 0.0, 0.1]), 50.0)
    np.testing.assert_array_equal(record.ranges, SCAN_RECORD.ranges)  # inf, NaN: no return
    assert record.range_max == 50.0  # capped by source.max_valid_range_m, as the bag reader does
    assert (record.angle_min, record.angle_increment) == (-1.5, float(np.float32(0.01)))
    np.testing.assert_array_equal(record.laser_pose, [0.2, 0.0, 0.1])


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"angle_increment": math.nan}, "non-finite angle_increment"),
        ({"angle_min": -math.inf}, "non-finite angle_min"),
        ({"range_max": math.nan, "range_min": -math.inf}, "non-finite range_min, range_max"),
        ({"angle_increment": 0.0}, "angle_increment is 0"),
        ({"range_min": 5.0, "range_max": 0.0}, "range limits [5, 0] are empty"),
        ({"range_min": -1.0}, "range limits"),
    ],
)
def test_scans_that_are_not_scans_are_refused_with_one_line(
    changes: dict[str, float], words: str
) -> None:
    with pytest.raises(messages.InvalidMessage) as err:
        messages.scan_record(scan_msg(SCAN_RECORD, **changes), 10.0, np.zeros(3))
    assert words in str(err.value) and "scan stamped 10.000000" in str(err.value)
    assert "\n" not in str(err.value)


def test_odometry_with_a_nan_quaternion_is_refused() -> None:
    msg = odom_msg(OdometryRecord(stamp=3.0, pose=np.array([1.0, 2.0, 0.5])))
    assert messages.odometry_record(msg, 3.0).pose == pytest.approx([1.0, 2.0, 0.5])
    msg.pose.pose.orientation.w = math.nan
    with pytest.raises(messages.InvalidMessage, match="non-finite pose"):
        messages.odometry_record(msg, 3.0)


@pytest.mark.parametrize("stamp", [0.0, 1.5, 1137834225.713386, 41.9999999999, 7.0000000004])
def test_split_stamp_gives_whole_seconds_and_nanoseconds(stamp: float) -> None:
    secs, nsecs = messages.split_stamp(stamp)
    assert 0 <= nsecs < 1_000_000_000
    assert abs(secs + nsecs * 1e-9 - stamp) <= 1e-9 * max(1.0, abs(stamp)) + 1e-9


class _Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text: str) -> None:
        self.lines.append(("info", text))

    def warning(self, text: str) -> None:
        self.lines.append(("warning", text))

    def error(self, text: str) -> None:
        self.lines.append(("error", text))


def _simulated_records(scans: int) -> list[OdometryRecord | ScanRecord]:
    from lineslam.sim.robot import SimConfig
    from lineslam.sim.source import SimulatedSource

    source = SimulatedSource(SimConfig(scans=True, observations=False, laps=0.2))
    out: list[OdometryRecord | ScanRecord] = []
    for record in source:
        if isinstance(record, (OdometryRecord, ScanRecord)):
            out.append(record)
        if sum(isinstance(r, ScanRecord) for r in out) >= scans:
            break
    return out


def _core(log: _Log) -> NodeCore:
    config = node_config("sim")
    stamps = Stamps(to_seconds=float, from_seconds=float)
    return NodeCore(config, CoreSettings(), stamps, lambda frame: np.array([0.1, 0.0, 0.0]), log)


def test_one_odometry_message_that_completes_several_scans_publishes_each_step() -> None:
    """Scans wait for the odometry after them; when it comes, every waiting scan is a step."""
    records = _simulated_records(scans=6)
    scans = [r for r in records if isinstance(r, ScanRecord)]
    odoms = [r for r in records if isinstance(r, OdometryRecord)]
    log = _Log()
    core = _core(log)
    steps = []
    # the first odometry, then every scan, then the odometry after the last scan
    for stream, msg in (
        [(ODOM, odom_msg(odoms[0]))]
        + [(SCAN, scan_msg(s)) for s in scans]
        + [(ODOM, odom_msg(o)) for o in odoms[1:] if o.stamp >= scans[-1].stamp][:1]
    ):
        stamp = float(msg.header.stamp)
        steps.extend(core.handle(Released(stream, stamp, msg)))
    assert [s.stamp for s in steps] == [s.stamp for s in scans]
    assert core.steps == len(scans) and core.errors == 0 and not log.lines


def test_an_invalid_scan_is_dropped_with_a_warning_and_the_node_goes_on() -> None:
    records = _simulated_records(scans=3)
    log = _Log()
    core = _core(log)
    steps = []
    for record in records:
        if isinstance(record, ScanRecord):
            bad = scan_msg(record, angle_increment=math.nan)
            assert core.handle(Released(SCAN, record.stamp, bad)) == []
            msg: Any = scan_msg(record)
            stream = SCAN
        else:
            msg, stream = odom_msg(record), ODOM
        steps.extend(core.handle(Released(stream, record.stamp, msg)))
    steps.extend(core.flush())
    assert len(steps) == 3 and core.invalid == 3 and core.errors == 0
    warnings = [text for level, text in log.lines if level == "warning"]
    assert len(warnings) == 1  # rate-limited
    assert "non-finite angle_increment" in warnings[0]
    assert all(np.all(np.isfinite(s.pose)) for s in steps)


def test_the_node_profiles_are_the_sources_defaults() -> None:
    from lineslam.configure import layered_config

    assert node_config("rosbag") == layered_config("rosbag", keep_source=False)
    assert node_config("sim").association.confidence != node_config("rosbag").association.confidence
    tuned = node_config("rosbag", overrides={"map": {"min_observations": 5}})
    assert tuned.map.min_observations == 5
    with pytest.raises(Exception, match="profile must be"):
        node_config("carmen")
