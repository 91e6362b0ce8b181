"""Tests of lineslam.frontend.line_extraction on ray-cast scans of known walls and on real data.

Scans are synthesized here by casting every beam against wall segments given in the robot base
frame (the laser sits at ``laser_pose`` in that frame) and adding seeded Gaussian noise, so the
true line of every wall, and which wall every beam hit, is known exactly.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike, NDArray
from pydantic import ValidationError
from scipy import stats

from lineslam.frontend.bench import benchmark_line_extraction, synthetic_room_scans
from lineslam.frontend.line_batch import extract_lines_batch
from lineslam.frontend.line_extraction import (
    LineExtractionParams,
    _Cluster,
    _split,
    extract_lines,
    fit_line,
    scan_points,
)
from lineslam.geometry import (
    line_from_points,
    line_residual,
    transform_line,
    transform_points,
    wrap_angle,
)
from lineslam.records import LineObservations, ScanRecord
from tests.conftest import dataset

FloatArray = NDArray[np.float64]

HALF_DEG = math.pi / 360.0
CHI2_2_999 = float(stats.chi2.ppf(0.999, 2))  # gate for single line checks

# A room (base frame) with a box in it; the robot sits at the origin facing +x.
ROOM = [
    ((-3.0, -2.0), (5.0, -2.0)),
    ((5.0, -2.0), (5.0, 3.0)),
    ((5.0, 3.0), (-3.0, 3.0)),
    ((-3.0, 3.0), (-3.0, -2.0)),
    ((1.0, 0.5), (1.5, 0.5)),
    ((1.5, 0.5), (1.5, 1.2)),
    ((1.5, 1.2), (1.0, 1.2)),
    ((1.0, 1.2), (1.0, 0.5)),
]


def cast_scan(
    walls: ArrayLike,
    *,
    laser_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    beams: int = 361,
    angle_min: float = -math.pi / 2,
    increment: float = HALF_DEG,
    range_sigma: float = 0.0,
    bearing_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
    range_max: float = 30.0,
) -> ScanRecord:
    """Ray-cast a scan of wall segments (w, 2, 2) given in the base frame.

    Each beam leaves the laser at laser_θ + its nominal bearing + bearing noise (the scan
    reports the nominal bearing), hits the nearest wall, and gets Gaussian range noise. Beams
    that hit nothing read +inf; ``beam_labels`` holds the index of the wall hit, or −1.
    """
    segs = np.asarray(walls, dtype=float).reshape(-1, 2, 2)
    rng = rng if rng is not None else np.random.default_rng(0)
    lx, ly, lt = laser_pose
    angles = lt + angle_min + increment * np.arange(beams)
    if bearing_sigma > 0.0:
        angles = angles + bearing_sigma * rng.standard_normal(beams)
    ux, uy = np.cos(angles)[:, None], np.sin(angles)[:, None]
    ax, ay = segs[None, :, 0, 0] - lx, segs[None, :, 0, 1] - ly
    dx, dy = segs[None, :, 1, 0] - segs[None, :, 0, 0], segs[None, :, 1, 1] - segs[None, :, 0, 1]
    # Solve t·u = a + s·d for the beam distance t and the wall parameter s.
    den = dx * uy - dy * ux
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (dx * ay - dy * ax) / den
        s = (ux * ay - uy * ax) / den
    hit = (np.abs(den) > 1e-12) & (t > 0.0) & (s >= 0.0) & (s <= 1.0)
    t = np.where(hit, t, np.inf)
    labels = np.argmin(t, axis=1)
    ranges = t[np.arange(beams), labels]
    missed = ~np.isfinite(ranges)
    labels[missed] = -1
    if range_sigma > 0.0:
        ranges = ranges + range_sigma * rng.standard_normal(beams)
    ranges[missed] = np.inf
    return ScanRecord(
        stamp=0.0,
        angle_min=angle_min,
        angle_increment=increment,
        ranges=ranges,
        range_min=0.05,
        range_max=range_max,
        laser_pose=np.array(laser_pose, dtype=float),
        beam_labels=labels.astype(np.int64),
    )


def truth_lines(walls: ArrayLike) -> FloatArray:
    return np.array([line_from_points(a, b) for a, b in np.asarray(walls, dtype=float)])


def mahalanobis2(line: FloatArray, cov: FloatArray, truth: FloatArray) -> float:
    """eᵀ C⁻¹ e with the (ρ, φ) error taken in the truth's convention (wrap and flip safe)."""
    e, sign = line_residual(line, truth)
    d = np.diag([sign, 1.0])
    return float(e @ np.linalg.solve(d @ cov @ d.T, e))


def params(**overrides: float) -> LineExtractionParams:
    return LineExtractionParams(**overrides)


def assert_well_formed(obs: LineObservations) -> None:
    k = len(obs)
    assert obs.lines.shape == (k, 2)
    assert obs.covariances.shape == (k, 2, 2)
    assert obs.endpoints.shape == (k, 2, 2)
    assert np.all(obs.lines[:, 0] >= 0.0)
    assert np.all(obs.lines[:, 1] > -math.pi) and np.all(obs.lines[:, 1] <= math.pi)
    assert np.all(np.isfinite(obs.covariances))
    np.testing.assert_allclose(obs.covariances, obs.covariances.transpose(0, 2, 1))
    if k:
        assert np.all(np.linalg.eigvalsh(obs.covariances) > 0.0)


