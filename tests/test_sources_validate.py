"""Every reader refuses numbers that cannot be right, naming the file and the record, and
refuses what is not a regular file before reading it (issue 12, "found by mutating real files")."""

from __future__ import annotations

import math
import os
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.errors import ConfigError, LineslamError, SourceError
from lineslam.records import (
    MotionRecord,
    OdometryRecord,
    PointObservations,
    ScanRecord,
)
from lineslam.sources import open_source, read_relations, read_tum, write_bag
from lineslam.sources.validate import MAX_RANGE_M, check_record
from tests.conftest import dataset


def scan(**fields: object) -> ScanRecord:
    base: dict[str, object] = {
        "stamp": 1.0,
        "angle_min": -1.0,
        "angle_increment": 0.01,
        "ranges": np.ones(5),
        "range_min": 0.1,
        "range_max": 30.0,
    }
    base.update(fields)
    return ScanRecord(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("record", "field"),
    [
        (scan(angle_min=math.inf), "angle_min"),
        (scan(angle_min=-math.inf), "angle_min"),
        (scan(angle_increment=-math.inf), "angle_increment"),
        (scan(angle_increment=math.nan), "angle_increment"),
        (scan(angle_increment=0.0), "angle_increment"),
        (scan(range_max=math.nan), "range_max"),
        (scan(range_min=math.nan), "range_min"),
        (scan(laser_pose=np.array([math.nan, 0.0, 0.0])), "laser pose"),
        (scan(laser_pose=np.array([1e9, 0.0, 0.0])), "laser pose"),  # tf_static x = 1e9
        (scan(stamp=math.nan), "stamp"),
        (OdometryRecord(1.0, np.array([0.0, 0.0, math.nan])), "pose"),
        (OdometryRecord(1.0, np.array([1e308, 0.0, 0.0])), "pose"),
        (MotionRecord(1.0, np.array([math.inf, 0.0, 0.0])), "motion increment"),
        (MotionRecord(1.0, np.zeros(3), np.full((3, 3), math.nan)), "covariance"),
        (
            PointObservations(1.0, np.array([[math.nan, 0.1]]), np.eye(2)[None] * 0.01),
            "point measurement",
        ),
        (PointObservations(1.0, np.array([[1.0, 0.1]]), -np.eye(2)[None]), "semi-definite"),
    ],
)
def test_unusable_numbers_are_refused_naming_the_field(record: object, field: str) -> None:
    with pytest.raises(SourceError) as err:
        check_record(record, "log.clf: record 3", Counter())  # type: ignore[arg-type]
    assert "log.clf: record 3" in str(err.value)
    assert field in str(err.value)


def test_no_return_ranges_pass_and_absurd_ranges_become_no_return() -> None:
    counts: Counter[str] = Counter()
    ranges = np.array([1.0, math.inf, math.nan, -math.inf, 1e300, 2 * MAX_RANGE_M])
    out = check_record(scan(ranges=ranges, range_max=math.inf), "x", counts)
    assert isinstance(out, ScanRecord)
    np.testing.assert_array_equal(out.ranges[:4], ranges[:4])
    assert np.all(out.ranges[4:] == math.inf)
    assert sum(counts.values()) == 2


def test_bag_with_nan_odometry_is_refused_naming_the_bag_and_record(tmp_path: Path) -> None:
    """The reproduction: NaN odometry quaternions used to run and write a NaN trajectory."""
    records = [
        OdometryRecord(1.0, np.zeros(3)),
        scan(stamp=1.0),
        OdometryRecord(2.0, np.array([0.1, 0.0, math.nan])),  # a NaN yaw → NaN quaternion
        scan(stamp=2.0),
    ]
    bag = write_bag(tmp_path / "nan.bag", records)
    with pytest.raises(SourceError) as err, open_source(bag) as source:
        list(source)
    message = str(err.value)
    assert "nan.bag: record 3 (odometry at t=2.0)" in message and "θ" in message


def test_carmen_scan_with_infinite_angle_is_refused_with_the_line(tmp_path: Path) -> None:
    line = "RAWLASER1 0 -inf 3.1416 0.0175 81.9 0.01 0 3 1.0 2.0 3.0 0 5.0 host 5.0\n"
    path = tmp_path / "raw.clf"
    path.write_text(line)
    with pytest.raises(SourceError) as err, open_source(path) as source:
        list(source)
    assert "raw.clf:1:" in str(err.value)


@pytest.mark.parametrize(
    ("text", "reader"),
    [
        ("1 -1e308 0 0 0 0 0 1\n2 1 1 0 0 0 0 1\n", read_tum),
        ("1 1e308 0 0 0 0 0 1\n", read_tum),
        ("1 2 1e308 0 0 0 0 0\n", read_relations),
        ("1 2 inf 0 0 0 0 0\n", read_relations),
    ],
)
def test_trajectory_files_refuse_absurd_magnitudes(tmp_path: Path, text: str, reader) -> None:
    path = tmp_path / "f.txt"
    path.write_text(text)
    with pytest.raises(SourceError) as err:
        reader(path)
    assert "f.txt:" in str(err.value)


