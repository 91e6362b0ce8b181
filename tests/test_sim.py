"""Tests of the simulated world: determinism, noise statistics, geometry and driven mode."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TypeVar

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import stats

from lineslam.features.lines import LINE_MODEL
from lineslam.geometry import (
    between,
    line_residual,
    observe_line,
    transform_points,
    wrap_angle,
)
from lineslam.records import (
    IntArray,
    LineObservations,
    OdometryRecord,
    Record,
    ScanRecord,
    TruthRecord,
)
from lineslam.sim import (
    SimConfig,
    SimulatedRobot,
    SimulatedSource,
    Wall,
    World,
    default_route,
    default_world,
    line_fit_covariance,
    true_trajectory,
)

T = TypeVar("T")


def _of_type(records: Iterable[Record], kind: type[T]) -> list[T]:
    return [r for r in records if isinstance(r, kind)]


def _ids(obs: LineObservations) -> IntArray:
    assert obs.truth_ids is not None
    return obs.truth_ids


def _poses(records: Iterable[Record], kind: type[TruthRecord] | type[OdometryRecord]) -> np.ndarray:
    return np.array([r.pose for r in _of_type(records, kind)])


def _assert_same_records(a: list[Record], b: list[Record]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert type(ra) is type(rb)
        for name in type(ra).__slots__:
            va, vb = getattr(ra, name), getattr(rb, name)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb)
            else:
                assert va == vb


@pytest.fixture(scope="module")
def default_records() -> list[Record]:
    return list(SimulatedSource(SimConfig(scans=True)))


# ---------------------------------------------------------------------------------------------
# Determinism and record layout
# ---------------------------------------------------------------------------------------------


def test_same_seed_gives_identical_records_and_reiteration_is_identical() -> None:
    config = SimConfig(seed=7, scans=True, clutter_rate=0.5, max_steps=60)
    source = SimulatedSource(config)
    first = list(source)
    _assert_same_records(first, list(source))
    _assert_same_records(first, list(SimulatedSource(config)))


def test_different_seed_changes_odometry_but_not_truth() -> None:
    a = list(SimulatedSource(SimConfig(seed=1, max_steps=80)))
    b = list(SimulatedSource(SimConfig(seed=2, max_steps=80)))
    np.testing.assert_array_equal(_poses(a, TruthRecord), _poses(b, TruthRecord))
    assert not np.allclose(_poses(a, OdometryRecord)[1:], _poses(b, OdometryRecord)[1:])


def test_record_order_and_stamps(default_records: list[Record]) -> None:
    config = SimConfig(scans=True)
    kinds = [TruthRecord, OdometryRecord, ScanRecord, LineObservations]
    assert len(default_records) % 4 == 0
    for k in range(len(default_records) // 4):
        group = default_records[4 * k : 4 * k + 4]
        assert [type(r) for r in group] == kinds
        expected = config.start_stamp + k * config.dt_s
        assert all(r.stamp == pytest.approx(expected, abs=1e-9) for r in group)


def test_noise_streams_are_independent() -> None:
    base = list(SimulatedSource(SimConfig(seed=4, max_steps=50)))
    other = list(SimulatedSource(SimConfig(seed=4, max_steps=50, clutter_rate=2.0, scans=True)))
    np.testing.assert_array_equal(_poses(base, OdometryRecord), _poses(other, OdometryRecord))
    for lo, hi in zip(
        _of_type(base, LineObservations), _of_type(other, LineObservations), strict=True
    ):
        real = _ids(hi) >= 0
        np.testing.assert_array_equal(lo.lines, hi.lines[real])
    assert sum(int(np.sum(_ids(o) < 0)) for o in _of_type(other, LineObservations)) > 0


def test_flags_select_record_kinds() -> None:
    records = list(SimulatedSource(SimConfig(max_steps=5, observations=False)))
    assert {type(r) for r in records} == {TruthRecord, OdometryRecord}


def test_default_run_is_a_few_hundred_steps() -> None:
    # How fast it is belongs in benchmarks/ (no timed tests: these machines are noisy).
    records = list(SimulatedSource())
    steps = len(_of_type(records, TruthRecord)) - 1
    assert 300 <= steps <= 900


# ---------------------------------------------------------------------------------------------
# Odometry
# ---------------------------------------------------------------------------------------------


def test_odometry_starts_at_truth_and_drifts() -> None:
    errors = []
    for seed in range(8):
        records = list(SimulatedSource(SimConfig(seed=seed, observations=False)))
        truth, odom = _poses(records, TruthRecord), _poses(records, OdometryRecord)
        np.testing.assert_array_equal(odom[0], truth[0])
        errors.append(np.linalg.norm(odom[:, :2] - truth[:, :2], axis=1))
    rms = np.sqrt(np.mean(np.array(errors) ** 2, axis=0))
    assert rms[10] < rms[100] < rms[300] < rms[-1]


def test_odometry_increment_errors_have_the_configured_covariance() -> None:
    config = SimConfig(seed=11, laps=20.0, max_steps=2000, observations=False)
    records = list(SimulatedSource(config))
    truth, odom = _poses(records, TruthRecord), _poses(records, OdometryRecord)
    assert truth.shape[0] == 2001
    errors = np.array(
        [between(odom[k], odom[k + 1]) - between(truth[k], truth[k + 1]) for k in range(2000)]
    )
    errors[:, 2] = wrap_angle(errors[:, 2])
    cov = np.cov(errors.T)
    expected = config.odometry_covariance
    np.testing.assert_allclose(np.diag(cov), np.diag(expected), rtol=0.10)
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.all(np.abs(corr[~np.eye(3, dtype=bool)]) < 0.08)
    assert np.all(np.abs(errors.mean(axis=0)) < 4.0 * np.sqrt(np.diag(expected) / 2000))


# ---------------------------------------------------------------------------------------------
# Line observations
# ---------------------------------------------------------------------------------------------


def test_line_observation_errors_are_chi2_with_two_dof(default_records: list[Record]) -> None:
    world = default_world()
    nis = []
    truth = _of_type(default_records, TruthRecord)
    for pose_record, obs in zip(truth, _of_type(default_records, LineObservations), strict=True):
        for z, cov, wall in zip(obs.lines, obs.covariances, _ids(obs), strict=True):
            h, _, _ = observe_line(pose_record.pose, world.lines[wall])
            r, _ = line_residual(z, h)
            nis.append(float(r @ np.linalg.solve(cov, r)))
    values = np.array(nis)
    assert values.size > 2000
    assert np.mean(values) == pytest.approx(2.0, rel=0.06)
    assert np.mean(values > stats.chi2.ppf(0.95, 2)) == pytest.approx(0.05, abs=0.012)


def test_observations_are_normalized_with_endpoints_on_the_line(
    default_records: list[Record],
) -> None:
    for obs in _of_type(default_records, LineObservations):
        assert np.all(obs.lines[:, 0] >= 0.0)
        assert np.all((obs.lines[:, 1] > -np.pi) & (obs.lines[:, 1] <= np.pi))
        for line, ends in zip(obs.lines, obs.endpoints, strict=True):
            normal = np.array([np.cos(line[1]), np.sin(line[1])])
            np.testing.assert_allclose(ends @ normal, line[0], atol=1e-9)
            assert np.linalg.norm(ends[1] - ends[0]) >= SimConfig().min_length_m


def test_line_fit_covariance_matches_a_least_squares_fit() -> None:
    rng = np.random.default_rng(3)
    true_line = np.array([2.0, 0.7])
    normal = np.array([np.cos(true_line[1]), np.sin(true_line[1])])
    direction = np.array([-normal[1], normal[0]])
    along = np.linspace(0.5, 2.5, 25)  # off-centre from the normal's foot: ρ and φ correlate
    sigma = 0.02
    fits = []
    for _ in range(4000):
        points = true_line[0] * normal + along[:, None] * direction
        points = points + rng.normal(0.0, sigma, size=along.shape)[:, None] * normal
        centroid = points.mean(axis=0)
        _, _, vt = np.linalg.svd(points - centroid)
        n = vt[1] * np.sign(vt[1] @ normal)
        fits.append([n @ centroid, np.arctan2(n[1], n[0])])
    empirical = np.cov(np.array(fits).T)
    np.testing.assert_allclose(empirical, line_fit_covariance(along, sigma), rtol=0.08)


def test_walls_behind_the_robot_are_observed(default_records: list[Record]) -> None:
    world = default_world()
    first = _of_type(default_records, LineObservations)[0]
    west = world.names.index("outer_west")  # behind the start pose, which faces +x
    assert west in _ids(first)
    ends = first.endpoints[list(_ids(first)).index(west)]
    assert np.all(ends[:, 0] < 0.0)


def test_robot_crosses_the_infinite_line_of_an_observed_wall(
    default_records: list[Record],
) -> None:
    world = default_world()
    truth = _of_type(default_records, TruthRecord)
    observations = _of_type(default_records, LineObservations)
    signed = np.array([LINE_MODEL.predict(t.pose, world.lines)[0][:, 0] for t in truth])  # (k, n)
    crossed = [
        wall
        for wall in range(len(world))
        if np.any(signed[:, wall] > 0.0) and np.any(signed[:, wall] < 0.0)
    ]
    assert crossed
    # Some crossed wall is observed from both sides: its observed φ flips by π.
    both_sides = []
    for wall in crossed:
        sides = {
            bool(signed[k, wall] > 0.0) for k, obs in enumerate(observations) if wall in _ids(obs)
        }
        if sides == {True, False}:
            both_sides.append(wall)
    assert both_sides


# ---------------------------------------------------------------------------------------------
# World, ray casting and scans
# ---------------------------------------------------------------------------------------------


def test_ray_casting_against_a_hand_made_wall() -> None:
    world = World([Wall((2.0, -1.0), (2.0, 1.0), "w")])
    angles = np.array([0.0, np.arctan2(0.5, 2.0), np.pi, np.pi / 4, 0.0])
    ranges, labels = world.cast_rays([0.0, 0.0], angles[:4], max_range=10.0)
    np.testing.assert_allclose(ranges[:2], [2.0, np.hypot(2.0, 0.5)], rtol=0, atol=1e-12)
    assert ranges[0] == 2.0
    np.testing.assert_array_equal(labels, [0, 0, -1, -1])
    assert np.isinf(ranges[2]) and np.isinf(ranges[3])
    short, short_labels = world.cast_rays([0.0, 0.0], [0.0], max_range=1.5)
    assert np.isinf(short[0]) and short_labels[0] == -1


def test_ray_casting_returns_the_nearest_wall() -> None:
    world = World([Wall((3.0, -1.0), (3.0, 1.0), "far"), Wall((1.0, -1.0), (1.5, 1.0), "near")])
    ranges, labels = world.cast_rays([0.0, 0.0], [0.0])
    assert labels[0] == 1
    assert ranges[0] == pytest.approx(1.25, abs=1e-12)


def test_beam_label_is_minus_one_exactly_where_range_is_inf(
    default_records: list[Record],
) -> None:
    scans = _of_type(default_records, ScanRecord)
    assert scans
    for scan in scans:
        assert scan.beam_labels is not None
        np.testing.assert_array_equal(scan.beam_labels == -1, np.isinf(scan.ranges))
    all_ranges = np.concatenate([s.ranges for s in scans])
    assert np.any(np.isinf(all_ranges)) and np.any(np.isfinite(all_ranges))


def test_scan_ranges_have_the_configured_noise(default_records: list[Record]) -> None:
    world = default_world()
    truth = _of_type(default_records, TruthRecord)
    errors = []
    for pose_record, scan in list(zip(truth, _of_type(default_records, ScanRecord), strict=True))[
        ::10
    ]:
        true_ranges, _ = world.cast_rays(
            pose_record.pose[:2], pose_record.pose[2] + scan.bearings, scan.range_max
        )
        hit = np.isfinite(true_ranges)
        errors.append(scan.ranges[hit] - true_ranges[hit])
    e = np.concatenate(errors)
    assert np.std(e) == pytest.approx(SimConfig().range_sigma_m, rel=0.05)


def test_default_world_is_a_room_with_distinct_lines() -> None:
    world = default_world()
    assert 12 <= len(world) <= 20
    extent = world.walls.reshape(-1, 2).max(axis=0) - world.walls.reshape(-1, 2).min(axis=0)
    np.testing.assert_allclose(extent, [12.0, 9.0])
    truth_map = world.truth_map()
    np.testing.assert_array_equal(truth_map.lines, world.lines)
    np.testing.assert_array_equal(truth_map.segments, world.walls)
    for (p, q), line in zip(world.walls, world.lines, strict=True):
        normal = np.array([np.cos(line[1]), np.sin(line[1])])
        np.testing.assert_allclose([p @ normal, q @ normal], line[0], atol=1e-9)


def test_world_rejects_collinear_walls() -> None:
    with pytest.raises(ValueError, match="one line"):
        World([Wall((0.0, 1.0), (2.0, 1.0), "a"), Wall((1.0, 1.0), (3.0, 1.0), "b")])


def test_route_is_closed_and_clear_of_walls() -> None:
    world = default_world()
    route = default_route()
    assert 25.0 <= route.length <= 35.0
    trajectory = true_trajectory(SimConfig())
    np.testing.assert_allclose(trajectory[-1], trajectory[0], atol=1e-9)
    dense = route.poses_at(np.linspace(0.0, route.length, 4000))
    assert world.distances(dense[:, :2]).min() >= 0.3
    assert world.distances(trajectory[:, :2]).min() >= 0.3
    steps = np.linalg.norm(np.diff(trajectory[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.15, rtol=0.01)  # speed · dt, ~constant
    # Smooth: heading changes little per step, and it visits both halves of the room.
    assert np.max(np.abs(wrap_angle(np.diff(trajectory[:, 2])))) < np.deg2rad(12.0)
    assert trajectory[:, 0].min() < 4.0 < trajectory[:, 0].max()


def test_truth_does_not_depend_on_the_seed() -> None:
    np.testing.assert_array_equal(
        true_trajectory(SimConfig(seed=0)), true_trajectory(SimConfig(seed=99))
    )


# ---------------------------------------------------------------------------------------------
# Driven mode
# ---------------------------------------------------------------------------------------------


def test_simulated_robot_moves_and_reports_an_instant() -> None:
    robot = SimulatedRobot(default_world(), SimConfig(), np.random.default_rng(0))
    records = robot.step(0.3, 0.0, 1.0)
    assert [type(r) for r in records] == [TruthRecord, OdometryRecord, ScanRecord, LineObservations]
    np.testing.assert_allclose(robot.pose, [0.3, 0.0, 0.0], atol=1e-12)
    assert all(r.stamp == SimConfig().start_stamp + 1.0 for r in records)


def test_simulated_robot_refuses_to_move_through_a_wall() -> None:
    world = default_world()
    # Facing the upper partition piece (x = 4.3) from 0.5 m away.
    robot = SimulatedRobot(world, SimConfig(), start_pose=(3.8, 2.0, 0.0))
    robot.step(1.0, 0.2, 2.0)  # would end 1.5 m beyond the wall
    np.testing.assert_allclose(robot.pose[:2], [3.8, 2.0])
    assert robot.pose[2] == pytest.approx(0.4)  # turning in place is allowed
    robot.step(1.0, 0.0, 0.1)  # 0.1 m more would leave 0.2 m: still allowed at radius 0.2
    assert robot.pose[0] == pytest.approx(3.8 + 0.1 * np.cos(0.4))
    robot.step(-1.0, 0.0, 1.0)  # backing away is fine
    assert robot.pose[0] < 3.8
    assert world.distances(robot.pose[:2]).min() >= SimConfig().robot_radius_m


def test_simulated_robot_odometry_is_exact_when_standing_still() -> None:
    robot = SimulatedRobot(default_world(), SimConfig(seed=3))
    robot.step(0.3, 0.1, 0.5)
    before = robot.odometry_pose
    robot.step(0.0, 0.0, 0.5)
    np.testing.assert_array_equal(robot.odometry_pose, before)


def test_simulated_robot_observations_match_the_world() -> None:
    world = default_world()
    robot = SimulatedRobot(world, SimConfig(), np.random.default_rng(5), start_pose=(6.0, 0.0, 1.0))
    truth, _, scan, obs = robot.observe()
    assert isinstance(truth, TruthRecord) and isinstance(obs, LineObservations)
    assert isinstance(scan, ScanRecord)
    assert len(obs) > 3
    for z, wall in zip(obs.lines, _ids(obs), strict=True):
        h, _, _ = observe_line(truth.pose, world.lines[wall])
        r, _ = line_residual(z, h)
        assert abs(r[0]) < 0.05 and abs(r[1]) < 0.05
    hits = transform_points(
        truth.pose,
        scan.ranges[np.isfinite(scan.ranges), None]
        * np.stack([np.cos(scan.bearings), np.sin(scan.bearings)], axis=1)[
            np.isfinite(scan.ranges)
        ],
    )
    assert np.max(world.distances(hits).min(axis=1)) < 0.06


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field",
    [
        "odom_sigma_xy_m",
        "odom_sigma_theta_deg",
        "range_sigma_m",
        "line_sigma_rho_m",
        "line_sigma_phi_deg",
        "clutter_rate",
    ],
)
def test_config_rejects_negative_noise(field: str) -> None:
    with pytest.raises(ValidationError):
        SimConfig.model_validate({field: -0.1})


def test_config_rejects_unknown_fields_and_bad_ranges_and_is_frozen() -> None:
    with pytest.raises(ValidationError):
        SimConfig(odometry_sigma=0.1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        SimConfig(min_range_m=9.0, max_range_m=8.0)
    with pytest.raises(ValidationError):
        SimConfig(dt_s=float("nan"))
    config = SimConfig()
    with pytest.raises(ValidationError):
        config.seed = 3