# ---------------------------------------------------------------------------------------------
# fit_line
# ---------------------------------------------------------------------------------------------


def _polar_points_on(line: tuple[float, float], bearings: FloatArray) -> FloatArray:
    rho, phi = line
    return rho / np.cos(bearings - phi)


@pytest.mark.parametrize(
    "line", [(2.5, 0.7), (1.0, -2.0), (3.0, math.pi - 0.01), (0.8, -math.pi + 0.02), (4.0, 0.0)]
)
def test_fit_line_is_exact_for_points_on_a_line(line: tuple[float, float]) -> None:
    bearings = line[1] + np.linspace(-0.6, 0.5, 40)
    ranges = _polar_points_on(line, bearings)
    fitted, cov = fit_line(ranges, bearings, 0.02, 0.001)
    assert fitted[0] == pytest.approx(line[0], abs=1e-12)
    assert float(wrap_angle(fitted[1] - line[1])) == pytest.approx(0.0, abs=1e-12)
    assert -math.pi < fitted[1] <= math.pi
    assert np.all(np.linalg.eigvalsh(cov) > 0.0)


def test_fit_line_hand_computed_case() -> None:
    """Three points (2, −1), (2, 0), (2, 1), pure range noise σ: everything by hand.

    Line x = 2: ρ = 2, φ = 0. Incidence cos α = 2/√5, 1, 2/√5, so w = (5/4, 1, 5/4)/σ²,
    W = 3.5/σ², ā = 0 (symmetric), S_aa = (5/4 + 5/4)/σ² = 2.5/σ². Hence var ρ = 1/W,
    cov = 0, var φ = 1/S_aa.
    """
    sigma = 0.05
    bearings = np.array([-math.atan(0.5), 0.0, math.atan(0.5)])
    ranges = np.array([math.sqrt(5.0), 2.0, math.sqrt(5.0)])
    line, cov = fit_line(ranges, bearings, sigma, 0.0)
    np.testing.assert_allclose(line, [2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(
        cov, np.diag([sigma**2 / 3.5, sigma**2 / 2.5]), rtol=1e-9, atol=1e-15
    )


def test_fit_line_covariance_is_the_first_order_propagation_of_reading_noise() -> None:
    """C = J diag(σ_r², σ_θ²) Jᵀ with J the central-difference Jacobian of the fit."""
    line = (2.2, 0.4)
    bearings = line[1] + np.linspace(-0.3, 0.7, 25)
    ranges = _polar_points_on(line, bearings)
    sr = np.linspace(0.01, 0.03, 25)  # one σ per beam
    sb = 0.004
    _, cov = fit_line(ranges, bearings, sr, sb)
    h = 1e-6
    jac_r = np.empty((2, 25))
    jac_b = np.empty((2, 25))
    for i in range(25):
        step = np.zeros(25)
        step[i] = h
        plus = fit_line(ranges + step, bearings, sr, sb)[0]
        minus = fit_line(ranges - step, bearings, sr, sb)[0]
        jac_r[:, i] = (plus - minus) / (2 * h)
        plus = fit_line(ranges, bearings + step, sr, sb)[0]
        minus = fit_line(ranges, bearings - step, sr, sb)[0]
        jac_b[:, i] = (plus - minus) / (2 * h)
    propagated = jac_r @ np.diag(sr**2) @ jac_r.T + jac_b @ np.diag(np.full(25, sb**2)) @ jac_b.T
    np.testing.assert_allclose(cov, propagated, rtol=1e-4)


@pytest.mark.parametrize(
    ("ranges", "bearings"),
    [
        ([1.0], [0.0]),  # one reading
        ([1.0, 2.0], [0.0]),  # shapes differ
        ([1.0, math.nan, 1.0], [0.0, 0.1, 0.2]),  # NaN
        ([1.0, -1.0, 1.0], [0.0, 0.1, 0.2]),  # negative range
        ([1.0, 1.0, 1.0], [0.3, 0.3, 0.3]),  # coincident points
    ],
)
def test_fit_line_rejects_bad_input(ranges: list[float], bearings: list[float]) -> None:
    with pytest.raises(ValueError):
        fit_line(ranges, bearings, 0.02, 0.0)


def test_fit_line_rejects_bad_sigmas() -> None:
    r, b = [1.0, 1.1, 1.2], [0.0, 0.1, 0.2]
    with pytest.raises(ValueError):
        fit_line(r, b, 0.0, 0.0)
    with pytest.raises(ValueError):
        fit_line(r, b, 0.02, -1.0)


# ---------------------------------------------------------------------------------------------
# extract_lines: accuracy and consistency
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "pose",
    [(0.0, 0.0, 0.0), (-1.0, 1.5, 0.7), (2.0, -1.0, 2.5), (3.0, 2.0, -2.4)],
)
def test_room_walls_are_recovered_within_noise(pose: tuple[float, float, float]) -> None:
    """Every line matches its wall within the 99.9 % χ² gate; every well-seen wall is found.

    The robot stands at ``pose`` in the room; the walls are moved into its base frame.
    """
    x, y, t = pose
    walls = np.array(ROOM)
    base_walls = (walls.reshape(-1, 2) - [x, y]) @ np.array(
        [[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]
    )
    base_walls = base_walls.reshape(-1, 2, 2)
    truth = truth_lines(base_walls)
    scan = cast_scan(base_walls, range_sigma=0.02, rng=np.random.default_rng(7))
    obs = extract_lines(scan, params(bearing_sigma_deg=0.0))
    assert_well_formed(obs)
    assert obs.truth_ids is not None
    for line, cov, wall in zip(obs.lines, obs.covariances, obs.truth_ids, strict=True):
        assert wall >= 0
        assert mahalanobis2(line, cov, truth[wall]) < CHI2_2_999
        e, _ = line_residual(line, truth[wall])
        assert abs(e[0]) < 0.03 and abs(e[1]) < math.radians(3.0)
    # A wall hit by ≥ 30 beams over ≥ 1 m must be among the lines.
    assert scan.beam_labels is not None
    for wall in range(len(ROOM)):
        hits = np.flatnonzero(scan.beam_labels == wall)
        if hits.size >= 30:
            pts, beams = scan_points(scan, params())
            sel = pts[np.isin(beams, hits)]
            if np.ptp(sel, axis=0).max() >= 1.0:
                assert wall in obs.truth_ids


@pytest.mark.parametrize(
    ("wall", "laser_pose", "beams", "bearing_sigma_deg"),
    [
        (((2.0, -1.5), (2.0, 1.5)), (0.0, 0.0, 0.0), 361, 0.0),  # square on, 0.5°
        (((1.0, 0.5), (3.0, 2.5)), (0.0, 0.0, 0.0), 181, 0.0),  # oblique, 1°
        (((-0.5, 3.0), (4.0, 2.0)), (0.3, -0.2, 1.2), 361, 0.0),  # offset, rotated laser
        (((4.0, -2.0), (4.0, 2.0)), (0.0, 0.0, 0.0), 361, 0.3),  # with bearing noise
    ],
)
def test_covariance_is_consistent_over_noisy_scans(
    wall: tuple[tuple[float, float], tuple[float, float]],
    laser_pose: tuple[float, float, float],
    beams: int,
    bearing_sigma_deg: float,
) -> None:
    """Over 300 scans of one wall the NEES eᵀC⁻¹e averages 2 (χ²(2)), inside the 99.9 % band."""
    rng = np.random.default_rng(2024)
    truth = truth_lines([wall])[0]
    p = params(range_sigma_m=0.02, bearing_sigma_deg=bearing_sigma_deg)
    trials = 300
    nees = []
    for _ in range(trials):
        scan = cast_scan(
            [wall],
            laser_pose=laser_pose,
            beams=beams,
            increment=math.pi / (beams - 1),
            range_sigma=0.02,
            bearing_sigma=math.radians(bearing_sigma_deg),
            rng=rng,
        )
        obs = extract_lines(scan, p)
        assert len(obs) == 1
        nees.append(mahalanobis2(obs.lines[0], obs.covariances[0], truth))
    low, high = stats.chi2.ppf([0.0005, 0.9995], 2 * trials) / trials
    assert low < np.mean(nees) < high


@pytest.mark.parametrize(
    ("wall", "laser_pose"),
    [
        (((2.0, -1.0), (2.0, 1.0)), (0.0, 0.0, 0.0)),
        (((1.0, 0.5), (3.0, 2.5)), (0.0, 0.0, 0.0)),
        (((8.0, -3.0), (7.0, 4.0)), (0.0, 0.0, 0.0)),  # far
        (((-2.0, -1.0), (-2.0, 1.0)), (0.0, 0.0, math.pi)),  # behind the base, φ = ±π
        (((0.5, -0.4), (0.5, 0.4)), (0.2, 0.0, 0.0)),  # 0.3 m in front of an offset laser
    ],
)
def test_a_single_wall_gives_exactly_one_line(
    wall: tuple[tuple[float, float], tuple[float, float]],
    laser_pose: tuple[float, float, float],
) -> None:
    truth = truth_lines([wall])[0]
    rng = np.random.default_rng(11)
    for _ in range(25):
        scan = cast_scan([wall], laser_pose=laser_pose, range_sigma=0.02, rng=rng)
        obs = extract_lines(scan, params())
        assert len(obs) == 1
        assert obs.truth_ids is not None and obs.truth_ids.tolist() == [0]
        assert mahalanobis2(obs.lines[0], obs.covariances[0], truth) < 2 * CHI2_2_999


def test_extract_lines_fits_like_fit_line() -> None:
    """A one-segment scan gives the same line and covariance as fit_line on its beams."""
    wall = ((2.0, -1.0), (2.5, 1.0))
    scan = cast_scan([wall], range_sigma=0.02, rng=np.random.default_rng(3))
    p = params()
    obs = extract_lines(scan, p)
    assert len(obs) == 1
    _, beams = scan_points(scan, p)
    line, cov = fit_line(
        scan.ranges[beams], scan.bearings[beams], p.range_sigma_m, math.radians(p.bearing_sigma_deg)
    )
    np.testing.assert_allclose(obs.lines[0], line, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(obs.covariances[0], cov, rtol=1e-7, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# extract_lines: scan geometry
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("beams", "increment", "angle_min"),
    [
        (360, 2 * math.pi / 360, -math.pi),  # 360 distinct beams
        (361, 2 * math.pi / 360, -math.pi),  # the last beam repeats the first
        (720, 2 * math.pi / 720, 0.0),  # wrap at bearing 0
        (360, -2 * math.pi / 360, 1.0),  # clockwise scan, wrap at bearing 1 rad
    ],
)
def test_full_turn_joins_a_wall_across_the_wrap(
    beams: int, increment: float, angle_min: float
) -> None:
    """A 360° scan with a wall across the first/last beam gives that wall once, not twice."""
    u = np.array([math.cos(angle_min), math.sin(angle_min)])
    v = np.array([-u[1], u[0]])
    across = (2.0 * u - 2.0 * v, 2.0 * u + 2.0 * v)  # crosses the wrap-around direction
    opposite = (-3.0 * u - 1.0 * v, -3.0 * u + 1.0 * v)
    walls = np.array([across, opposite])
    scan = cast_scan(
        walls,
        beams=beams,
        increment=increment,
        angle_min=angle_min,
        range_sigma=0.01,
        rng=np.random.default_rng(5),
    )
    assert scan.beam_labels is not None
    assert scan.beam_labels[0] == 0 and scan.beam_labels[-1] == 0  # the wall spans the wrap
    obs = extract_lines(scan, params())
    assert obs.truth_ids is not None
    assert sorted(obs.truth_ids.tolist()) == [0, 1]
    truth = truth_lines(walls)
    for line, cov, wall in zip(obs.lines, obs.covariances, obs.truth_ids, strict=True):
        assert mahalanobis2(line, cov, truth[wall]) < CHI2_2_999
    # The joined segment spans the whole visible wall (about 4 m).
    span = obs.endpoints[obs.truth_ids == 0][0]
    assert np.linalg.norm(span[1] - span[0]) > 3.8


@pytest.mark.parametrize("angle_min", [-math.pi, -2.0, 0.0, 0.5])
def test_full_turn_closed_room_gives_each_wall_once(angle_min: float) -> None:
    """One closed contour around the robot (a ring, no jump anywhere) gives its four walls."""
    room = np.array(
        [
            ((-2.0, -1.5), (3.0, -1.5)),
            ((3.0, -1.5), (3.0, 2.5)),
            ((3.0, 2.5), (-2.0, 2.5)),
            ((-2.0, 2.5), (-2.0, -1.5)),
        ]
    )
    scan = cast_scan(
        room,
        beams=720,
        increment=2 * math.pi / 720,
        angle_min=angle_min,
        range_sigma=0.01,
        rng=np.random.default_rng(9),
    )
    obs = extract_lines(scan, params())
    assert obs.truth_ids is not None
    assert sorted(obs.truth_ids.tolist()) == [0, 1, 2, 3]
    truth = truth_lines(room)
    for line, cov, wall in zip(obs.lines, obs.covariances, obs.truth_ids, strict=True):
        assert mahalanobis2(line, cov, truth[wall]) < CHI2_2_999


def test_reversed_scan_gives_the_same_lines() -> None:
    """Scanning clockwise (negative increment) changes the order of the lines, nothing else."""
    scan = cast_scan(ROOM, range_sigma=0.02, rng=np.random.default_rng(4))
    n = scan.ranges.shape[0]
    reverse = ScanRecord(
        stamp=0.0,
        angle_min=scan.angle_min + (n - 1) * scan.angle_increment,
        angle_increment=-scan.angle_increment,
        ranges=scan.ranges[::-1].copy(),
        range_min=scan.range_min,
        range_max=scan.range_max,
        laser_pose=scan.laser_pose,
    )
    forward, backward = extract_lines(scan, params()), extract_lines(reverse, params())
    assert len(forward) == len(backward) > 0
    np.testing.assert_allclose(forward.lines, backward.lines[::-1], atol=1e-9)
    np.testing.assert_allclose(forward.covariances, backward.covariances[::-1], rtol=1e-6)
    np.testing.assert_allclose(forward.endpoints, backward.endpoints[::-1, ::-1], atol=1e-9)


@pytest.mark.parametrize("labelled", [True, False])
def test_a_scan_without_valid_readings_gives_no_lines(labelled: bool) -> None:
    ranges = np.array([math.inf, math.nan, 0.0, -math.inf, 30.0, 45.0, 0.01, -1.0] * 20)
    scan = ScanRecord(
        stamp=3.5,
        angle_min=-math.pi / 2,
        angle_increment=math.pi / 159,
        ranges=ranges,
        range_min=0.05,
        range_max=30.0,
        beam_labels=np.full(ranges.shape, -1, dtype=np.int64) if labelled else None,
    )
    obs = extract_lines(scan, params())
    assert len(obs) == 0 and obs.stamp == 3.5
    assert obs.lines.shape == (0, 2)
    assert obs.covariances.shape == (0, 2, 2)
    assert obs.endpoints.shape == (0, 2, 2)
    if labelled:
        assert obs.truth_ids is not None and obs.truth_ids.shape == (0,)
    else:
        assert obs.truth_ids is None
    assert scan_points(scan, params())[0].shape == (0, 2)


def test_a_scan_without_beams_gives_no_lines() -> None:
    empty = ScanRecord(0.0, -1.0, 0.01, np.zeros(0), 0.05, 30.0)
    obs = extract_lines(empty, params())
    assert obs.lines.shape == (0, 2) and obs.covariances.shape == (0, 2, 2)


def test_carmen_no_return_value_is_invalid_with_max_valid_range() -> None:
    scan = cast_scan(ROOM, range_sigma=0.02, rng=np.random.default_rng(1))
    ranges = np.full_like(scan.ranges, 81.83)
    carmen = ScanRecord(0.0, scan.angle_min, scan.angle_increment, ranges, 0.0, 81.83)
    assert len(extract_lines(carmen, params())) == 0  # 81.83 ≥ range_max
    relaxed = ScanRecord(0.0, scan.angle_min, scan.angle_increment, ranges, 0.0, 100.0)
    assert len(extract_lines(relaxed, params(max_valid_range_m=81.0))) == 0
    assert scan_points(relaxed, params(max_valid_range_m=81.0))[0].shape == (0, 2)
    assert scan_points(relaxed, params())[0].shape == (361, 2)


@pytest.mark.parametrize("laser_pose", [(0.78, 0.0, 0.0), (0.3, -0.2, 2.5), (-0.4, 0.25, -1.9)])
def test_offset_laser_gives_lines_in_the_base_frame(laser_pose: tuple[float, float, float]) -> None:
    """Lines match the base-frame truth, and equal tfPolarLine of the laser-frame lines."""
    truth = truth_lines(ROOM)
    scan = cast_scan(ROOM, laser_pose=laser_pose, range_sigma=0.02, rng=np.random.default_rng(8))
    p = params()
    obs = extract_lines(scan, p)
    assert obs.truth_ids is not None and len(obs) >= 3
    for line, cov, wall in zip(obs.lines, obs.covariances, obs.truth_ids, strict=True):
        assert mahalanobis2(line, cov, truth[wall]) < CHI2_2_999

    # The same readings with the laser at the origin are the laser-frame view.
    laser_frame = ScanRecord(
        0.0, scan.angle_min, scan.angle_increment, scan.ranges, scan.range_min, scan.range_max
    )
    local = extract_lines(laser_frame, p)
    assert len(local) == len(obs)
    for i in range(len(obs)):
        line_b, _, f2 = transform_line(laser_pose, local.lines[i])
        np.testing.assert_allclose(obs.lines[i], line_b, atol=1e-9)
        np.testing.assert_allclose(
            obs.covariances[i], f2 @ local.covariances[i] @ f2.T, rtol=1e-6, atol=1e-15
        )
        np.testing.assert_allclose(
            obs.endpoints[i], transform_points(laser_pose, local.endpoints[i]), atol=1e-9
        )


def test_scan_points_are_in_the_base_frame() -> None:
    laser_pose = (0.5, -0.1, 0.8)
    scan = cast_scan(ROOM, laser_pose=laser_pose, range_sigma=0.0)
    ranges = scan.ranges.copy()
    ranges[[3, 10, 11]] = [math.nan, 0.0, math.inf]
    scan = ScanRecord(
        0.0, scan.angle_min, scan.angle_increment, ranges, 0.05, 30.0, scan.laser_pose
    )
    pts, beams = scan_points(scan, params())
    assert not np.isin([3, 10, 11], beams).any()
    assert beams.shape == (358,) and np.all(np.diff(beams) > 0)
    local = np.column_stack(
        (ranges[beams] * np.cos(scan.bearings[beams]), ranges[beams] * np.sin(scan.bearings[beams]))
    )
    np.testing.assert_allclose(pts, transform_points(laser_pose, local), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# extract_lines: filters, merging, end points, labels
# ---------------------------------------------------------------------------------------------


def test_min_length_and_min_points_filter_short_walls() -> None:
    short = [((2.0, -0.1), (2.0, 0.1))]  # 0.2 m, about 11 beams at 0.5°
    scan = cast_scan(short, range_sigma=0.005, rng=np.random.default_rng(2))
    visible = int(np.sum(scan.beam_labels == 0))
    assert 8 < visible < 14
    assert len(extract_lines(scan, params())) == 0  # shorter than the default 0.3 m
    assert len(extract_lines(scan, params(min_length_m=0.1))) == 1
    assert len(extract_lines(scan, params(min_length_m=0.1, min_points=visible + 1))) == 0
    assert len(extract_lines(scan, params(min_length_m=0.1, min_points=visible))) == 1


@pytest.mark.parametrize("min_length_m", [0.2, 0.5, 1.5])
def test_every_reported_segment_is_at_least_min_length(min_length_m: float) -> None:
    scan = cast_scan(ROOM, range_sigma=0.02, rng=np.random.default_rng(6))
    obs = extract_lines(scan, params(min_length_m=min_length_m))
    lengths = np.linalg.norm(obs.endpoints[:, 1] - obs.endpoints[:, 0], axis=1)
    assert len(obs) > 0 and np.all(lengths >= min_length_m)


def test_collinear_pieces_of_one_wall_split_by_noise_are_merged() -> None:
    """A range spike splits a wall in two; the χ² test joins the pieces again."""
    wall = [((2.0, -1.5), (2.0, 1.5))]
    truth = truth_lines(wall)[0]
    p = params(cluster_jump_m=0.3)
    no_merge = params(cluster_jump_m=0.3, merge_confidence=1e-9)
    one_line = 0
    seeds = range(20)
    for seed in seeds:
        scan = cast_scan(wall, range_sigma=0.02, rng=np.random.default_rng(seed))
        ranges = scan.ranges.copy()
        ranges[180] += 0.14  # a beam through a crack, well past split_distance_m
        spiked = ScanRecord(0.0, scan.angle_min, scan.angle_increment, ranges, 0.05, 30.0)
        merged, split = extract_lines(spiked, p), extract_lines(spiked, no_merge)
        assert len(split) >= 2  # the spike did split the wall
        assert len(merged) <= len(split)
        if len(merged) == 1:
            one_line += 1
            assert mahalanobis2(merged.lines[0], merged.covariances[0], truth) < CHI2_2_999
            assert np.linalg.norm(merged.endpoints[0, 1] - merged.endpoints[0, 0]) > 2.5
    assert one_line >= 18  # the 99 % test may reject a true pair now and then


@pytest.mark.parametrize(
    "walls",
    [
        [((2.0, -1.5), (2.0, 0.0)), ((2.0, 0.0), (2.0 + 1.5 * math.sin(0.17), 1.5))],  # 10° bend
        [((2.0, -1.5), (2.0, 0.0)), ((2.0, 0.0), (2.1, 0.0)), ((2.1, 0.0), (2.1, 1.5))],  # step
    ],
)
def test_distinct_lines_are_not_merged(walls: list[tuple[tuple[float, float], ...]]) -> None:
    scan = cast_scan(walls, range_sigma=0.02, rng=np.random.default_rng(12))
    obs = extract_lines(scan, params(cluster_jump_m=0.5))
    assert obs.truth_ids is not None
    assert {0, len(walls) - 1} <= set(obs.truth_ids.tolist())  # both long walls
    assert len(obs) >= 2


def test_max_segments_bounds_the_splitting() -> None:
    corner = [((3.0, -2.0), (3.0, 1.0)), ((3.0, 1.0), (0.5, 2.0))]
    scan = cast_scan(corner, range_sigma=0.01, rng=np.random.default_rng(15))
    assert len(extract_lines(scan, params())) == 2
    assert len(extract_lines(scan, params(max_segments=1))) == 1  # one cluster, never cut


def test_endpoints_lie_on_the_line_and_span_the_visible_wall() -> None:
    wall = ((2.0, -1.0), (2.5, 1.0))
    scan = cast_scan([wall], range_sigma=0.02, rng=np.random.default_rng(10))
    obs = extract_lines(scan, params())
    assert len(obs) == 1
    rho, phi = obs.lines[0]
    normal = np.array([math.cos(phi), math.sin(phi)])
    np.testing.assert_allclose(obs.endpoints[0] @ normal, rho, atol=1e-9)
    # The first and last beams that hit the wall fall within a beam spacing of its ends.
    ends = sorted(obs.endpoints[0].tolist(), key=lambda p: p[1])
    np.testing.assert_allclose(ends, np.array(wall), atol=0.06)


def test_endpoints_of_an_occluded_wall_span_its_visible_part() -> None:
    """A box in front splits the far wall into two visible parts, each its own segment."""
    walls = [((3.0, -2.0), (3.0, 2.0)), ((1.5, -0.3), (1.5, 0.3))]
    scan = cast_scan(walls, range_sigma=0.01, rng=np.random.default_rng(13))
    obs = extract_lines(scan, params())
    assert obs.truth_ids is not None
    far = obs.endpoints[obs.truth_ids == 0]
    assert far.shape[0] == 2
    # The box hides |y| < 0.6 on the far wall (its shadow from the origin).
    inner = sorted(np.abs(far[:, :, 1]).min(axis=1).tolist())
    np.testing.assert_allclose(inner, [0.6, 0.6], atol=0.06)
    outer = sorted(np.abs(far[:, :, 1]).max(axis=1).tolist())
    np.testing.assert_allclose(outer, [2.0, 2.0], atol=0.06)


def test_truth_ids_are_majority_labels_only_for_labelled_scans() -> None:
    scan = cast_scan(ROOM, range_sigma=0.02, rng=np.random.default_rng(14))
    obs = extract_lines(scan, params())
    assert obs.truth_ids is not None and obs.truth_ids.shape == (len(obs),)
    assert obs.truth_ids.dtype == np.int64
    for ends, wall in zip(obs.endpoints, obs.truth_ids, strict=True):
        # The wall named by the label is the one under the segment's end points.
        a, b = np.array(ROOM[wall])
        d = b - a
        for p in ends:
            s = np.clip((p - a) @ d / (d @ d), 0.0, 1.0)
            assert np.linalg.norm(a + s * d - p) < 0.1
    unlabelled = ScanRecord(
        0.0, scan.angle_min, scan.angle_increment, scan.ranges, scan.range_min, scan.range_max
    )
    assert extract_lines(unlabelled, params()).truth_ids is None


@pytest.mark.parametrize("batched", [False, True])
def test_mismatched_beam_labels_are_rejected(batched: bool) -> None:
    scan = cast_scan(ROOM)
    bad = ScanRecord(
        0.0, scan.angle_min, scan.angle_increment, scan.ranges, 0.05, 30.0,
        beam_labels=np.zeros(5, dtype=np.int64),
    )  # fmt: skip
    with pytest.raises(ValueError, match="beam_labels"):
        if batched:  # the batch checks every scan of the chunk, here the second
            extract_lines_batch([scan, bad], params())
        else:
            extract_lines(bad, params())


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_walls=st.integers(1, 5),
    laser=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-math.pi, math.pi)),
    invalid_fraction=st.floats(0.0, 0.5),
    full_turn=st.booleans(),
)
def test_output_is_well_formed_on_random_scenes(
    seed: int,
    n_walls: int,
    laser: tuple[float, float, float],
    invalid_fraction: float,
    full_turn: bool,
) -> None:
    rng = np.random.default_rng(seed)
    walls = rng.uniform(-6.0, 6.0, size=(n_walls, 2, 2))
    beams = 720 if full_turn else 361
    scan = cast_scan(
        walls,
        laser_pose=laser,
        beams=beams,
        increment=2 * math.pi / beams if full_turn else HALF_DEG,
        angle_min=-math.pi if full_turn else -math.pi / 2,
        range_sigma=0.02,
        rng=rng,
    )
    ranges = scan.ranges.copy()
    ranges[rng.random(beams) < invalid_fraction] = rng.choice([math.nan, math.inf, 0.0])
    scan = ScanRecord(
        0.0, scan.angle_min, scan.angle_increment, ranges, 0.05, 30.0,
        scan.laser_pose, scan.beam_labels,
    )  # fmt: skip
    p = params()
    obs = extract_lines(scan, p)
    assert_well_formed(obs)
    assert obs.truth_ids is not None and obs.truth_ids.shape == (len(obs),)
    assert np.all((obs.truth_ids >= -1) & (obs.truth_ids < n_walls))
    normals = np.column_stack((np.cos(obs.lines[:, 1]), np.sin(obs.lines[:, 1])))
    np.testing.assert_allclose(
        np.einsum("kij,kj->ki", obs.endpoints, normals), obs.lines[:, :1].repeat(2, 1), atol=1e-8
    )
    lengths = np.linalg.norm(obs.endpoints[:, 1] - obs.endpoints[:, 0], axis=1)
    assert np.all(lengths >= p.min_length_m)


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        {"range_sigma_m": -0.01},
        {"range_sigma_m": 0.0},
        {"bearing_sigma_deg": -0.1},
        {"merge_confidence": 0.0},
        {"merge_confidence": 1.0},
        {"merge_confidence": 1.5},
        {"merge_confidence": -0.2},
        {"min_points": 1},
        {"split_distance_m": 0.0},
        {"max_valid_range_m": -5.0},
        {"cluster_grazing_deg": 95.0},
        {"max_segments": 0},
        {"range_sigma_m": math.nan},
        {"split_distanse_m": 0.1},  # a typo is an error, not a silent default
    ],
)
def test_params_reject_invalid_values(bad: dict[str, float]) -> None:
    with pytest.raises(ValidationError):
        LineExtractionParams(**bad)


