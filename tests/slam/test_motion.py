"""Predict's inputs (slam/motion.py): odometry interpolation, accumulated motion and its Q."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.config import MotionConfig
from lineslam.geometry import between, compose, compound
from lineslam.records import MotionRecord, OdometryRecord
from lineslam.slam.motion import MotionAccumulator, MotionInput, OdometryBuffer


def buffer(*records: tuple[float, list[float]]) -> OdometryBuffer:
    out = OdometryBuffer()
    for stamp, pose in records:
        out.append(OdometryRecord(stamp, np.array(pose, dtype=float)))
    return out


def test_interpolation_between_bracketing_records_follows_the_relative_motion() -> None:
    before, after = np.array([1.0, 2.0, 0.3]), np.array([1.5, 2.4, 0.9])
    odom = buffer((10.0, [0.0, 0.0, 0.0]), (11.0, list(before)), (13.0, list(after)))
    d = between(before, after)
    for a in (0.0, 0.25, 0.5, 0.9, 1.0):
        pose = odom.pose_at(11.0 + 2.0 * a, force=False)
        assert pose is not None
        # before ⊕ (a · (before ⊖ after)): the fraction a of the increment, in before's frame.
        np.testing.assert_allclose(pose, compose(before, a * d), atol=1e-12)
    np.testing.assert_allclose(odom.pose_at(11.0, False), before, atol=0)
    np.testing.assert_allclose(odom.pose_at(13.0, False), after, atol=1e-12)


def test_interpolation_of_a_straight_drive_and_of_a_turn_in_place_is_linear() -> None:
    drive = buffer((0.0, [1.0, 1.0, np.pi / 2]), (4.0, [1.0, 5.0, np.pi / 2]))
    np.testing.assert_allclose(drive.pose_at(1.0, False), [1.0, 2.0, np.pi / 2], atol=1e-12)
    turn = buffer((0.0, [2.0, 0.0, 0.0]), (2.0, [2.0, 0.0, 1.0]))
    np.testing.assert_allclose(turn.pose_at(0.5, False), [2.0, 0.0, 0.25], atol=1e-12)


def test_interpolation_at_a_record_and_outside_the_buffer() -> None:
    odom = buffer((1.0, [0.0, 0.0, 0.0]), (2.0, [1.0, 0.0, 0.5]))
    np.testing.assert_array_equal(odom.pose_at(2.0, False), [1.0, 0.0, 0.5])
    # Before the oldest record: the oldest pose.
    np.testing.assert_array_equal(odom.pose_at(0.5, False), [0.0, 0.0, 0.0])
    # After the newest: wait (None) unless forced, then the newest pose.
    assert odom.pose_at(2.5, force=False) is None
    np.testing.assert_array_equal(odom.pose_at(2.5, force=True), [1.0, 0.0, 0.5])
    assert OdometryBuffer().pose_at(1.0, force=True) is None


def test_interpolated_heading_crosses_pi_the_short_way() -> None:
    odom = buffer((0.0, [0.0, 0.0, np.pi - 0.1]), (1.0, [0.0, 0.0, -np.pi + 0.1]))
    pose = odom.pose_at(0.5, False)
    assert pose is not None
    assert abs(abs(pose[2]) - np.pi) < 1e-9  # halfway through the 0.2 rad turn, not −0.0


def test_accumulated_increments_compound_with_their_covariances() -> None:
    acc = MotionAccumulator()
    d1, d2 = np.array([0.3, 0.0, 0.2]), np.array([0.2, 0.1, -0.4])
    q1, q2 = np.diag([1e-3, 2e-3, 3e-4]), np.diag([2e-3, 1e-3, 1e-4])
    acc.add(MotionRecord(0.1, d1, q1))
    acc.add(MotionRecord(0.2, d2, q2))
    u, q = acc.take(MotionConfig())
    total, j1, j2 = compound(d1, d2)
    np.testing.assert_allclose(u, total, atol=1e-12)
    # Q = J1 (J1' 0 J1'ᵀ + J2' Q1 J2'ᵀ) J1ᵀ + J2 Q2 J2ᵀ, starting from the zero increment.
    _, a1, a2 = compound(np.zeros(3), d1)
    q_first = a1 @ np.zeros((3, 3)) @ a1.T + a2 @ q1 @ a2.T
    np.testing.assert_allclose(q, j1 @ q_first @ j1.T + j2 @ q2 @ j2.T, atol=1e-15)
    # Taken: the next step starts from nothing.
    u2, q2_next = acc.take(MotionConfig(sigma_xy_m=0.0, sigma_theta_deg=0.0))
    np.testing.assert_array_equal(u2, np.zeros(3))
    np.testing.assert_array_equal(q2_next, np.zeros((3, 3)))


def test_noise_without_covariances_grows_with_the_rotation_travelled_not_the_net_one() -> None:
    motion = MotionConfig(sigma_xy_m=0.0, sigma_theta_deg=0.0, theta_per_rad_deg=10.0)
    there_and_back = MotionAccumulator()
    for delta in ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0]):
        there_and_back.add(MotionRecord(0.0, np.array(delta), None))
    u, q = there_and_back.take(motion)
    np.testing.assert_allclose(u, np.zeros(3), atol=1e-12)
    # 2 rad travelled: σθ = 10° · 2.
    assert q[2, 2] == pytest.approx(np.deg2rad(20.0) ** 2)


def test_odometry_increment_is_the_relative_pose_between_steps() -> None:
    motion = MotionInput(MotionConfig(), extraction=None)  # type: ignore[arg-type]
    first, second = np.array([1.0, 1.0, 0.5]), np.array([1.4, 1.3, 0.7])
    motion.start(None)
    motion.stepped(first)
    u, q, source = motion.increment(second, None)
    np.testing.assert_allclose(u, between(first, second), atol=1e-12)
    np.testing.assert_allclose(q, MotionConfig().covariance(u))
    assert source == "odometry"


def _arcs(n: int, step_m: float, turn_rad: float) -> list[np.ndarray]:
    return [np.array([step_m, 0.0, turn_rad]) for _ in range(n)]


def test_random_walk_noise_is_the_same_however_the_path_is_split_into_steps() -> None:
    motion = MotionConfig(
        sigma_xy_m=0.0,
        sigma_theta_deg=0.0,
        xy_variance_per_m=1e-3,
        theta_variance_per_rad_deg2=30.0,
        theta_variance_per_m_deg2=2.0,
    )
    path = _arcs(40, 0.02, 0.01)
    whole = MotionAccumulator(motion)
    for k, delta in enumerate(path):
        whole.add(MotionRecord(0.01 * k, delta, None))
    u, q = whole.take(motion)
    halves = MotionAccumulator(motion)
    taken = []
    for part in (path[:13], path[13:]):
        for delta in part:
            halves.add(MotionRecord(0.0, delta, None))
        taken.append(halves.take(motion))
    (u1, q1), (u2, q2) = taken
    total, j1, j2 = compound(u1, u2)
    np.testing.assert_allclose(u, total, atol=1e-12)
    np.testing.assert_allclose(q, j1 @ q1 @ j1.T + j2 @ q2 @ j2.T, rtol=1e-9, atol=1e-15)
    # The heading's variance adds up along the path: 30 °²/rad · 0.4 rad + 2 °²/m · 0.8 m.
    assert q[2, 2] == pytest.approx(np.deg2rad(1.0) ** 2 * (30.0 * 0.4 + 2.0 * 0.8))
    # ... and its heading error along the path reaches the position (the cross-track y): more
    # than the xy term alone, which is all a single Q at the end of the step would give.
    single = motion.covariance(np.array([0.8, 0.0, 0.4]))
    assert q[1, 1] > 1.5 * single[1, 1]


def test_without_random_walk_terms_the_step_noise_is_unchanged() -> None:
    motion = MotionConfig(sigma_xy_m=0.01, sigma_theta_deg=0.5, theta_per_rad_deg=8.0)
    acc = MotionAccumulator(motion)
    for delta in _arcs(10, 0.02, 0.01):
        acc.add(MotionRecord(0.0, delta, None))
    _, q = acc.take(motion)
    np.testing.assert_allclose(q, motion.covariance(np.array([0.2, 0.0, 0.1])))
