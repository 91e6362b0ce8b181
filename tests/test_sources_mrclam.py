"""MRCLAM reader: counts of robot 1, barcode → subject mapping checked against the Vicon truth,
the exact arc model, and bad folders."""

from __future__ import annotations

import math
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from lineslam.errors import SourceError
from lineslam.geometry import compose, wrap_angle
from lineslam.records import MotionRecord, PointObservations, Record, TruthRecord
from lineslam.sources import SourceOptions
from lineslam.sources.mrclam import MrclamSource, arc_increment
from tests.conftest import dataset

FOLDER = "mrclam/MRCLAM_Dataset6"


def data_lines(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line and line[0] != "#"]


@pytest.fixture(scope="module")
def folder(data_dir: Path) -> Path:
    return dataset(data_dir, FOLDER)


@pytest.fixture(scope="module")
def robot1(folder: Path) -> tuple[MrclamSource, list[Record]]:
    source = MrclamSource(folder)
    with source:
        records = list(source)
    return source, records


def test_robot1_counts_and_time_order(
    folder: Path, robot1: tuple[MrclamSource, list[Record]]
) -> None:
    source, records = robot1
    counts = Counter(type(r) for r in records)
    n_odom = len(data_lines(folder / "Robot1_Odometry.dat"))
    n_meas = len(data_lines(folder / "Robot1_Measurement.dat"))
    n_truth = len(data_lines(folder / "Robot1_Groundtruth.dat"))
    assert (n_odom, n_meas, n_truth) == (61785, 1942, 49241)
    assert counts[MotionRecord] == n_odom - 1  # one increment per interval
    assert counts[TruthRecord] == n_truth
    observations = [r for r in records if isinstance(r, PointObservations)]
    kept = sum(len(r) for r in observations)
    assert kept + source.skipped["robot sighting"] + source.skipped["unknown barcode"] == n_meas
    assert source.skipped["unknown barcode"] == 1  # barcode 43 is in no Barcodes.dat row
    assert np.all(np.diff([r.stamp for r in records]) >= 0.0)
    # one record per distinct timestamp
    assert len({r.stamp for r in observations}) == len(observations)


def test_truth_map_and_ids(robot1: tuple[MrclamSource, list[Record]]) -> None:
    source, records = robot1
    assert source.truth_map is not None
    assert source.truth_map.points.shape == (15, 2)
    assert source.truth_map.point_ids.tolist() == list(range(6, 21))
    assert source.measurement_ids == "barcode"
    seen = set(
        np.concatenate([r.ids for r in records if isinstance(r, PointObservations)]).tolist()
    )
    assert seen <= set(range(6, 21))


def test_observations_agree_with_vicon_truth(robot1: tuple[MrclamSource, list[Record]]) -> None:
    """With the barcode → subject mapping right, sightings match the surveyed landmarks."""
    source, records = robot1
    assert source.truth_map is not None
    where = dict(zip(source.truth_map.point_ids.tolist(), source.truth_map.points, strict=True))
    truth = np.array([[r.stamp, *r.pose] for r in records if isinstance(r, TruthRecord)])
    dr, db = [], []
    for obs in records:
        if not isinstance(obs, PointObservations) or not truth[0, 0] < obs.stamp < truth[-1, 0]:
            continue
        i = int(np.searchsorted(truth[:, 0], obs.stamp))
        _, x, y, th = truth[i]
        assert obs.ids is not None
        for (rng, bearing), ident in zip(obs.measurements, obs.ids, strict=True):
            d = where[int(ident)] - np.array([x, y])
            dr.append(rng - math.hypot(*d))
            db.append(float(wrap_angle(bearing - (math.atan2(d[1], d[0]) - th))))
    assert len(dr) > 1000
    assert float(np.median(np.abs(dr))) < 0.1
    assert float(np.median(np.abs(db))) < 0.03