def test_params_are_frozen_and_give_the_chi2_quantile() -> None:
    p = LineExtractionParams()
    with pytest.raises(ValidationError):
        p.range_sigma_m = 0.05  # type: ignore[misc]
    assert p.merge_chi2 == pytest.approx(float(stats.chi2.ppf(0.99, 2)), rel=1e-12)
    assert LineExtractionParams.model_validate(p.model_dump()) == p


# ---------------------------------------------------------------------------------------------
# Real data: the Intel Research Lab log
# ---------------------------------------------------------------------------------------------


def read_flaser(path: Path, count: int) -> list[ScanRecord]:
    """The first ``count`` old-style CARMEN FLASER scans: 180 beams from −90° in 1° steps."""
    scans: list[ScanRecord] = []
    with path.open() as f:
        for text in f:
            if text.startswith("#") or not text.startswith("FLASER"):
                continue
            fields = text.split()
            n = int(fields[1])
            ranges = np.array(fields[2 : 2 + n], dtype=float)
            stamp = float(fields[2 + n + 6])
            scans.append(
                ScanRecord(stamp, -math.pi / 2, math.pi / 180, ranges, 0.0, 81.83, np.zeros(3))
            )
            if len(scans) == count:
                break
    return scans


@pytest.mark.data
def test_intel_lab_scans_give_plausible_lines(data_dir: Path) -> None:
    scans = read_flaser(dataset(data_dir, "intel-lab/intel-raw.clf"), 60)
    assert len(scans) == 60 and all(s.ranges.shape == (180,) for s in scans)
    p = params(max_valid_range_m=81.0)
    counts = []
    for scan in scans:
        obs = extract_lines(scan, p)
        assert_well_formed(obs)
        assert obs.truth_ids is None
        counts.append(len(obs))
        lengths = np.linalg.norm(obs.endpoints[:, 1] - obs.endpoints[:, 0], axis=1)
        assert np.all(lengths >= p.min_length_m)
        # Every segment lies on readings: its end points are near measured points.
        pts, _ = scan_points(scan, p)
        for end in obs.endpoints.reshape(-1, 2):
            assert np.min(np.linalg.norm(pts - end, axis=1)) < 0.1
    assert all(2 <= c <= 30 for c in counts)
    assert 3.0 <= float(np.mean(counts)) <= 15.0


