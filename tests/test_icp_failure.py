"""ICP's gross-failure recovery (lineslam.frontend.icp_failure): a fast turn whose odometry seed
lies in the wrong basin is recovered by the extra seeds and the robust score; the odometry's
match is kept when no seed beats it; the score itself; the covariance widened at low overlap;
and the recovery wired into the motion input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lineslam.config import MotionConfig
from lineslam.frontend.icp import IcpParams, IcpResult, icp, prepare_reference
from lineslam.frontend.icp_failure import (
    IcpRecoveryParams,
    extra_seeds,
    inlier_share,
    match_with_reseeds,
    support_inflation,
)
from lineslam.frontend.line_extraction import LineExtractionParams
from lineslam.geometry import between, compose, transform_points, wrap_angle
from lineslam.records import ScanRecord
from lineslam.slam.motion import IcpMotion

PARAMS = IcpParams()
RESEED = IcpRecoveryParams(reseed_deg=(-10.0, 10.0), score_margin=0.05, min_winner_share=0.4)


def _polygon_room(
    sides: int = 12, radius: float = 5.0, spacing: float = 0.05, uneven: float = 0.0
) -> np.ndarray:
    """Points on the walls of a regular polygon room (rotationally symmetric by 360°/sides)
    with one straight stub inside that breaks the symmetry; ``uneven`` moves each corner
    radially by up to that fraction of the radius (a nearly symmetric room)."""
    corners = radius * (1.0 + uneven * np.random.default_rng(1).uniform(-1.0, 1.0, sides))
    parts = []
    for k in range(sides):
        a0, a1 = 2 * math.pi * k / sides, 2 * math.pi * (k + 1) / sides
        p0 = corners[k] * np.array([math.cos(a0), math.sin(a0)])
        p1 = corners[(k + 1) % sides] * np.array([math.cos(a1), math.sin(a1)])
        t = np.linspace(0.0, 1.0, int(np.linalg.norm(p1 - p0) / spacing), endpoint=False)
        parts.append(p0 + t[:, None] * (p1 - p0))
    t = np.linspace(0.0, 1.0, 50)
    parts.append(np.array([2.0, -1.5]) + t[:, None] * np.array([0.0, 2.5]))
    return np.vstack(parts)


def _fast_turn(turn_deg: float, seed_short_deg: float, seed: int = 3, uneven: float = 0.0):
    """Reference and new scan of the polygon room across a fast turn, and an odometry seed that
    under-rotates by ``seed_short_deg``."""
    rng = np.random.default_rng(seed)
    world = _polygon_room(uneven=uneven)
    a = np.array([0.3, -0.2, 0.4])
    u = np.array([0.1, 0.05, math.radians(turn_deg)])
    b = compose(a, u)
    ref_pts = transform_points(between(a, np.zeros(3)), world) + rng.normal(0, 0.005, world.shape)
    new_pts = transform_points(between(b, np.zeros(3)), world) + rng.normal(0, 0.005, world.shape)
    odom = u.copy()
    odom[2] -= math.radians(seed_short_deg)
    return prepare_reference(ref_pts, PARAMS), new_pts, u, odom


def _heading_error_deg(delta: np.ndarray, truth: np.ndarray) -> float:
    return abs(math.degrees(float(wrap_angle(delta[2] - truth[2]))))


@pytest.mark.parametrize("turn_deg", [35.0, 45.0])
def test_a_fast_turn_under_rotated_by_single_seed_icp_is_recovered(turn_deg: float) -> None:
    reference, points, truth, odom = _fast_turn(turn_deg, seed_short_deg=20.0)
    single = icp(reference, points, odom, PARAMS)
    # The failure: the seed lies in the basin of the symmetric wall 30° short, the match
    # converges there and its own checks pass (small residuals, high overlap).
    assert single.ok, single.reason
    assert _heading_error_deg(single.delta, truth) > 25.0
    result, index = match_with_reseeds(reference, points, odom, PARAMS, RESEED)
    assert result.ok, result.reason
    assert index > 0  # an extra seed won
    assert _heading_error_deg(result.delta, truth) < 0.5
    assert np.hypot(*(result.delta[:2] - truth[:2])) < 0.02
    d = RESEED.inlier_distance_m
    assert inlier_share(reference, points, result.delta, d) > inlier_share(
        reference, points, single.delta, d
    )


def test_the_odometry_match_is_kept_when_no_seed_beats_it() -> None:
    reference, points, truth, odom = _fast_turn(40.0, seed_short_deg=5.0)
    single = icp(reference, points, odom, PARAMS)
    result, index = match_with_reseeds(reference, points, odom, PARAMS, RESEED)
    assert index == 0
    np.testing.assert_array_equal(result.delta, single.delta)
    assert _heading_error_deg(result.delta, truth) < 0.5


def test_reseeding_off_or_not_triggered_is_the_single_match() -> None:
    reference, points, _, odom = _fast_turn(40.0, seed_short_deg=20.0)
    single = icp(reference, points, odom, PARAMS)
    for recovery in (
        IcpRecoveryParams(),  # off
        # the wrong match has 0.93 of its points on a wall: above this trigger
        RESEED.model_copy(update={"reseed_below_share": 0.9}),
    ):
        result, index = match_with_reseeds(reference, points, odom, PARAMS, recovery)
        assert index == 0
        np.testing.assert_array_equal(result.delta, single.delta)
    # ... but its heading moved 10° from the seed: that trigger fires.
    turned = RESEED.model_copy(update={"reseed_below_share": 0.0, "reseed_turned_deg": 5.0})
    _, index = match_with_reseeds(reference, points, odom, PARAMS, turned)
    assert index > 0
    # The turn trigger gated by the share: the wrong match (0.93 on a wall) passes a 0.9 gate
    # untried and is tried below a 0.95 one.
    gated = turned.model_copy(update={"reseed_turned_below_share": 0.9})
    result, index = match_with_reseeds(reference, points, odom, PARAMS, gated)
    assert index == 0
    np.testing.assert_array_equal(result.delta, single.delta)
    _, index = match_with_reseeds(
        reference,
        points,
        odom,
        PARAMS,
        gated.model_copy(update={"reseed_turned_below_share": 0.95}),
    )
    assert index > 0


def test_a_poorly_seen_scene_keeps_the_odometry_match() -> None:
    """Below ``min_winner_share`` no seed may replace the odometry's match."""
    reference, points, _, odom = _fast_turn(40.0, seed_short_deg=20.0)
    strict = RESEED.model_copy(update={"min_winner_share": 1.0})
    single = icp(reference, points, odom, PARAMS)
    result, index = match_with_reseeds(reference, points, odom, PARAMS, strict)
    assert index == 0
    np.testing.assert_array_equal(result.delta, single.delta)


