"""CARMEN reader: the shared logs parse to their documented counts; bad logs fail with one line."""

from __future__ import annotations

import gzip
import math
import os
from pathlib import Path

import numpy as np
import pytest

from lineslam.errors import SourceError
from lineslam.geometry import between
from lineslam.records import OdometryRecord, Record, ScanRecord, TruthRecord
from lineslam.sources import SourceOptions
from lineslam.sources.carmen import CarmenSource
from tests.conftest import dataset

INTEL = "intel-lab/intel-raw.clf"
FREIBURG = "freiburg-079/freiburg-079-corrected.log.gz"


def read(path: Path, **options: object) -> list[Record]:
    with CarmenSource(path, SourceOptions(**options)) as source:
        return list(source)


def scans(records: list[Record]) -> list[ScanRecord]:
    return [r for r in records if isinstance(r, ScanRecord)]


def stamps(records: list[Record]) -> np.ndarray:
    return np.array([r.stamp for r in records])


def assert_one_line_error(err: pytest.ExceptionInfo[SourceError], name: str, *words: str) -> None:
    message = str(err.value)
    assert "\n" not in message
    assert name in message
    for word in words:
        assert word in message, message


@pytest.fixture(scope="module")
def intel(data_dir: Path) -> list[Record]:
    return read(dataset(data_dir, INTEL))


@pytest.fixture(scope="module")
def freiburg_source(data_dir: Path) -> tuple[CarmenSource, list[Record]]:
    source = CarmenSource(dataset(data_dir, FREIBURG))
    with source:
        records = list(source)
    return source, records


# -- the shared logs ---------------------------------------------------------------------------


def test_intel_has_910_scans_of_180_beams_in_time_order(intel: list[Record]) -> None:
    s = scans(intel)
    assert len(s) == 910
    assert {r.ranges.shape[0] for r in s} == {180}
    assert s[0].stamp == 976052890.244111
    assert s[-1].stamp == 976055541.103089
    assert np.all(np.diff(stamps(intel)) >= 0.0)
    # 180 beams over 180°: −90° … +89°, 1° apart; the laser at the robot centre
    assert s[0].angle_min == pytest.approx(-math.pi / 2)
    assert s[0].angle_increment == pytest.approx(math.radians(1.0))
    assert np.degrees(s[0].bearings[-1]) == pytest.approx(89.0)
    assert all(np.array_equal(r.laser_pose, np.zeros(3)) for r in s)


def test_intel_no_return_readings_are_invalid(intel: list[Record]) -> None:
    s = scans(intel)
    invalid = sum(int(np.sum((r.ranges >= r.range_max) | (r.ranges <= r.range_min))) for r in s)
    assert invalid == 4172
    at_code = sum(int(np.sum(r.ranges == 81.83)) for r in s)
    assert at_code == 4172
    valid_max = max(float(r.ranges[r.ranges < r.range_max].max()) for r in s)
    assert valid_max < 30.0


def test_intel_each_scan_follows_its_odometry_pose(intel: list[Record]) -> None:
    odometry = [r for r in intel if isinstance(r, OdometryRecord)]
    assert len(odometry) == 910
    for odom, scan in zip(intel[0::2], intel[1::2], strict=True):
        assert isinstance(odom, OdometryRecord) and isinstance(scan, ScanRecord)
        assert odom.stamp == scan.stamp
    poses = np.array([r.pose for r in odometry])
    path = float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T)))
    assert path == pytest.approx(501.1, abs=0.1)


def test_freiburg_has_4791_scans_of_360_beams(
    freiburg_source: tuple[CarmenSource, list[Record]],
) -> None:
    source, records = freiburg_source
    s = scans(records)
    assert len(s) == 4791
    assert {r.ranges.shape[0] for r in s} == {360}
    assert s[0].angle_increment == pytest.approx(math.radians(0.5))
    assert np.all(np.diff(stamps(records)) >= 0.0)
    assert s[-1].stamp - s[0].stamp == pytest.approx(1061.3, abs=0.1)
    # the corrected ODOM copies with zero / garbage stamps are dropped, not mis-sorted
    assert source.skipped["ODOM with zero timestamp"] == 4772
    assert source.skipped["ODOM out of time order"] == 19
    assert source.skipped["NEFF"] == 4791
    assert all(r.stamp > 0.01 for r in records)
    # the 81.91 m no-return code is invalid
    assert all(np.all(r.ranges[r.ranges > 81.0] >= r.range_max) for r in s)


