"""Scan-to-map matching (frontend/scan_to_map.py) on hand-made worlds: it recovers the motion
in a room, follows the odometry along a featureless corridor, and flags a scan it cannot use."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.stats import chi2

from lineslam.frontend.scan_to_map import ScanToMapMatcher, ScanToMapParams
from lineslam.geometry import between, compose, wrap_angle

pytest.importorskip("small_gicp")


def _walls_points(walls: list[tuple[tuple[float, float], tuple[float, float]]], spacing: float):
    pts = []
    for a, b in walls:
        a_, b_ = np.asarray(a, float), np.asarray(b, float)
        n = max(int(np.hypot(*(b_ - a_)) / spacing), 2)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts.append(a_ + t * (b_ - a_))
    return np.vstack(pts)


def _scan(world: np.ndarray, pose: np.ndarray, max_range: float, rng: np.random.Generator):
    """World points seen from ``pose`` (within range), in the robot frame, with 1 cm noise."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    local = (world - pose[:2]) @ np.array([[c, -s], [s, c]])
    local = local[np.hypot(local[:, 0], local[:, 1]) < max_range]
    return local + rng.normal(scale=0.01, size=local.shape)


ROOM = [
    ((0.0, 0.0), (10.0, 0.0)),
    ((10.0, 0.0), (10.0, 6.0)),
    ((10.0, 6.0), (0.0, 6.0)),
    ((0.0, 6.0), (0.0, 0.0)),
    ((4.0, 2.0), (5.0, 2.0)),  # a box, so the room is not symmetric
    ((5.0, 2.0), (5.0, 3.0)),
]
CORRIDOR = [((-100.0, -1.0), (100.0, -1.0)), ((-100.0, 1.0), (100.0, 1.0))]


def test_matching_recovers_the_motion_in_a_room() -> None:
    rng = np.random.default_rng(1)
    world = _walls_points(ROOM, 0.03)
    poses = [np.array([2.0 + 0.3 * k, 1.5 + 0.1 * k, 0.05 * k]) for k in range(12)]
    matcher = ScanToMapMatcher(ScanToMapParams())
    matcher.start(_scan(world, poses[0], 8.0, rng))
    q = np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2])
    for prev, pose in itertools.pairwise(poses):
        true = between(prev, pose)
        seed = true + np.array([0.08, -0.06, np.deg2rad(1.5)])  # a poor odometry increment
        result = matcher.match(_scan(world, pose, 8.0, rng), seed, q)
        assert result.ok, result.reason
        err = result.delta - true
        err[2] = wrap_angle(err[2])
        # Far better than the seed (10 cm, 1.5° off), and inside the reported covariance.
        assert np.hypot(err[0], err[1]) < 0.03
        assert abs(err[2]) < np.deg2rad(0.3)
        assert err @ np.linalg.solve(result.covariance, err) < chi2.ppf(0.999, 3)
    # The matcher's own dead reckoning (from its start) drifts far less than the odometry's
    # 10 cm a step: against the map, one step's error does not carry into the next.
    drift = between(between(poses[0], poses[-1]), matcher.pose)
    assert np.hypot(drift[0], drift[1]) < 0.1 * 0.1 * (len(poses) - 1)


def test_along_a_featureless_corridor_the_increment_follows_the_odometry() -> None:
    rng = np.random.default_rng(2)
    world = _walls_points(CORRIDOR, 0.03)
    start, pose = np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.1, 0.02])
    matcher = ScanToMapMatcher(ScanToMapParams())
    matcher.start(_scan(world, start, 8.0, rng))
    true = between(start, pose)
    seed = true + np.array([0.15, 0.05, 0.0])  # odometry 15 cm long, 5 cm sideways
    q = np.diag([0.1**2, 0.1**2, np.deg2rad(2.0) ** 2])
    result = matcher.match(_scan(world, pose, 8.0, rng), seed, q)
    assert result.ok, result.reason
    # Sideways the walls fix it; along the corridor only the odometry says anything.
    assert abs(result.delta[1] - true[1]) < 0.02
    assert abs(result.delta[0] - seed[0]) < 0.03
    # ... and the covariance says so: far larger along the corridor than across it.
    assert result.covariance[0, 0] > 3.0 * result.covariance[1, 1]
    assert result.covariance[1, 1] < 0.1 * q[1, 1]