def test_extra_seeds_turn_the_seed_and_add_the_last_increment() -> None:
    p = IcpRecoveryParams(reseed_deg=(-10.0, 20.0), constant_velocity_seed=True)
    seed = np.array([0.2, 0.0, 0.1])
    last = np.array([0.3, 0.1, 0.5])
    seeds = extra_seeds(seed, last, p)
    assert len(seeds) == 3
    assert seeds[0][2] == pytest.approx(0.1 - math.radians(10.0))
    assert seeds[1][2] == pytest.approx(0.1 + math.radians(20.0))
    np.testing.assert_array_equal(seeds[0][:2], seed[:2])
    np.testing.assert_array_equal(seeds[2], last)
    assert len(extra_seeds(seed, None, p)) == 2


def test_inlier_share_counts_points_on_the_walls() -> None:
    reference, points, truth, _ = _fast_turn(40.0, 0.0)
    assert inlier_share(reference, points, truth, 0.05) > 0.97
    # 30 cm sideways: only the walls nearly parallel to the shift stay within 5 cm
    off = truth + np.array([0.3, 0.0, 0.0])
    assert inlier_share(reference, points, off, 0.05) < 0.25
    assert inlier_share(reference, np.zeros((0, 2)), truth, 0.05) == 0.0


def _result(overlap: float) -> IcpResult:
    cov = np.diag([1e-4, 2e-4, 3e-5])
    return IcpResult(np.zeros(3), cov, True, "", 5, 100, overlap, 0.01)


def test_low_overlap_inflates_the_covariance() -> None:
    p = IcpRecoveryParams(low_overlap=0.6)
    low = support_inflation(_result(0.3), p)
    np.testing.assert_allclose(low.covariance, _result(0.3).covariance * 4.0)
    # at or above the threshold, or with the option off: unchanged
    np.testing.assert_array_equal(
        support_inflation(_result(0.6), p).covariance, _result(0.6).covariance
    )
    off = support_inflation(_result(0.3), IcpRecoveryParams())
    np.testing.assert_array_equal(off.covariance, _result(0.3).covariance)