def test_freiburg_scan_poses_trace_the_documented_path(
    freiburg_source: tuple[CarmenSource, list[Record]],
) -> None:
    _, records = freiburg_source
    poses = []
    last: OdometryRecord | None = None
    for record in records:
        if isinstance(record, OdometryRecord):
            last = record
        elif isinstance(record, ScanRecord):
            assert last is not None and last.stamp == record.stamp
            poses.append(last.pose)
    xy = np.array(poses)[:, :2]
    assert float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) == pytest.approx(422.0, abs=1.0)


def test_window_and_max_scans(data_dir: Path) -> None:
    path = dataset(data_dir, INTEL)
    t0 = 976052890.244111
    records = read(path, start=t0 + 100.0, end=t0 + 200.0)
    assert records and all(t0 + 100.0 <= r.stamp <= t0 + 200.0 for r in records)
    limited = read(path, max_scans=7)
    assert len(scans(limited)) == 7
    assert isinstance(limited[-1], ScanRecord)


def test_max_valid_range_lowers_range_max(data_dir: Path) -> None:
    s = scans(read(dataset(data_dir, INTEL), max_scans=3, max_valid_range_m=5.0))
    assert all(r.range_max == 5.0 for r in s)


def open_paths() -> set[str]:
    fds = Path("/proc/self/fd")
    if not fds.is_dir():
        pytest.skip("needs /proc to list open files")
    out = set()
    for fd in fds.iterdir():
        try:
            out.add(os.readlink(fd))
        except OSError:
            continue
    return out


def test_closing_the_source_stops_the_pass_and_closes_the_file(data_dir: Path) -> None:
    path = dataset(data_dir, INTEL)
    source = CarmenSource(path)
    with source:
        it = iter(source)
        next(it)
        assert str(path.resolve()) in open_paths()
    assert str(path.resolve()) not in open_paths()
    with pytest.raises(StopIteration):
        next(it)
    with CarmenSource(path, SourceOptions(max_scans=1)) as limited:
        assert len(list(limited)) == 2
        assert str(path.resolve()) not in open_paths()  # closed as soon as the window ends
    with source:  # a new pass starts from the beginning
        assert next(iter(source)).stamp == 976052890.244111


# -- other message types (synthetic lines) --------------------------------------------------


def write_log(tmp_path: Path, lines: list[str], name: str = "log.clf") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def flaser(stamp: float, n: int = 4, pose: str = "1 2 0.5", kind: str = "FLASER") -> str:
    ranges = " ".join(["1.5"] * n)
    return f"{kind} {n} {ranges} {pose} {pose} {stamp} host {stamp}"


def test_robotlaser_laser_pose_is_robot_to_laser(tmp_path: Path) -> None:
    robot, laser = (1.0, 2.0, 0.3), (1.2, 2.1, 0.4)
    ranges = "1.0 2.0 50.0"
    line = (
        f"ROBOTLASER1 0 -1.5 3.0 1.0 50.0 0.01 0 3 {ranges} 2 7 8 "
        f"{' '.join(map(str, laser))} {' '.join(map(str, robot))} 0.1 0.2 0.5 0.3 0.0 "
        "10.5 host 10.6"
    )
    records = read(write_log(tmp_path, ["# header", line]))
    odom, scan = records
    assert isinstance(odom, OdometryRecord) and isinstance(scan, ScanRecord)
    assert odom.stamp == scan.stamp == 10.5
    np.testing.assert_allclose(odom.pose, robot)
    np.testing.assert_allclose(scan.laser_pose, between(robot, laser), atol=1e-12)
    assert (scan.angle_min, scan.angle_increment, scan.range_max) == (-1.5, 1.0, 50.0)
    assert int(np.sum(scan.ranges >= scan.range_max)) == 1