def test_a_scan_with_too_few_points_falls_back_to_the_odometry() -> None:
    rng = np.random.default_rng(3)
    world = _walls_points(ROOM, 0.03)
    matcher = ScanToMapMatcher(ScanToMapParams())
    matcher.start(_scan(world, np.array([2.0, 2.0, 0.0]), 8.0, rng))
    seed = np.array([0.2, 0.0, 0.0])
    result = matcher.match(np.array([[1.0, 0.0], [1.0, 0.1]]), seed, None)
    assert not result.ok and result.reason == "too few points"
    np.testing.assert_allclose(result.delta, seed)
    np.testing.assert_allclose(matcher.pose, compose(np.zeros(3), seed))


def test_a_poor_match_seeded_by_icp_falls_back_to_the_icp_increment() -> None:
    """Seeded by scan-to-scan ICP, a scan the map cannot take falls back to ICP's increment
    (a far better guess than the wheel odometry on real logs), not to the odometry's."""
    rng = np.random.default_rng(4)
    world = _walls_points(ROOM, 0.03)
    matcher = ScanToMapMatcher(ScanToMapParams(seed="icp"))
    matcher.start(_scan(world, np.array([2.0, 2.0, 0.0]), 8.0, rng))
    u_odom, u_icp = np.array([0.3, 0.0, 0.2]), np.array([0.2, 0.01, 0.05])
    q = np.diag([0.01**2, 0.01**2, 0.01**2])
    result = matcher.match(np.array([[1.0, 0.0], [1.0, 0.1]]), u_odom, q, u_icp, q)
    assert not result.ok and result.reason == "too few points"
    np.testing.assert_allclose(result.delta, u_icp)
    np.testing.assert_allclose(matcher.pose, u_icp)


def test_with_both_seeds_a_turn_the_odometry_missed_is_still_found() -> None:
    """The odometry misses 25° of a turn (a wheel slip): VGICP from it stays near it, since
    its basin is a few voxels wide; from the ICP seed it finds the turn, and that match (the
    one matching more of the scan) is kept."""
    world = _walls_points(ROOM, 0.03)
    start, pose = np.array([3.0, 2.5, 0.0]), np.array([3.3, 2.6, 0.5])
    true = between(start, pose)
    u_odom = true - np.array([0.0, 0.0, np.deg2rad(25.0)])
    u_icp = true + np.array([0.01, -0.01, np.deg2rad(0.3)])
    q_odom = np.diag([0.05**2, 0.05**2, np.deg2rad(3.0) ** 2])
    q_icp = np.diag([0.01**2, 0.01**2, np.deg2rad(0.3) ** 2])
    errors = {}
    for seed in ("odometry", "both"):
        rng = np.random.default_rng(5)
        scans = [_scan(world, start, 8.0, rng), _scan(world, pose, 8.0, rng)]
        matcher = ScanToMapMatcher(ScanToMapParams(seed=seed, fuse="none", max_deviation_deg=60))
        matcher.start(scans[0])
        icp_seed = (u_icp, q_icp) if seed == "both" else (None, None)
        result = matcher.match(scans[1], u_odom, q_odom, *icp_seed)
        assert result.ok, result.reason
        err = between(true, result.delta)
        errors[seed] = (abs(wrap_angle(err[2])), np.hypot(err[0], err[1]))
    assert errors["odometry"][0] > np.deg2rad(10.0)  # stuck near the odometry
    assert errors["both"][0] < np.deg2rad(0.5) and errors["both"][1] < 0.03
