"""evaluate.py and the Monte Carlo statistics: NEES/NIS on hand-computed cases, χ² bands
against scipy's quantiles and against sampling, ATE and relations on hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lineslam.evaluate import (
    ate_rmse,
    ate_rmse_aligned,
    chi2_band,
    nees,
    pose_errors,
    relation_errors,
    step_nees,
)
from lineslam.features.base import FeatureKind
from lineslam.geometry import compose
from lineslam.jobs.montecarlo import RunTrace, normalized_chi2_band, summarize
from lineslam.slam.state import JointState

# -- NEES / NIS -------------------------------------------------------------------------------


def test_nees_diagonal_hand_case() -> None:
    # e = (1, 2, 0), P = diag(1, 4, 1): 1²/1 + 2²/4 + 0 = 2.
    assert nees(np.array([1.0, 2.0, 0.0]), np.diag([1.0, 4.0, 1.0])) == pytest.approx(2.0)


def test_nees_correlated_hand_case() -> None:
    # P = [[2, 1], [1, 2]], P⁻¹ = [[2, −1], [−1, 2]] / 3, e = (1, 1): (2 − 1 − 1 + 2) / 3.
    assert nees(np.ones(2), np.array([[2.0, 1.0], [1.0, 2.0]])) == pytest.approx(2.0 / 3.0)


def test_nees_is_vectorized_over_stacks() -> None:
    e = np.array([[1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    p = np.array([np.eye(3), np.diag([1.0, 9.0, 1.0])])
    np.testing.assert_allclose(nees(e, p), [1.0, 1.0])


def test_pose_errors_wrap_heading() -> None:
    e = pose_errors(np.array([0.0, 0.0, np.pi - 0.1]), np.array([0.0, 0.0, -np.pi + 0.1]))
    assert e[2] == pytest.approx(-0.2)


def test_update_nis_hand_case() -> None:
    """One line seen from the origin with a certain robot: S = P_ff + R, NIS = vᵀ S⁻¹ v.

    At the origin g(x_r, z) = z with G_z = I, so P_ff = R₀; with P_rr = 0 the robot adds
    nothing and H_f = I. R₀ = R = diag(0.01, 0.0004), v = (0.2, 0.02):
    NIS = 0.2² / 0.02 + 0.02² / 0.0008 = 2 + 0.5 = 2.5 with 2 dof.
    """
    r = np.diag([0.01, 0.0004])
    state = JointState(np.zeros(3), covariance=np.zeros((3, 3)))
    state.augment(np.array([[2.0, 0.3]]), r[None], FeatureKind.LINE)
    np.testing.assert_allclose(state.feature_covariances([0])[0], r, atol=1e-15)
    h_r = np.array([[[-np.cos(0.3), -np.sin(0.3), 0.0], [0.0, 0.0, -1.0]]])
    h_f = np.eye(2)[None]
    report = state.update([0], np.array([[0.2, 0.02]]), h_r, h_f, r[None])
    assert report.dof == 2
    assert report.nis == pytest.approx(2.5)


def test_update_nis_matches_dense_formula() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3)) * 0.1
    state = JointState([0.5, -0.2, 0.3], covariance=a @ a.T + 1e-3 * np.eye(3))
    z = np.array([[2.0, 0.1], [3.0, 1.5], [1.5, -2.0]])
    r = np.array([np.diag([0.01, 0.001])] * 3)
    state.augment(z, r, FeatureKind.LINE)
    from lineslam.features.lines import LINE_MODEL

    idx = [0, 2]
    _, h_r, h_f = LINE_MODEL.predict(state.pose, state.feature_values(idx))
    v = np.array([[0.05, -0.01], [-0.03, 0.02]])
    h = np.zeros((4, state.dim))
    for k, j in enumerate(idx):
        h[2 * k : 2 * k + 2, :3] = h_r[k]
        h[2 * k : 2 * k + 2, 3 + 2 * j : 5 + 2 * j] = h_f[k]
    s = h @ state.P @ h.T + np.kron(np.eye(2), r[0])
    expected = v.ravel() @ np.linalg.solve(s, v.ravel())
    report = state.update(idx, v, h_r, h_f, r[:2])
    assert report.nis == pytest.approx(expected, rel=1e-10)
    assert report.dof == 4


# -- χ² bands ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("dof", "runs"), [(1, 1), (2, 1), (3, 1), (3, 20), (3, 50), (2, 7)])
def test_chi2_band_equals_scipy_quantiles(dof: int, runs: int) -> None:
    lo, hi = chi2_band(dof, runs)
    assert lo == pytest.approx(chi2.ppf(0.025, dof * runs) / runs, rel=1e-12)
    assert hi == pytest.approx(chi2.ppf(0.975, dof * runs) / runs, rel=1e-12)


def test_chi2_band_textbook_values() -> None:
    # Tables: χ²₃(0.025) = 0.2158, χ²₃(0.975) = 9.348; N = 50 runs: [2.36, 3.72] (Bar-Shalom).
    lo, hi = chi2_band(3, 1)
    assert (lo, hi) == pytest.approx((0.2158, 9.348), abs=5e-4)
    lo, hi = chi2_band(3, 50)
    assert (lo, hi) == pytest.approx((2.36, 3.72), abs=0.01)


def test_chi2_band_covers_confidence_of_sampled_averages() -> None:
    rng = np.random.default_rng(0)
    runs, trials = 20, 20000
    averages = rng.chisquare(3, size=(trials, runs)).mean(axis=1)
    lo, hi = chi2_band(3, runs)
    coverage = np.mean((averages >= lo) & (averages <= hi))
    assert coverage == pytest.approx(0.95, abs=0.01)


def test_chi2_band_narrows_with_runs_around_dof() -> None:
    widths = [np.subtract(*chi2_band(3, n)[::-1]) for n in (1, 10, 100)]
    assert widths[0] > widths[1] > widths[2]
    lo, hi = chi2_band(3, 1000)
    assert lo < 3.0 < hi


def test_normalized_band_equals_scipy_and_nan_without_dof() -> None:
    band = normalized_chi2_band(np.array([0, 2, 40]))
    assert np.all(np.isnan(band[0]))
    for row, d in zip(band[1:], (2, 40), strict=True):
        assert row[0] == pytest.approx(chi2.ppf(0.025, d) / d)
        assert row[1] == pytest.approx(chi2.ppf(0.975, d) / d)


# -- Monte Carlo statistics on hand-made traces ------------------------------------------------


def _trace(seed: int, nees_v: list[float], nis_v: list[float], dof: list[int]) -> RunTrace:
    k = len(nees_v)
    return RunTrace(
        seed=seed,
        time_s=np.arange(k, dtype=float),
        nees=np.array(nees_v),
        nis=np.array(nis_v),
        nis_dof=np.array(dof),
        position_error_m=np.full(k, 0.1 * (seed + 1)),
        heading_error_rad=np.full(k, 0.01 * (seed + 1)),
        metrics={"map_rmse_rho_m": 0.01 * (seed + 1)},
    )


def test_summarize_hand_case() -> None:
    a = _trace(0, [np.nan, 3.0, 6.0], [2.0, np.nan, 6.0], [2, 0, 4])
    b = _trace(1, [np.nan, 1.0, 2.0], [4.0, 1.0, 2.0], [2, 2, 4])
    s = summarize([a, b])
    # ANEES(t): NaN at step 0 (no NEES), (3 + 1)/2, (6 + 2)/2; time average (2 + 4)/2.
    np.testing.assert_allclose(s.anees_t, [np.nan, 2.0, 4.0])
    assert s.anees == pytest.approx(3.0)
    # Normalized NIS(t) = ΣNIS/Σdof: (2 + 4)/(2 + 2), 1/2 (run a had no update), (6 + 2)/8.
    np.testing.assert_allclose(s.nis_t, [1.5, 0.5, 1.0])
    assert s.nis_band_t[1, 0] == pytest.approx(chi2.ppf(0.025, 2) / 2)
    assert s.nis_band_t[2, 1] == pytest.approx(chi2.ppf(0.975, 8) / 8)
    # RMSE across runs: sqrt((0.1² + 0.2²)/2).
    np.testing.assert_allclose(s.position_rmse_t, np.sqrt((0.01 + 0.04) / 2))
    assert s.nees_band == chi2_band(3, 2)
    assert s.map_error()["map_rmse_rho_m"] == pytest.approx(0.015)
    assert np.isnan(s.median_run_anees)  # the hand-made traces carry no per-run ANEES
    lo, hi = s.nees_band
    assert s.nees_fraction_in_band == pytest.approx(np.mean([lo <= 2.0 <= hi, lo <= 4.0 <= hi]))


def test_summarize_json_has_no_nan() -> None:
    import json

    s = summarize([_trace(0, [np.nan, 3.0], [np.nan, 2.0], [0, 2])])
    text = json.dumps(s.to_json(), allow_nan=False)
    assert '"anees": 3.0' in text


# -- trajectories ------------------------------------------------------------------------------


def _straight(n: int, step: float) -> np.ndarray:
    return np.column_stack([step * np.arange(n), np.zeros(n), np.zeros(n)])


def test_ate_of_shifted_trajectory_is_the_shift() -> None:
    ref = _straight(10, 1.0)
    est = ref + np.array([3.0, 4.0, 0.0])
    assert ate_rmse(est, ref) == pytest.approx(5.0)


def test_ate_ignores_rows_without_reference() -> None:
    ref = _straight(4, 1.0)
    ref[1] = np.nan
    est = ref.copy()
    est[1] = [100.0, 100.0, 0.0]
    assert ate_rmse(np.nan_to_num(est), ref) == pytest.approx(0.0)


def test_aligned_ate_removes_a_rigid_motion() -> None:
    rng = np.random.default_rng(1)
    ref = np.column_stack([rng.uniform(-5, 5, (30, 2)), rng.uniform(-3, 3, 30)])
    frame = np.array([2.0, -1.0, 0.7])
    est = np.array([compose(frame, p) for p in ref])
    assert ate_rmse_aligned(est, ref) == pytest.approx(0.0, abs=1e-9)
    assert ate_rmse(est, ref) > 1.0


def test_relation_errors_of_scaled_odometry() -> None:
    # Estimate steps 1.1 m where the truth steps 1 m: every 1-step relation is 0.1 m off.
    stamps = np.arange(5, dtype=float)
    est = _straight(5, 1.1)
    rel = np.array([[t, t + 1, 1.0, 0.0, 0.0] for t in stamps[:-1]])
    out = relation_errors(stamps, est, rel)
    assert out["count"] == 4
    assert out["trans_mean_m"] == pytest.approx(0.1)
    assert out["trans_std_m"] == pytest.approx(0.0, abs=1e-12)
    assert out["rot_mean_deg"] == pytest.approx(0.0)


def test_relation_errors_of_a_heading_bias() -> None:
    stamps = np.arange(3, dtype=float)
    est = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.deg2rad(5)], [0.0, 0.0, np.deg2rad(10)]])
    rel = np.array([[0, 1, 0, 0, 0], [1, 2, 0, 0, 0]], dtype=float)
    out = relation_errors(stamps, est, rel)
    assert out["rot_mean_deg"] == pytest.approx(5.0)


def test_step_nees_agrees_with_the_filters_own_nees() -> None:
    from lineslam.config import Config
    from lineslam.jobs.runner import run
    from lineslam.sim import SimConfig, SimulatedSource

    sim = SimConfig(seed=4, laps=0.2)
    result = run(SimulatedSource(sim), Config(sim=sim))
    ours = step_nees(result)
    ok = np.isfinite(result.nees)
    assert ok.sum() == result.steps - 1  # every step but the first (P = 0) has a NEES
    np.testing.assert_allclose(ours[ok], result.nees[ok], rtol=1e-9)
