"""The motion-input covariance calibration (lineslam.calibration) on hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.calibration import (
    CovarianceModel,
    consistency,
    fit_model,
    increments,
    make_windows,
    nees_values,
    pose_difference,
)
from lineslam.frontend.icp import IcpParams, floor_covariance, icp, prepare_reference
from lineslam.geometry import compose, compound


def _random_spd(rng: np.random.Generator, n: int, size: float) -> np.ndarray:
    a = rng.normal(size=(n, 3, 3)) * size
    return np.einsum("nij,nkj->nik", a, a) + 1e-9 * np.eye(3)


def _trajectory(rng: np.random.Generator, n: int) -> np.ndarray:
    """Increments of a robot driving 0.2–1 m and turning up to ±30° per step."""
    return np.column_stack(
        [rng.uniform(0.2, 1.0, n), rng.normal(0.0, 0.05, n), rng.uniform(-0.5, 0.5, n)]
    )


def _poses(u: np.ndarray) -> np.ndarray:
    out = [np.zeros(3)]
    for step in u:
        out.append(compose(out[-1], step))
    return np.array(out)


MODEL = CovarianceModel(
    scale=6.0,
    sigma_xy_m=0.004,
    xy_per_m=0.01,
    sigma_theta_rad=np.deg2rad(0.1),
    theta_per_rad=0.01,
    theta_per_m_rad=np.deg2rad(0.1),
)


def test_calibrated_covariance_is_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(1)
    raw = _random_spd(rng, 200, 0.003)
    raw[:50] = 0.0  # a degenerate Hessian covariance: the floor alone must keep it PD
    cov = MODEL.apply(raw, _trajectory(rng, 200))
    assert np.allclose(cov, np.swapaxes(cov, 1, 2))
    assert np.all(np.linalg.eigvalsh(cov) > 0.0)


def test_calibrated_covariance_grows_with_the_increment() -> None:
    rng = np.random.default_rng(2)
    raw = _random_spd(rng, 100, 0.003)
    small = np.column_stack([np.full(100, 0.1), np.zeros(100), np.full(100, 0.05)])
    for bigger in (small * [5.0, 1.0, 1.0], small * [1.0, 1.0, 6.0]):
        gap = MODEL.apply(raw, bigger) - MODEL.apply(raw, small)
        eig = np.linalg.eigvalsh(gap)
        assert np.all(eig >= -1e-15)  # bigger ⪰ smaller (Loewner order)
        assert np.all(eig.max(axis=1) > 0.0)  # and strictly bigger somewhere


def test_icp_floor_matches_the_model_and_grows() -> None:
    params = IcpParams(
        min_sigma_xy_m=0.004,
        xy_per_m=0.01,
        min_sigma_theta_deg=0.1,
        theta_per_rad_deg=0.5,
        theta_per_m_deg=0.1,
    )
    model = CovarianceModel(
        scale=0.0,
        sigma_xy_m=0.004,
        xy_per_m=0.01,
        sigma_theta_rad=np.deg2rad(0.1),
        theta_per_rad=np.deg2rad(0.5),
        theta_per_m_rad=np.deg2rad(0.1),
    )
    u = np.array([0.6, -0.3, 0.4])
    assert np.allclose(floor_covariance(u, params), model.apply(np.zeros((1, 3, 3)), u[None])[0])
    assert np.all(np.diag(floor_covariance(2 * u, params)) > np.diag(floor_covariance(u, params)))
    # Without growth terms the floor is the constant one of before.
    plain = IcpParams()
    assert np.allclose(
        np.diag(floor_covariance(u, plain)),
        [0.005**2, 0.005**2, np.deg2rad(0.1) ** 2],
    )


def _synthetic_matcher(
    rng: np.random.Generator, n: int, model: CovarianceModel, jitter: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A matcher whose increment errors are drawn from ``model`` applied to its own (raw)
    Hessian covariances, and a reference that is truth plus independent pose jitter."""
    truth_u = _trajectory(rng, n)
    raw = _random_spd(rng, n, 0.002)
    cov = model.apply(raw, truth_u)
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
    measured = truth_u + noise
    truth = _poses(truth_u)
    ref = truth + rng.normal(size=truth.shape) * [jitter[0], jitter[0], jitter[1]]
    return measured, raw, ref, truth


