"""The GTSAM smoothing baseline: factor Jacobians, the recorded inputs, and EKF vs smoothing."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from lineslam.config import Config
from lineslam.geometry import between, compose, wrap_angle
from lineslam.records import OdometryRecord, PointObservations, Record, TruthMap, TruthRecord
from lineslam.sim import SimulatedSource

gtsam = pytest.importorskip("gtsam")

from lineslam.jobs.smoothing import (  # noqa: E402  (after the importorskip of the extra)
    InputRecorder,
    line_error,
    run_and_smooth,
    smooth,
)


def _tangent_jacobians(pose: np.ndarray, line: np.ndarray, z: np.ndarray, r: np.ndarray):
    """Central differences of the whitened error over GTSAM's Pose2 retract and Point2."""
    eps = 1e-6
    p0 = gtsam.Pose2(*pose)

    def err(p: Any, ln: np.ndarray) -> np.ndarray:
        return line_error(np.array([p.x(), p.y(), p.theta()]), ln, z, r)[0]

    j_pose = np.zeros((2, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        diff = err(p0.retract(d), line) - err(p0.retract(-d), line)
        diff[1] = wrap_angle(diff[1])
        j_pose[:, k] = diff / (2 * eps)
    j_line = np.zeros((2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        diff = err(p0, line + d) - err(p0, line - d)
        diff[1] = wrap_angle(diff[1])
        j_line[:, k] = diff / (2 * eps)
    return j_pose, j_line


@pytest.mark.parametrize(
    ("pose", "line", "z"),
    [
        ([1.0, 2.0, 0.3], [4.0, 0.5], [1.9, 0.2]),
        ([-2.0, 0.5, -2.8], [3.0, 2.9], [4.4, -0.6]),  # φ near the ±π wrap
        ([3.0, 0.0, 0.1], [3.05, 0.0], [0.05, -0.1]),  # robot almost on the line: ρ ≈ 0
        ([3.0, 0.0, 0.1], [2.98, 0.0], [0.02, 3.04]),  # ... and on its other side (flipped)
    ],
)
def test_line_factor_jacobians_match_central_differences(
    pose: list[float], line: list[float], z: list[float]
) -> None:
    p, ln, zz = np.array(pose), np.array(line), np.array(z)
    r = np.array([[0.01, 0.002], [0.002, 0.004]])
    _, j_pose, j_line = line_error(p, ln, zz, r)
    num_pose, num_line = _tangent_jacobians(p, ln, zz, r)
    np.testing.assert_allclose(j_pose, num_pose, atol=1e-6)
    np.testing.assert_allclose(j_line, num_line, atol=1e-6)


def test_line_error_is_zero_for_a_perfect_observation_in_either_sign() -> None:
    from lineslam.geometry import observe_line

    pose, line = np.array([1.0, -1.0, 0.4]), np.array([5.0, 1.0])
    z = observe_line(pose, line)[0]
    r = np.diag([0.01, 0.001])
    np.testing.assert_allclose(line_error(pose, line, z, r)[0], 0.0, atol=1e-12)
    flipped = np.array([-z[0], wrap_angle(z[1] + np.pi)])  # the same line, other convention
    np.testing.assert_allclose(line_error(pose, line, flipped, r)[0], 0.0, atol=1e-12)


def short_world(laps: float, seed: int = 0) -> Config:
    base = Config()
    return base.model_copy(update={"sim": base.sim.model_copy(update={"laps": laps, "seed": seed})})


@pytest.fixture(scope="module")
def half_lap() -> tuple:
    cfg = short_world(0.5)
    return run_and_smooth(SimulatedSource(cfg.sim), cfg, method="lm")


def test_recorder_keeps_every_association_and_creation(half_lap: tuple) -> None:
    result, sm = half_lap
    assert sm.unmatched_new_features == 0
    assert result.steps == sm.poses.shape[0]
    # Factors: prior + (K − 1) odometry + one per association + one per created feature.
    n_features = len(sm.features)
    pairs = result.associations.correct + result.associations.wrong
    assert sm.factors == 1 + (result.steps - 1) + pairs + n_features
    assert sm.variables == result.steps + n_features


def test_smoothing_is_not_worse_than_the_ekf(half_lap: tuple) -> None:
    _, sm = half_lap
    assert np.isfinite(sm.ate_ekf_m) and np.isfinite(sm.ate_smoothing_m)
    assert sm.ate_smoothing_m <= sm.ate_ekf_m
    assert sm.ratio >= 1.0
    assert sm.final_error < sm.initial_error
    assert sm.smoothing_time_s > 0 and sm.ekf_time_s > 0
    assert sm.to_json()["ratio_ekf_over_smoothing"] == pytest.approx(sm.ratio)


def test_final_error_matches_the_noise_model(half_lap: tuple) -> None:
    """At the optimum 2·error ~ χ²(residual dim − variable dim): the noise models are right.

    Residuals: 3 (prior) + 3(K − 1) (odometry) + 2(pairs + features); variables: 3K + 2·features;
    so dof = 2·pairs: the odometry and the creating sightings are "used up" by the variables.
    """
    from scipy.stats import chi2

    result, sm = half_lap
    pairs = result.associations.correct + result.associations.wrong
    dof = 2 * pairs
    assert chi2.ppf(0.001, dof) < 2 * sm.final_error < chi2.ppf(0.999, dof)


def test_isam2_agrees_with_batch() -> None:
    cfg = short_world(0.25, seed=2)
    from lineslam.jobs.runner import run

    recorder = InputRecorder(cfg.motion)
    result = run(SimulatedSource(cfg.sim), cfg, on_step=recorder)
    batch = smooth(result, recorder, method="lm")
    incremental = smooth(result, recorder, method="isam2")
    np.testing.assert_allclose(incremental.poses[:, :2], batch.poses[:, :2], atol=2e-3)
    assert incremental.ate_smoothing_m == pytest.approx(batch.ate_smoothing_m, rel=0.1)


def test_mismatched_inputs_are_rejected() -> None:
    cfg = short_world(0.1)
    from lineslam.jobs.runner import run

    result = run(SimulatedSource(cfg.sim), cfg)
    with pytest.raises(ValueError, match="InputRecorder"):
        smooth(result, InputRecorder(cfg.motion))


# -- points through BearingRangeFactor2D -------------------------------------------------------

LANDMARKS = np.array([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.5], [0.5, -3.0], [2.0, 2.0], [-2, -2]])


class PointWorld:
    """A robot on a circle of radius 1.5 m seeing six landmarks with range-bearing noise."""

    name = "points"
    truth_map = TruthMap(points=LANDMARKS, point_ids=np.arange(len(LANDMARKS)))

    def __init__(self, seed: int, steps: int = 120) -> None:
        self.seed, self.steps = seed, steps

    def __iter__(self) -> Iterator[Record]:
        rng = np.random.default_rng(self.seed)
        r = np.diag([0.05**2, np.deg2rad(1.0) ** 2])
        sxy, sth = 0.025, np.deg2rad(2.0)
        truth = [
            np.array([1.5 * np.cos(a), 1.5 * np.sin(a), a + np.pi / 2])
            for a in np.linspace(0, 2 * np.pi, self.steps)
        ]
        odom = truth[0].copy()
        for k, pose in enumerate(truth):
            if k:
                u = between(truth[k - 1], pose) + rng.normal(0, [sxy, sxy, sth])
                odom = compose(odom, u)
            t = float(k)
            yield TruthRecord(t, pose.copy())
            yield OdometryRecord(t, odom.copy())
            d = LANDMARKS - pose[:2]
            z = np.column_stack(
                [np.hypot(d[:, 0], d[:, 1]), wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2])]
            )
            z = z + rng.multivariate_normal(np.zeros(2), r, size=len(z))
            yield PointObservations(t, z, np.repeat(r[None], len(z), axis=0))


def test_point_landmarks_are_smoothed_with_bearing_range_factors() -> None:
    pytest.importorskip("lineslam.features.points")
    cfg = Config()
    _, sm = run_and_smooth(PointWorld(seed=5), cfg, source_kind="points")
    assert sm.unmatched_new_features == 0
    assert len(sm.features) == len(LANDMARKS)
    assert sm.ate_smoothing_m <= sm.ate_ekf_m
    landmark_err = [min(np.hypot(*(value - LANDMARKS).T)) for value in sm.features.values()]
    assert max(landmark_err) < 0.2