# ---------------------------------------------------------------------------------------------
# Benchmark helper
# ---------------------------------------------------------------------------------------------


def test_benchmark_rows_report_rates_for_each_beam_count() -> None:
    rows = benchmark_line_extraction(beams=(180, 361), repeats=1, scans=5)
    assert [row["beams"] for row in rows] == [180, 361]
    for row in rows:
        assert row["scans_per_s"] > 0.0
        assert row["us_per_scan"] == pytest.approx(1e6 / row["scans_per_s"])
        assert row["ratio_to_target"] == pytest.approx(row["scans_per_s"] / 5000.0)
        assert row["lines_per_scan"] >= 2.0  # a room scan shows several walls
        assert row["batch_scans"] >= 2 and row["batch_scans_per_s"] > 0.0
        assert row["batch_speedup_cpu"] > 0.0


def test_synthetic_room_scans_are_reproducible() -> None:
    a, b = synthetic_room_scans(361, count=3), synthetic_room_scans(361, count=3)
    assert all(np.array_equal(x.ranges, y.ranges) for x, y in zip(a, b, strict=True))
    assert all(x.ranges.shape == (361,) for x in a)


def _reference_split(xy: FloatArray, start: int, end: int, p: LineExtractionParams) -> list[int]:
    """The split rule of :func:`extract_lines` done directly: every visit measures each point's
    distance to the segment's total-least-squares line (SVD) and cuts at the point farthest
    from the chord. Returns the kept segments as a flat list of (start, end) pairs."""
    out: list[int] = []
    stack = [(start, end)]
    while stack:
        s, e = stack.pop()
        pts = xy[:, s:e].T
        centred = pts - pts.mean(axis=0)
        normal = np.linalg.svd(centred, full_matrices=False)[2][1]
        k = -1
        if np.abs(centred @ normal).max() > p.split_distance_m:
            chord = pts[-1] - pts[0]
            k = int(np.abs((pts - pts[0]) @ np.array([chord[1], -chord[0]])).argmax())
        if 0 < k < e - s - 1:
            j = s + k
            if e - j - 1 >= p.min_points:
                stack.append((j + 1, e))
            if j - s >= p.min_points:
                stack.append((s, j))
        else:
            out += [s, e]
    return out