def test_motion_integrates_to_the_truth_over_a_short_stretch(
    robot1: tuple[MrclamSource, list[Record]],
) -> None:
    """Dead reckoning over 5 s stays near the Vicon track (odometry and truth share a clock)."""
    _, records = robot1
    truth = [r for r in records if isinstance(r, TruthRecord)]
    t0, t1 = truth[0].stamp + 20.0, truth[0].stamp + 25.0
    start = next(r for r in truth if r.stamp >= t0)
    pose = start.pose.copy()
    for r in records:
        if isinstance(r, MotionRecord) and start.stamp < r.stamp <= t1:
            pose = compose(pose, r.delta)
    end = next(r for r in truth if r.stamp >= t1)
    assert math.hypot(*(pose[:2] - end.pose[:2])) < 0.25


def test_covariance_defaults_and_options(folder: Path) -> None:
    source = MrclamSource(folder, SourceOptions(max_scans=2))
    with source:
        obs = [r for r in source if isinstance(r, PointObservations)]
    assert len(obs) == 2
    np.testing.assert_allclose(obs[0].covariances[0], np.diag([0.15**2, math.radians(1.0) ** 2]))
    other = MrclamSource(folder, SourceOptions(mrclam_range_sigma_m=0.5, robot=2))
    np.testing.assert_allclose(other.measurement_covariance[0, 0], 0.25)
    assert other.odometry_file.name == "Robot2_Odometry.dat"


def test_keeping_robot_sightings(folder: Path) -> None:
    source = MrclamSource(folder, drop_robots=False)
    with source:
        ids = np.concatenate([r.ids for r in source if isinstance(r, PointObservations)])
    assert set(ids.tolist()) & {2, 3, 4, 5} == {2, 3, 4, 5}
    assert len(ids) == 1942 - 1


# -- the arc model ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("v", "omega", "dt"), [(0.3, 0.8, 0.5), (0.2, -2.0, 1.0), (0.1, 1e-8, 2.0)]
)
def test_arc_increment_matches_fine_integration(v: float, omega: float, dt: float) -> None:
    steps = 20000
    pose = np.zeros(3)
    h = dt / steps
    for _ in range(steps):  # midpoint rule on the unicycle
        mid = pose[2] + 0.5 * omega * h
        pose = pose + h * np.array([v * math.cos(mid), v * math.sin(mid), omega])
    np.testing.assert_allclose(arc_increment(v, omega, dt), pose, atol=1e-9)