def test_a_matcher_drawn_from_its_model_is_judged_consistent() -> None:
    rng = np.random.default_rng(3)
    u, raw, _, truth = _synthetic_matcher(rng, 3000, MODEL, (0.0, 0.0))
    errors = pose_difference(u, increments(truth))
    good = consistency(nees_values(errors, MODEL.apply(raw, u)))
    assert good["mean"] == pytest.approx(3.0, rel=0.1)
    assert good["inside"] == pytest.approx(0.99, abs=0.01)
    # Today's kind of error: the Hessian alone is overconfident and is judged so.
    hessian_only = CovarianceModel(scale=1.0)
    bad = consistency(nees_values(errors, hessian_only.apply(raw, u)))
    assert bad["mean"] > 10.0
    assert bad["inside"] < 0.9


def test_windows_compound_the_step_covariances() -> None:
    """The window covariance equals sequential first-order compounding (geometry.compound)."""
    rng = np.random.default_rng(4)
    u = _trajectory(rng, 12)
    raw = _random_spd(rng, 12, 0.003)
    ref = _poses(u)
    win = make_windows(u, raw, ref, 4)
    assert win.errors.shape == (3, 3)
    assert np.allclose(win.errors, 0.0, atol=1e-12)
    cov = win.covariance(MODEL, 0.0, 0.0)
    steps = MODEL.apply(raw, u)
    for w in range(3):
        pose, p = np.zeros(3), np.zeros((3, 3))
        for m in range(4 * w, 4 * w + 4):
            pose, j1, j2 = compound(pose, u[m])
            p = j1 @ p @ j1.T + j2 @ steps[m] @ j2.T
        assert np.allclose(cov[w], p, rtol=1e-10, atol=1e-15)


def test_fit_recovers_the_model_and_the_reference_jitter() -> None:
    """Errors drawn from a known model against a jittered reference: the fit over windows of
    several lengths finds the model's scale and the jitter, and the fitted model is judged
    consistent on new data from the same matcher."""
    rng = np.random.default_rng(5)
    truth_model = CovarianceModel(scale=8.0, sigma_xy_m=0.005, sigma_theta_rad=np.deg2rad(0.15))
    jitter = (0.01, np.deg2rad(0.2))
    u, raw, ref, _ = _synthetic_matcher(rng, 4000, truth_model, jitter)
    windows = [make_windows(u, raw, ref, k) for k in (1, 4, 16, 64)]
    fixed = {"xy_per_m": 0.0, "theta_per_rad": 0.0, "theta_per_m_rad": 0.0}
    fit = fit_model(windows, fixed=fixed)
    assert fit.model.scale == pytest.approx(8.0, rel=0.25)
    assert fit.reference_xy_m == pytest.approx(jitter[0], rel=0.25)
    assert fit.reference_theta_rad == pytest.approx(jitter[1], rel=0.25)
    u2, raw2, ref2, truth2 = _synthetic_matcher(rng, 2000, truth_model, jitter)
    errors = pose_difference(u2, increments(truth2))
    held = consistency(nees_values(errors, fit.model.apply(raw2, u2)))
    assert 0.97 <= held["inside"] <= 1.0
    assert held["mean"] == pytest.approx(3.0, rel=0.2)
    # Against the jittered reference, the NEES is only consistent with the jitter counted in.
    long = make_windows(u2, raw2, ref2, 1)
    without = consistency(nees_values(long.errors, long.covariance(fit.model, 0.0, 0.0)))
    with_ref = consistency(nees_values(long.errors, long.covariance(fit.model, *jitter)))
    assert without["mean"] > 1.3 * with_ref["mean"]
    assert with_ref["mean"] == pytest.approx(3.0, rel=0.2)


