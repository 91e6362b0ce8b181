"""Line-noise calibration against a reference (lineslam.line_calibration) on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lineslam.frontend.line_extraction import LineExtractionParams, extract_lines
from lineslam.geometry import observe_line
from lineslam.line_calibration import (
    Gate,
    NoiseModel,
    Pairs,
    ScanLines,
    fit_line_noise,
    map_innovations,
    match_pairs,
    nis_summary,
    segment_point_counts,
)
from lineslam.records import ScanRecord

ROOM = (-3.0, 4.0, -2.0, 2.5)  # x_min, x_max, y_min, y_max: a rectangular room
# The room's walls as world lines (ρ ≥ 0, φ): x = x_min, x = x_max, y = y_min, y = y_max.
WALLS = np.array([[3.0, math.pi], [4.0, 0.0], [2.0, -math.pi / 2], [2.5, math.pi / 2]])


def _room_scan(pose: np.ndarray, sigma: float, rng: np.random.Generator) -> ScanRecord:
    """A 360-beam scan of the room from ``pose`` with Gaussian range noise ``sigma``."""
    n = 360
    bearings = -math.pi + (2 * math.pi / n) * np.arange(n)
    d = pose[2] + bearings
    c, s = np.cos(d), np.sin(d)
    x0, x1, y0, y1 = ROOM
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (x1 - pose[0]) / c, (x0 - pose[0]) / c)
        ty = np.where(s > 0, (y1 - pose[1]) / s, (y0 - pose[1]) / s)
    r = np.minimum(np.where(tx > 0, tx, np.inf), np.where(ty > 0, ty, np.inf))
    r = r + sigma * rng.standard_normal(n)
    return ScanRecord(
        stamp=0.0,
        angle_min=-math.pi,
        angle_increment=2 * math.pi / n,
        ranges=r,
        range_min=0.05,
        range_max=30.0,
    )


def _frame(pose: np.ndarray, sigma: float, rng: np.random.Generator) -> ScanLines:
    params = LineExtractionParams(range_sigma_m=sigma, bearing_sigma_deg=0.0)
    scan = _room_scan(pose, sigma, rng)
    obs = extract_lines(scan, params)
    counts = np.full(len(obs), 10.0)
    return ScanLines(pose, obs.lines, obs.covariances, obs.endpoints, counts)


def _poses(rng: np.random.Generator, k: int) -> np.ndarray:
    return np.column_stack(
        [rng.uniform(-1.5, 2.5, k), rng.uniform(-1.0, 1.5, k), rng.uniform(-math.pi, math.pi, k)]
    )


def _room_pairs(rng: np.random.Generator, sigma: float, jitter: tuple[float, float]) -> Pairs:
    """Pairs between scans of the room taken at true poses, placed at jittered poses."""
    parts = []
    for true_a, true_b in zip(_poses(rng, 80), _poses(rng, 80), strict=True):
        a, b = _frame(true_a, sigma, rng), _frame(true_b, sigma, rng)
        noise = np.array([jitter[0], jitter[0], jitter[1]])
        a = ScanLines(
            a.pose + noise * rng.standard_normal(3), a.lines, a.covariances, a.endpoints, a.points
        )
        b = ScanLines(
            b.pose + noise * rng.standard_normal(3), b.lines, b.covariances, b.endpoints, b.points
        )
        parts.append(match_pairs(a, b, Gate(rho_m=0.5, phi_rad=math.radians(10.0))))
    return Pairs.concat(parts)


def test_lines_of_scans_with_known_noise_give_nis_of_one_per_dof() -> None:
    rng = np.random.default_rng(3)
    pairs = _room_pairs(rng, 0.01, (0.0, 0.0))
    assert len(pairs) > 100  # most of the room's four walls pair up
    # The core is χ²(2) (median 1.386); the extractor's few lines bent by a corner point make
    # a tail, so the median, not the mean, is the statistic.
    right = nis_summary(pairs.nis(NoiseModel()))["median_ratio"]
    assert 0.8 < right < 1.5
    # The statistic can fail: a model 4× too confident is seen as such.
    assert nis_summary(pairs.nis(NoiseModel(fit_scale=0.25)))["median_ratio"] > 3.0


def test_reference_jitter_is_carried_into_the_pair_covariance() -> None:
    rng = np.random.default_rng(4)
    jitter = (0.02, math.radians(0.5))
    pairs = _room_pairs(rng, 0.01, jitter)
    without = nis_summary(pairs.nis(NoiseModel()))["median_ratio"]
    with_ref = nis_summary(pairs.nis(NoiseModel(1.0, 0.0, 0.0, *jitter)))["median_ratio"]
    assert without > 3.0  # the pose errors dominate the innovations
    assert 0.8 < with_ref < 1.5
    baked = pairs.with_reference(*jitter)
    assert np.allclose(baked.nis(NoiseModel().baked()), pairs.nis(NoiseModel(1.0, 0, 0, *jitter)))


def _synthetic_pairs(
    rng: np.random.Generator, n: int, truth: NoiseModel, outliers: float, gate: Gate
) -> Pairs:
    """Pairs with random fit covariances and Jacobians whose innovations follow ``truth`` and
    a share ``outliers`` of uniform draws over the gate."""
    terms = np.zeros((n, 5, 2, 2))
    for i in range(n):
        sr, sp = rng.uniform(0.003, 0.02), math.radians(rng.uniform(0.05, 0.6))
        corr = rng.uniform(-0.8, 0.8)
        c = np.array([[sr**2, corr * sr * sp], [corr * sr * sp, sp**2]])
        lever = rng.uniform(-3.0, 3.0)
        j = np.array([[1.0, lever], [0.0, 1.0]])
        e_r, e_p = np.diag([1.0, 0.0]), np.diag([0.0, 1.0])
        h = np.array([[1.0, 0.0, lever], [0.0, 0.0, 1.0]])
        terms[i] = [
            c + j @ c @ j.T,
            e_r + j @ e_r @ j.T,
            e_p + j @ e_p @ j.T,
            2 * h @ np.diag([1.0, 1.0, 0.0]) @ h.T,
            2 * h @ np.diag([0, 0, 1.0]) @ h.T,
        ]
    pairs = Pairs(np.zeros((n, 2)), terms, np.ones(n), np.ones(n), np.ones(n))
    cov = pairs.covariances(truth)
    v = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n, 2)))
    bad = rng.random(n) < outliers
    v[bad] = rng.uniform([-gate.rho_m, -gate.phi_rad], [gate.rho_m, gate.phi_rad], (bad.sum(), 2))
    inside = (np.abs(v[:, 0]) < gate.rho_m) & (np.abs(v[:, 1]) < gate.phi_rad)
    return Pairs(
        v[inside],
        terms[inside],
        np.ones(inside.sum()),
        np.ones(inside.sum()),
        np.ones(inside.sum()),
    )


def test_the_fit_recovers_a_known_wall_error_despite_outliers() -> None:
    rng = np.random.default_rng(5)
    gate = Gate()
    truth = NoiseModel(0.5, 0.015, math.radians(0.4), 0.01, math.radians(0.1))
    pairs = _synthetic_pairs(rng, 4000, truth, 0.05, gate)
    fit = fit_line_noise(
        pairs, NoiseModel(1.0, 0.0, 0.0, truth.ref_xy_m, truth.ref_theta_rad), gate
    )
    assert fit.model.fit_scale == pytest.approx(0.5, rel=0.3)
    assert fit.model.sigma_rho_m == pytest.approx(0.015, rel=0.15)
    assert math.degrees(fit.model.sigma_phi_rad) == pytest.approx(0.4, rel=0.15)
    assert fit.outlier_share == pytest.approx(0.05, abs=0.02)
    # The held-in NIS of the fitted model is χ²(2)-like in its core.
    summary = nis_summary(pairs.nis(fit.model))
    assert summary["median_ratio"] == pytest.approx(1.0, abs=0.12)


def _wall_frames(
    rng: np.random.Generator, steps: int, sigma: tuple[float, float], shared: bool
) -> list[ScanLines]:
    """Frames seeing the room's walls with line noise of σ (ρ m, φ rad): independent per
    sighting, or (``shared``) the same error for every sighting of a wall."""
    cov = np.diag([sigma[0] ** 2, sigma[1] ** 2])
    fixed = rng.standard_normal((4, 2)) * sigma
    frames = []
    for pose in _poses(rng, steps):
        lines, ends = [], []
        for w, wall in enumerate(WALLS):
            z, _, _ = observe_line(pose, wall)
            err = fixed[w] if shared else rng.standard_normal(2) * sigma
            z = z + err
            n = np.array([math.cos(z[1]), math.sin(z[1])])
            t = np.array([-n[1], n[0]])
            lines.append(z)
            ends.append([z[0] * n - 1.0 * t, z[0] * n + 1.0 * t])
        frames.append(
            ScanLines(
                pose,
                np.array(lines),
                np.repeat(cov[None], 4, axis=0),
                np.array(ends),
                np.full(4, 10.0),
            )
        )
    return frames


def test_map_test_is_consistent_for_independent_errors_and_grows_for_shared_ones() -> None:
    rng = np.random.default_rng(6)
    sigma = (0.01, math.radians(0.3))
    nis, count = map_innovations(_wall_frames(rng, 200, sigma, shared=False), NoiseModel())
    assert nis.size > 500
    assert 1.6 < float(np.mean(nis)) < 2.5
    late = count >= 50
    assert 1.4 < float(np.mean(nis[late])) < 2.8
    nis_s, count_s = map_innovations(_wall_frames(rng, 200, sigma, shared=True), NoiseModel())
    # A shared error is invisible at first and then exceeds the shrinking fused covariance.
    assert float(np.mean(nis_s[count_s >= 50])) < 0.2 * float(np.mean(nis[late]))


def test_segment_point_counts_count_points_on_the_segment_only() -> None:
    xs = np.linspace(0.0, 2.0, 21)
    on = np.column_stack([xs, np.full(21, 1.0)])
    off = np.array([[1.0, 1.5], [3.0, 1.0], [-1.0, 1.0]])
    line = np.array([[1.0, math.pi / 2]])  # y = 1
    ends = np.array([[[0.0, 1.0], [2.0, 1.0]]])
    assert segment_point_counts(np.vstack([on, off]), line, ends, 0.05)[0] == 21