def test_victoria_and_mrclam_refuse_huge_ids(data_dir: Path, tmp_path: Path) -> None:
    path = tmp_path / "v.txt"
    path.write_text("ODOMETRY 0 99999999999999999999999 0.1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(SourceError) as err, open_source(path) as source:
        list(source)
    assert "v.txt:1" in str(err.value)
    src = dataset(data_dir, "mrclam/MRCLAM_Dataset6")
    folder = tmp_path / "MRCLAM"
    folder.mkdir()
    for f in src.iterdir():
        if f.name.startswith("Robot1_") or f.name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
            lines = f.read_text().splitlines()[:400]
            (folder / f.name).write_text("\n".join(lines) + "\n")
    meas = folder / "Robot1_Measurement.dat"
    rows = meas.read_text().splitlines()
    data_row = next(i for i, r in enumerate(rows) if r.strip() and not r.startswith("#"))
    t, _, r, b = rows[data_row].split()
    rows[data_row] = f"{t} 99999999999999999999999 {r} {b}"
    meas.write_text("\n".join(rows) + "\n")
    with pytest.raises(SourceError) as err, open_source(folder) as source:
        list(source)
    assert "Robot1_Measurement.dat" in str(err.value)


# -- not regular files -------------------------------------------------------------------------


def _never_blocks(call, timeout_s: float = 10.0) -> BaseException | None:
    """Run ``call`` in a thread; fail the test if it is still reading after ``timeout_s``."""
    box: list[BaseException | None] = [None]

    def target() -> None:
        try:
            call()
        except BaseException as err:
            box[0] = err

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), "reading a FIFO or /dev/zero blocked"
    return box[0]


def _open_all(path: Path) -> None:
    with open_source(path) as source:
        list(source)


@pytest.mark.parametrize("name", ["log.clf", "log.bag", "log.txt", "x.mcap"])
@pytest.mark.parametrize("special", ["fifo", "devzero"])
def test_fifos_and_devices_are_refused_before_reading(
    tmp_path: Path, name: str, special: str
) -> None:
    path = tmp_path / name
    if special == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to("/dev/zero")
    err = _never_blocks(lambda: _open_all(path))
    assert isinstance(err, SourceError), err
    assert "not a regular file" in str(err) and name in str(err)


def test_special_files_inside_bag_and_mrclam_folders_are_refused(tmp_path: Path) -> None:
    bag = tmp_path / "bag2"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (bag / "bag2_0.db3").symlink_to("/dev/zero")
    err = _never_blocks(lambda: _open_all(bag))
    assert isinstance(err, SourceError) and "bag2_0.db3" in str(err)
    mrclam = tmp_path / "mrclam"
    mrclam.mkdir()
    os.mkfifo(mrclam / "Robot1_Odometry.dat")
    (mrclam / "Robot1_Measurement.dat").write_text("")
    err = _never_blocks(lambda: _open_all(mrclam))
    assert isinstance(err, SourceError) and "Robot1_Odometry.dat" in str(err)


def test_config_fifo_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    os.mkfifo(path)
    err = _never_blocks(lambda: load_config(path))
    assert isinstance(err, ConfigError) and "config.yaml" in str(err)


# -- config ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        "source: {start: .inf}\n",
        "source: {end: .nan}\n",
        "source: {max_valid_range_m: .inf}\n",
        "association: {max_segment_gap_m: .inf}\n",
        "map: {min_observations: !!int 3.5}\n",
        "a: " + "[" * 5000 + "]" * 5000 + "\n",
        "a: &x [*x]\n",
    ],
)
def test_bad_config_values_are_one_line_config_errors(tmp_path: Path, text: str) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert "config.yaml" in str(err.value) and "\n" not in str(err.value)


def test_error_messages_are_one_line_even_when_the_input_holds_line_breaks() -> None:
    err = SourceError("bag: topic /odom has type nav_msgs/msg/Odometry\nRIHS01_3cc9, expected")
    assert "\n" not in str(err) and "RIHS01_3cc9" in str(err)
    assert isinstance(err, LineslamError)


@pytest.mark.parametrize("special", ["fifo", "devzero"])
def test_optional_mrclam_ground_truth_that_is_not_a_file_is_refused(
    data_dir: Path, tmp_path: Path, special: str
) -> None:
    """Found by the fuzzer: the optional Robot1_Groundtruth.dat as a FIFO hung, as a link to
    /dev/zero ran out of memory."""
    src = dataset(data_dir, "mrclam/MRCLAM_Dataset6")
    folder = tmp_path / "MRCLAM"
    folder.mkdir()
    for name in ("Robot1_Odometry.dat", "Robot1_Measurement.dat", "Barcodes.dat",
                 "Landmark_Groundtruth.dat"):  # fmt: skip
        lines = (src / name).read_text().splitlines()[:300]
        (folder / name).write_text("\n".join(lines) + "\n")
    truth = folder / "Robot1_Groundtruth.dat"
    if special == "fifo":
        os.mkfifo(truth)
    else:
        truth.symlink_to("/dev/zero")
    err = _never_blocks(lambda: _open_all(folder))
    assert isinstance(err, SourceError) and "Robot1_Groundtruth.dat" in str(err)