def test_anchored_reference_covariance_grows_with_the_lever_arm() -> None:
    from lineslam.evaluate import anchored_reference_covariance, nees_inside_fraction

    ref = np.column_stack([np.linspace(0.0, 20.0, 11), np.zeros(11), np.zeros(11)])
    cov = anchored_reference_covariance(ref, 0.01, np.deg2rad(0.3))
    assert np.allclose(cov[0], 0.0)  # the anchor is the run's start by construction
    assert np.all(np.linalg.eigvalsh(cov[1:]) > 0.0)
    lateral = cov[1:, 1, 1]
    assert np.all(np.diff(lateral) > 0.0)  # heading error of the anchor swings far poses more
    assert lateral[-1] == pytest.approx(2 * 0.01**2 + (20.0 * np.deg2rad(0.3)) ** 2)
    # A run whose error is as large as the reference's own: inconsistent until it is counted.
    rng = np.random.default_rng(6)
    est = ref + rng.normal(size=ref.shape) * [0.1, 0.1, 0.01]
    tight = np.tile(np.diag([1e-4, 1e-4, 1e-6]), (11, 1, 1))
    wide = anchored_reference_covariance(ref, 0.1, 0.01)
    plain = nees_inside_fraction(est, tight, ref)
    counted = nees_inside_fraction(est, tight, ref, reference_covariances=wide)
    assert counted["mean_nees"] < plain["mean_nees"]
    assert counted["inside_fraction"] >= plain["inside_fraction"]


def test_a_gross_mismatch_gets_a_covariance_that_covers_it() -> None:
    from lineslam.frontend.icp import disagreement_inflation

    c = np.diag([0.01**2, 0.01**2, np.deg2rad(0.3) ** 2])
    q = np.diag([0.03**2, 0.03**2, np.deg2rad(1.0) ** 2])
    agree = np.array([0.02, -0.01, np.deg2rad(0.5)])
    assert disagreement_inflation(agree, c, q, 0.9999) == 1.0
    gross = np.array([0.05, -0.1, np.deg2rad(20.0)])  # a wrong local minimum, 20° off
    factor = disagreement_inflation(gross, c, q, 0.9999)
    assert factor > 10.0
    # After inflation the disagreement is an ordinary one (D² = 3, the χ²(3) mean).
    assert float(gross @ np.linalg.solve(factor * c + q, gross)) == pytest.approx(3.0)
    # The gate only decides whether to inflate, not by how much.
    assert disagreement_inflation(gross, c, q, 0.5) == pytest.approx(factor)


def test_correspondence_exponent_stops_the_covariance_shrinking_with_more_points() -> None:
    """Twice the points of the same scan (each beam twice, so its error is the same): the
    Hessian covariance halves, though the match is no better; with exponent 1 it does not."""
    from lineslam.frontend.line_extraction import LineExtractionParams, scan_points
    from lineslam.sim import SimConfig, default_world
    from lineslam.sim.robot import NoiseStreams, Sensors

    world = default_world()
    cfg = SimConfig(range_sigma_m=0.01, seed=3)
    sensors = Sensors(world, cfg, NoiseStreams.from_seed(3))
    a, u_true = np.array([1.0, 0.5, 0.2]), np.array([0.3, -0.05, 0.1])
    scan_a = scan_points(sensors.scan(sensors.cast(a), 0.0), LineExtractionParams())[0]
    scan_b = scan_points(
        sensors.scan(sensors.cast(compose(a, u_true)), 0.0), LineExtractionParams()
    )[0]
    twice = np.vstack([scan_b, scan_b])
    for exponent, ratio in ((0.0, 0.5), (1.0, 1.0)):
        params = IcpParams(
            correspondence_exponent=exponent, min_sigma_xy_m=0.0, min_sigma_theta_deg=0.0
        )
        ref = prepare_reference(scan_a, params)
        once, double = icp(ref, scan_b, u_true, params), icp(ref, twice, u_true, params)
        assert once.ok and double.ok
        assert np.allclose(double.covariance, ratio * once.covariance, rtol=0.02)