def _scan_of(points_in_robot_frame: np.ndarray, stamp: float) -> ScanRecord:
    """A 360° scan whose beams hit the given points (nearest beam per point)."""
    angles = np.arctan2(points_in_robot_frame[:, 1], points_in_robot_frame[:, 0])
    ranges = np.hypot(points_in_robot_frame[:, 0], points_in_robot_frame[:, 1])
    n = 1440
    beams = np.full(n, np.inf)
    k = np.round((angles + math.pi) / (2 * math.pi) * n).astype(int) % n
    for i, r in zip(k, ranges, strict=True):
        beams[i] = min(beams[i], r)
    beams[~np.isfinite(beams)] = 0.0
    return ScanRecord(
        stamp=stamp,
        angle_min=-math.pi,
        angle_increment=2 * math.pi / n,
        ranges=beams,
        range_min=0.01,
        range_max=30.0,
    )


def test_the_motion_input_recovers_the_fast_turn() -> None:
    """IcpMotion with the recovery configured gives the right increment where the plain
    matcher under-rotates, and counts the reseeded match."""
    world = _polygon_room(spacing=0.01)
    a = np.zeros(3)
    u = np.array([0.1, 0.05, math.radians(40.0)])
    odom = u - np.array([0.0, 0.0, math.radians(20.0)])
    q = np.diag([0.02**2, 0.02**2, math.radians(10.0) ** 2])
    scans = [
        _scan_of(transform_points(between(pose, np.zeros(3)), world), t)
        for t, pose in ((0.0, a), (0.1, compose(a, u)))
    ]
    errors = {}
    # In the scans the stub hides part of the room: the wrong basin keeps 0.97 of the points
    # on a wall, the right one 1.0; the default margin (0.02) tells them apart.
    recovered = RESEED.model_copy(update={"score_margin": 0.02})
    for name, recovery in (("plain", IcpRecoveryParams()), ("recovered", recovered)):
        motion = MotionConfig(model="icp", icp_recovery=recovery)
        matcher = IcpMotion(motion, LineExtractionParams())
        matcher.keep_reference(scans[0])
        delta, _, source = matcher.increment(scans[1], odom, q, True)
        assert source == "icp"
        errors[name] = (_heading_error_deg(delta, u), matcher.reseeded)
    assert errors["plain"][0] > 10.0 and errors["plain"][1] == 0
    assert errors["recovered"][0] < 0.5 and errors["recovered"][1] == 1


def test_a_refinement_in_the_same_basin_does_not_replace_the_odometry_match() -> None:
    """``other_basin_deg``: a winner within that heading of the first match is the same basin."""
    reference, points, _, odom = _fast_turn(40.0, seed_short_deg=20.0)
    single = icp(reference, points, odom, PARAMS)
    # The right basin is 30° from the wrong one: a 40° rule makes it "the same".
    same = RESEED.model_copy(update={"other_basin_deg": 40.0})
    result, index = match_with_reseeds(reference, points, odom, PARAMS, same)
    assert index == 0
    np.testing.assert_array_equal(result.delta, single.delta)
    other = RESEED.model_copy(update={"other_basin_deg": 2.0})
    assert match_with_reseeds(reference, points, odom, PARAMS, other)[1] > 0


def test_the_laser_log_default_recovers_the_fast_turn() -> None:
    """The recovery configured for laser logs (sources/recommended.py) fires on the synthetic
    fast turn in a nearly symmetric room: the wrong match turned 10° away from its seed and
    has under 0.6 of its points on a wall. In the exactly symmetric room the wrong match lies
    on its walls (0.93): the default trusts it, as it trusts Intel's matches that turned far
    from a poor odometry seed."""
    from lineslam.config import load_config
    from lineslam.sources.recommended import recommended_config

    config = load_config(None, {}, base=recommended_config("carmen"))
    recovery = config.motion.icp_recovery
    assert recovery.reseeding
    reference, points, truth, odom = _fast_turn(40.0, seed_short_deg=20.0, uneven=0.02)
    single = icp(reference, points, odom, PARAMS)
    assert _heading_error_deg(single.delta, truth) > 25.0
    assert inlier_share(reference, points, single.delta, recovery.inlier_distance_m) < 0.6
    result, index = match_with_reseeds(reference, points, odom, PARAMS, recovery)
    assert index > 0
    assert _heading_error_deg(result.delta, truth) < 0.5
    reference, points, truth, odom = _fast_turn(40.0, seed_short_deg=20.0)
    _, index = match_with_reseeds(reference, points, odom, PARAMS, recovery)
    assert index == 0
    # The simulator's config has none (its motion input is not laser ICP).
    assert not load_config(None, {}, base=recommended_config("sim")).motion.icp_recovery.reseeding