@settings(max_examples=60, deadline=None)
@given(
    corners=st.lists(st.tuples(st.floats(-4.0, 4.0), st.floats(-4.0, 4.0)), min_size=2, max_size=5),
    noise=st.sampled_from([0.0, 0.01, 0.03, 0.05]),
    seed=st.integers(0, 2**16),
)
def test_split_decides_as_the_per_point_rule(
    corners: list[tuple[float, float]], noise: float, seed: int
) -> None:
    """The split decides from running sums (the segment's sum of squared distances to its line
    bounds the largest distance both ways) and looks at the points only in between: the
    segments must be those of the per-point rule, on noisy polylines of every shape."""
    vertices = np.array(corners)
    # A side of (almost) zero length puts its 20+ points on one spot: the farthest point from
    # the chord is then a tie between coincident points, which no split rule can decide alike.
    assume(bool(np.all(np.hypot(*np.diff(vertices, axis=0).T) > 0.05)))
    rng = np.random.default_rng(seed)
    pieces = [
        a + np.linspace(0.0, 1.0, 20 + int(60 * rng.random()), endpoint=False)[:, None] * (b - a)
        for a, b in itertools.pairwise(vertices)
    ]
    xy = np.ascontiguousarray(np.concatenate(pieces).T)
    xy += rng.normal(0.0, noise, xy.shape) if noise > 0.0 else 0.0
    p = params()
    starts, ends, _, _ = _split(xy, [_Cluster(0, xy.shape[1], False)], p)
    got = [i for pair in zip(starts, ends, strict=True) for i in pair]
    assert got == _reference_split(xy, 0, xy.shape[1], p)