def test_rawlaser_rlaser_odom_truepos(tmp_path: Path) -> None:
    lines = [
        "RAWLASER1 0 -1.0 2.0 0.5 20.0 0.01 0 5 1 2 3 4 5 0 1.0 host 1.0",
        flaser(2.0, kind="RLASER"),
        "ODOM 1 2 0.1 0 0 0 3.0 host 3.0",
        "TRUEPOS 5 6 0.2 1 2 0.1 4.0 host 4.0",
        "PARAM robot_length 0.5 0.5 host 0.5",
        "SOMETHINGNEW 1 2 3",
    ]
    source = CarmenSource(write_log(tmp_path, lines))
    with source:
        records = list(source)
    kinds = [type(r) for r in records]
    assert kinds == [ScanRecord, OdometryRecord, ScanRecord, OdometryRecord, TruthRecord]
    raw, rear = scans(records)
    assert raw.ranges.shape == (5,) and raw.range_max == 20.0
    assert rear.laser_pose[2] == pytest.approx(math.pi)
    np.testing.assert_allclose(records[-1].pose, [5, 6, 0.2])  # type: ignore[union-attr]
    assert source.skipped == {"PARAM": 1, "SOMETHINGNEW": 1}


def test_odd_beam_counts_cover_both_ends(tmp_path: Path) -> None:
    (scan,) = scans(read(write_log(tmp_path, [flaser(1.0, n=181)])))
    assert np.degrees(scan.bearings[[0, -1]]) == pytest.approx([-90.0, 90.0])


def test_small_disorder_is_sorted_and_late_odometry_dropped(tmp_path: Path) -> None:
    lines = [
        flaser(10.0),
        "ODOM 0 0 0 0 0 0 9.7 host 9.7",  # 0.3 s late: sorted into place
        flaser(12.0),
        flaser(14.0),
        "ODOM 0 0 0 0 0 0 5.0 host 5.0",  # far too late: dropped
        "ODOM 0 0 0 0 0 0 0 host 0",  # unset time: skipped
        flaser(15.0),
    ]
    source = CarmenSource(write_log(tmp_path, lines))
    with source:
        records = list(source)
    assert [r.stamp for r in records][:3] == [9.7, 10.0, 10.0]
    assert np.all(np.diff(stamps(records)) >= 0)
    assert source.skipped["ODOM out of time order"] == 1
    assert source.skipped["ODOM with zero timestamp"] == 1


def test_late_laser_is_an_error(tmp_path: Path) -> None:
    path = write_log(tmp_path, [flaser(10.0), flaser(12.0), flaser(14.0), flaser(5.0)])
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, "log.clf:4", "FLASER", "out of time order")


# -- bad input -----------------------------------------------------------------------------


def test_log_cut_short_keeps_every_complete_line_with_a_warning(
    data_dir: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """`head -c -500 intel-raw.clf`: the robot lost power; the last, partial FLASER is skipped
    with a warning naming the line, and every complete scan is read."""
    data = dataset(data_dir, INTEL).read_bytes()
    cut = tmp_path / "intel-raw.clf"
    cut.write_bytes(data[:-500])
    complete = cut.read_bytes().count(b"\n")
    full_scans = len(scans(read(dataset(data_dir, INTEL))))
    with caplog.at_level("WARNING"):
        got = scans(read(cut))
    assert len(got) == full_scans - 1
    assert any(f"intel-raw.clf:{complete + 1}:" in r.getMessage() for r in caplog.records)


def test_corrupt_line_in_the_middle_names_the_line_or_is_skipped(
    data_dir: Path, tmp_path: Path
) -> None:
    lines = dataset(data_dir, INTEL).read_bytes().splitlines(keepends=True)
    bad = 20  # a FLASER line, 0-based
    assert lines[bad].startswith(b"FLASER")
    lines[bad] = b" ".join(lines[bad].split()[:-30]) + b"\n"
    path = tmp_path / "intel-raw.clf"
    path.write_bytes(b"".join(lines))
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, f"intel-raw.clf:{bad + 1}:", "FLASER has", "header says 180")
    source = CarmenSource(path, SourceOptions(skip_bad_records=True))
    with source:
        got = scans(list(source))
    assert len(got) == len(scans(read(dataset(data_dir, INTEL)))) - 1
    assert source.skipped["bad FLASER record"] == 1