def test_arc_increment_limits() -> None:
    np.testing.assert_allclose(arc_increment(1.0, 0.0, 2.0), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(arc_increment(0.0, 1.0, 0.5), [0.0, 0.0, 0.5])
    # half a circle of radius 1 ends 2 m to the left
    np.testing.assert_allclose(arc_increment(1.0, 1.0, math.pi), [0.0, 2.0, math.pi], atol=1e-12)


# -- bad folders ----------------------------------------------------------------------------


@pytest.fixture
def copy(folder: Path, tmp_path: Path) -> Path:
    out = tmp_path / "MRCLAM_copy"
    out.mkdir()
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat", "Robot1_Measurement.dat"):
        shutil.copy(folder / name, out / name)
    lines = (folder / "Robot1_Odometry.dat").read_text().splitlines(keepends=True)[:300]
    (out / "Robot1_Odometry.dat").write_text("".join(lines))
    return out


def fails(path: Path, *words: str, **kwargs: object) -> None:
    with pytest.raises(SourceError) as err:
        source = MrclamSource(path, **kwargs)  # type: ignore[arg-type]
        with source:
            list(source)
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message


def test_truncated_odometry_line(copy: Path) -> None:
    odom = copy / "Robot1_Odometry.dat"
    data = odom.read_bytes()
    odom.write_bytes(data[: data.rindex(b"\t")])  # cut inside the last line
    lineno = odom.read_bytes().count(b"\n") + 1
    fails(copy, f"Robot1_Odometry.dat:{lineno}:", "2 fields, expected 3")


def test_garbage_measurements(copy: Path) -> None:
    noise = np.random.default_rng(1).integers(0, 256, 3000, dtype=np.uint8).tobytes()
    (copy / "Robot1_Measurement.dat").write_bytes(noise)
    fails(copy, "Robot1_Measurement.dat")


def test_non_numeric_and_backwards_time(copy: Path) -> None:
    odom = copy / "Robot1_Odometry.dat"
    lines = odom.read_text().splitlines()
    lines[10], lines[11] = lines[11], lines[10]
    odom.write_text("\n".join(lines) + "\n")
    fails(copy, "Robot1_Odometry.dat:12:", "not in time order")
    lines[10] = "1248444187.5 fast -0.398"
    odom.write_text("\n".join(lines) + "\n")
    fails(copy, "Robot1_Odometry.dat:11:", "'fast' is not a number")


def test_missing_pieces(copy: Path, tmp_path: Path) -> None:
    fails(tmp_path / "absent", "not a folder")
    fails(copy, "Robot3_Odometry.dat", "no such file", options=SourceOptions(robot=3))
    (copy / "Barcodes.dat").unlink()
    fails(copy, "Barcodes.dat", "no such file")


def test_subject_ids_are_detected(copy: Path) -> None:
    """A preprocessed copy with subject numbers instead of barcodes is read the same way."""
    barcodes = {int(b): int(s) for s, b in data_lines(copy / "Barcodes.dat")}
    rows = data_lines(copy / "Robot1_Measurement.dat")
    converted = [f"{t} {barcodes[int(b)]} {r} {a}" for t, b, r, a in rows if int(b) in barcodes]
    (copy / "Robot1_Measurement.dat").write_text("\n".join(converted) + "\n")
    source = MrclamSource(copy)
    assert source.measurement_ids == "subject"
    with source:
        obs = [r for r in source if isinstance(r, PointObservations)]
    assert sum(len(r) for r in obs) == 1942 - 1 - 407


def test_command_delay_and_range_dependent_noise(folder: Path) -> None:
    def first(options: SourceOptions) -> tuple[list[MotionRecord], list[PointObservations]]:
        with MrclamSource(folder, options) as source:
            records = list(source)
        motions = [r for r in records if isinstance(r, MotionRecord)][:50]
        return motions, [r for r in records if isinstance(r, PointObservations)][:20]

    plain_m, plain_o = first(SourceOptions())
    options = SourceOptions(
        mrclam_command_delay_s=0.25, mrclam_range_sigma_m=0.02, mrclam_range_sigma_per_m=0.045
    )
    late_m, late_o = first(options)
    for a, b in zip(plain_m, late_m, strict=True):
        assert b.stamp == pytest.approx(a.stamp + 0.25)
        np.testing.assert_array_equal(a.delta, b.delta)
    ranges = np.concatenate([o.measurements[:, 0] for o in late_o])
    sigma_r = np.sqrt(np.concatenate([o.covariances[:, 0, 0] for o in late_o]))
    np.testing.assert_allclose(sigma_r, 0.02 + 0.045 * ranges)
    assert np.ptp(sigma_r) > 0.01  # sightings at different ranges get different noise
    bearing = np.concatenate([o.covariances[:, 1, 1] for o in late_o])
    np.testing.assert_allclose(bearing, math.radians(1.0) ** 2)
    assert [o.stamp for o in plain_o] == [o.stamp for o in late_o]


def test_turn_and_speed_calibration_scale_the_integrated_commands(folder: Path) -> None:
    def motions(options: SourceOptions) -> list[MotionRecord]:
        with MrclamSource(folder, options) as source:
            return [r for r in source if isinstance(r, MotionRecord)][:400]

    plain = motions(SourceOptions())
    options = SourceOptions(
        mrclam_turn_scale=0.9, mrclam_turn_bias_deg_s=-0.2, mrclam_speed_scale=0.95
    )
    calibrated = motions(options)
    dt = np.diff([m.stamp for m in plain])
    turn = np.array([m.delta[2] for m in plain[1:]])
    turn_cal = np.array([m.delta[2] for m in calibrated[1:]])
    np.testing.assert_allclose(turn_cal, 0.9 * turn + math.radians(-0.2) * dt, atol=1e-12)
    # The path length per increment scales by 0.95 (its chord too, up to the changed turn).
    chord = np.hypot(*np.array([m.delta[:2] for m in plain]).T)
    chord_cal = np.hypot(*np.array([m.delta[:2] for m in calibrated]).T)
    moving = chord > 1e-4
    assert moving.sum() > 50
    np.testing.assert_allclose(chord_cal[moving], 0.95 * chord[moving], rtol=1e-3)