def test_truncated_gzip_keeps_what_was_read(data_dir: Path, tmp_path: Path) -> None:
    data = dataset(data_dir, FREIBURG).read_bytes()
    cut = tmp_path / "freiburg.log.gz"
    cut.write_bytes(data[:50_000])
    source = CarmenSource(cut)
    with source:
        got = scans(list(source))
    assert got, "the scans before the cut are kept"
    assert source.skipped["truncated end of the log"] == 1


@pytest.mark.parametrize(
    ("field", "value"),
    [(2, "inf"), (2, "-inf"), (4, "-inf"), (4, "0"), (4, "nan"), (5, "nan")],
)
def test_rawlaser_header_that_is_not_finite_is_refused_with_the_line(
    tmp_path: Path, field: int, value: str
) -> None:
    tokens = "RAWLASER1 0 -1.5708 3.1416 0.0175 81.9 0.01 0 3 1.0 2.0 3.0 0 5.0 host 5.0".split()
    tokens[field] = value
    path = tmp_path / "raw.clf"
    path.write_text(
        "RAWLASER1 0 -1.5708 3.1416 0.0175 81.9 0.01 0 3 1.0 2.0 3.0 0 4.0 h 4.0\n"
        + " ".join(tokens)
        + "\n"
    )
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, "raw.clf:2:", "RAWLASER1")


def test_not_gzip_at_all(tmp_path: Path) -> None:
    path = tmp_path / "fake.log.gz"
    path.write_text(flaser(1.0))
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, "fake.log.gz", "cannot read")


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "noise.clf"
    path.write_bytes(np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, "noise.clf")


@pytest.mark.parametrize(
    ("line", "words"),
    [
        (flaser(1.0).replace("FLASER 4", "FLASER 6", 1), ["FLASER has 4 ranges, header says 6"]),
        (flaser(1.0).replace("FLASER 4", "FLASER four", 1), ["'four' is not an integer"]),
        (flaser(1.0).replace("1.5", "1.5x", 1), ["range field 1 '1.5x' is not a number"]),
        (flaser(1.0).replace("1 2 0.5", "1 nan 0.5", 1), ["laser pose", "not finite"]),
        ("ODOM 1 2 0.1 0 0 3.0 host 3.0", ["ODOM has 9 fields, expected 10"]),
        ("ROBOTLASER1 0 -1.5 3.0 1.0 50.0 0.01 0 3 1 2 3 0 1 2", ["ROBOTLASER1 has 15 fields"]),
    ],
)
def test_corrupt_lines(tmp_path: Path, line: str, words: list[str]) -> None:
    path = write_log(tmp_path, ["# comment", line])
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, "log.clf:2:", *words)


def test_log_without_messages(tmp_path: Path) -> None:
    path = write_log(tmp_path, ["# only a header", "PARAM a b 1 host 1"])
    with pytest.raises(SourceError) as err:
        read(path)
    assert_one_line_error(err, "log.clf", "not a CARMEN log")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SourceError) as err:
        CarmenSource(tmp_path / "absent.clf")
    assert_one_line_error(err, "absent.clf", "no such file")


def test_gzip_of_a_synthetic_log_reads_like_the_text(tmp_path: Path) -> None:
    lines = [flaser(1.0), flaser(2.0)]
    text = write_log(tmp_path, lines)
    packed = tmp_path / "log.clf.gz"
    with gzip.open(packed, "wt") as fh:
        fh.write("\n".join(lines) + "\n")
    a, b = read(text), read(packed)
    assert [r.stamp for r in a] == [r.stamp for r in b]
    assert all(np.array_equal(x.ranges, y.ranges) for x, y in zip(scans(a), scans(b), strict=True))
