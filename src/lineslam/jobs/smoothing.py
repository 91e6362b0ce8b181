"""A GTSAM smoothing baseline on the filter's own inputs and associations.

How good is the EKF? Compare it with full smoothing over the *same* odometry increments, the
*same* observations and the *same* data associations, so that the only difference is the
estimator: the EKF linearizes once and marginalizes the past; smoothing re-linearizes every
pose and feature and uses all measurements for every pose (Dellaert & Kaess 2017).

Inputs are recorded from a run with :class:`InputRecorder` (an ``on_step`` observer of
``pipeline.run``): per step the odometry increment u (from consecutive dead-reckoning poses)
with its Q from the configured motion model, every associated observation (z, R, feature id)
and the observation each new feature was created from (the one whose inverse model at the
step's pose gives the new feature's value exactly).

The factor graph (Pose2 variables x_k, feature variables l_j):

* a tight prior on x_0 (the filter starts with P = 0 at the same pose);
* ``BetweenFactorPose2(x_{k−1}, x_k, u_k)`` with Q expressed in u_k's tangent space;
* lines (ρ, φ): a ``gtsam.CustomFactor`` with error h(x_k, l_j) − z (signed-ρ prediction, the
  observation aligned to it like the filter's innovation, φ wrapped) and analytic Jacobians
  from ``features.lines``; the Pose2 Jacobian is H_world · blockdiag(R(θ), 1) because GTSAM
  perturbs poses in the body frame;
* points (x, y): ``gtsam.BearingRangeFactor2D`` (noise ordered bearing, range).

Initial values are the filter's estimates. ``smooth`` runs batch Levenberg–Marquardt or
iSAM2 and reports ATE of EKF and smoothing and the time each took. GTSAM is an optional
extra (``pip install 'lineslam[gtsam]'``), imported only here and only when called.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from lineslam.arrays import FloatArray
from lineslam.errors import require
from lineslam.evaluate import ate_rmse, truth_at_steps
from lineslam.features import FeatureKind, model_for
from lineslam.features.lines import LINE_MODEL
from lineslam.geometry import between, wrap_angle

if TYPE_CHECKING:
    from lineslam.config import MotionConfig
    from lineslam.slam.telemetry import Result, StepOutput

Method = Literal["lm", "isam2"]

# The filter starts with P = 0; a prior this tight pins x_0 without making the system stiff.
PRIOR_SIGMA = 1e-6


@dataclass(frozen=True)
class Measurement:
    """One observation of a feature used by the filter at a step."""

    feature_id: int
    kind: FeatureKind
    z: FloatArray  # (2,) line (ρ, φ) or point (range, bearing), robot frame
    r: FloatArray  # (2, 2)


@dataclass
class StepInputs:
    """What the filter consumed at one step."""

    index: int
    u: FloatArray | None  # increment from the previous step (None at step 0)
    q: FloatArray | None
    measurements: list[Measurement] = field(default_factory=list)


class InputRecorder:
    """``on_step`` observer that keeps the inputs of every step for :func:`smooth`.

    Reconstructs, from each StepOutput: u = odom_{k−1} ⊖ odom_k (dead reckoning), Q from the
    motion model (exact unless the source gives increment covariances), the associated
    observations, and the observations that created new features.
    """

    def __init__(self, motion: MotionConfig) -> None:
        self.motion = motion
        self.steps: list[StepInputs] = []
        self.initial_pose: FloatArray | None = None
        self.feature_values: dict[int, FloatArray] = {}  # latest filter value of each feature
        self.feature_kinds: dict[int, FeatureKind] = {}
        self.unmatched_new = 0  # new features whose creating observation was not found
        self._last_odom: FloatArray | None = None

    def __call__(self, step: StepOutput) -> None:
        if self._last_odom is None:
            u = q = None
            self.initial_pose = step.pose.copy()
        else:
            u = between(self._last_odom, step.odometry_pose)
            q = self.motion.covariance(u)
        self._last_odom = step.odometry_pose.copy()
        inputs = StepInputs(step.index, u, q)
        lines, points = step.observations, step.point_observations
        n_lines = len(lines) if lines is not None else 0
        used_lines: set[int] = set()
        used_points: set[int] = set()
        for obs_index, fid in step.associations:
            i = int(obs_index)
            if i < n_lines:
                assert lines is not None
                used_lines.add(i)
                inputs.measurements.append(
                    Measurement(int(fid), FeatureKind.LINE, lines.lines[i], lines.covariances[i])
                )
            else:
                assert points is not None
                used_points.add(i - n_lines)
                j = i - n_lines
                inputs.measurements.append(
                    Measurement(
                        int(fid), FeatureKind.POINT, points.measurements[j], points.covariances[j]
                    )
                )
        snapshot = step.map
        values = {int(i): snapshot.values[k] for k, i in enumerate(snapshot.ids)}
        kinds = {int(i): FeatureKind(int(snapshot.kinds[k])) for k, i in enumerate(snapshot.ids)}
        for fid in step.new_feature_ids:
            if fid not in values:
                self.unmatched_new += 1
                continue
            kind = kinds[fid]
            if kind == FeatureKind.LINE and lines is not None:
                z_all, r_all, used = lines.lines, lines.covariances, used_lines
            elif kind == FeatureKind.POINT and points is not None:
                z_all, r_all, used = points.measurements, points.covariances, used_points
            else:
                self.unmatched_new += 1
                continue
            i_match = _creating_observation(step.pose, kind, values[fid], z_all, used)
            if i_match is None:
                self.unmatched_new += 1
                continue
            used.add(i_match)
            inputs.measurements.append(Measurement(fid, kind, z_all[i_match], r_all[i_match]))
        for fid, value in values.items():
            self.feature_values[fid] = value.copy()
            self.feature_kinds[fid] = kinds[fid]
        self.steps.append(inputs)

    @property
    def n_measurements(self) -> int:
        return sum(len(s.measurements) for s in self.steps)


def _creating_observation(
    pose: FloatArray, kind: FeatureKind, value: FloatArray, z_all: FloatArray, used: set[int]
) -> int | None:
    """The unassociated observation whose inverse model at ``pose`` is exactly ``value``."""
    model = model_for(kind)
    best, best_err = None, 1e-7
    for i in range(z_all.shape[0]):
        if i in used:
            continue
        f = model.initialize(pose, z_all[i])[0]
        d = np.abs(f - value)
        if kind == FeatureKind.LINE:
            d[1] = abs(float(wrap_angle(f[1] - value[1])))
        err = float(d.max())
        if err < best_err:
            best, best_err = i, err
    return best


# -- the factor graph -------------------------------------------------------------------------


def _pose_key(gtsam: Any, k: int) -> int:
    return int(gtsam.symbol("x", k))


def _feature_key(gtsam: Any, fid: int) -> int:
    return int(gtsam.symbol("l", fid))


def _body_frame(theta: float) -> FloatArray:
    """∂(world x, y, θ)/∂(GTSAM Pose2 tangent): translations are perturbed in the body frame."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def line_error(
    pose: FloatArray, line: FloatArray, z: FloatArray, r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Whitened line residual L⁻¹(h(x, l) − z') and its Jacobians wrt the GTSAM tangents.

    z' is the observation in the prediction's sign convention (ρ may be negative) and R' its
    covariance, exactly as in the filter's innovation; L Lᵀ = R'.
    """
    pred, h_r, h_f = LINE_MODEL.predict(pose, line)
    v, r_aligned = LINE_MODEL.innovations(z[None], r[None], pred)
    e = -v[0, 0]  # h − z'
    chol = np.linalg.cholesky(r_aligned[0, 0])
    l_inv = np.linalg.inv(chol)
    j_pose = l_inv @ h_r[0] @ _body_frame(float(pose[2]))
    return l_inv @ e, j_pose, l_inv @ h_f[0]


def _line_factor(gtsam: Any, pose_key: int, line_key: int, z: FloatArray, r: FloatArray) -> Any:
    z = np.array(z, dtype=float)
    r = np.array(r, dtype=float)

    def error(this: Any, values: Any, jacobians: list[FloatArray] | None) -> FloatArray:
        p = values.atPose2(pose_key)
        pose = np.array([p.x(), p.y(), p.theta()])
        line = np.asarray(values.atPoint2(line_key), dtype=float)
        e, j_pose, j_line = line_error(pose, line, z, r)
        if jacobians is not None:
            jacobians[0] = j_pose
            jacobians[1] = j_line
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), [pose_key, line_key], error)


def _point_factor(gtsam: Any, pose_key: int, point_key: int, z: FloatArray, r: FloatArray) -> Any:
    # lineslam measures (range, bearing); GTSAM's factor orders the noise (bearing, range).
    perm = np.array([[0.0, 1.0], [1.0, 0.0]])
    noise = gtsam.noiseModel.Gaussian.Covariance(perm @ np.asarray(r, dtype=float) @ perm)
    return gtsam.BearingRangeFactor2D(
        pose_key, point_key, gtsam.Rot2.fromAngle(float(z[1])), float(z[0]), noise
    )


def _odometry_factor(gtsam: Any, k: int, u: FloatArray, q: FloatArray) -> Any:
    # u_meas = u_true + w (additive in x, y, θ); in u's tangent ξ_xy = −R(u_θ)ᵀ w_xy, ξ_θ = −w_θ.
    rot = _body_frame(float(u[2]))
    q_tangent = rot.T @ q @ rot
    q_tangent = 0.5 * (q_tangent + q_tangent.T) + 1e-15 * np.eye(3)
    return gtsam.BetweenFactorPose2(
        _pose_key(gtsam, k - 1),
        _pose_key(gtsam, k),
        gtsam.Pose2(float(u[0]), float(u[1]), float(u[2])),
        gtsam.noiseModel.Gaussian.Covariance(q_tangent),
    )


def _measurement_factor(gtsam: Any, k: int, m: Measurement) -> Any:
    pk, fk = _pose_key(gtsam, k), _feature_key(gtsam, m.feature_id)
    if m.kind == FeatureKind.LINE:
        return _line_factor(gtsam, pk, fk, m.z, m.r)
    return _point_factor(gtsam, pk, fk, m.z, m.r)


def build_graph(inputs: InputRecorder, poses: FloatArray) -> tuple[Any, Any]:
    """The whole factor graph and its initial values (poses: the filter's, one per step)."""
    gtsam: Any = require("gtsam", "gtsam")
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    assert inputs.initial_pose is not None
    x0 = inputs.initial_pose
    graph.add(
        gtsam.PriorFactorPose2(
            _pose_key(gtsam, 0),
            gtsam.Pose2(*map(float, x0)),
            gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA),
        )
    )
    seen: set[int] = set()
    for k, step in enumerate(inputs.steps):
        values.insert(_pose_key(gtsam, k), gtsam.Pose2(*map(float, poses[k])))
        if step.u is not None and step.q is not None:
            graph.add(_odometry_factor(gtsam, k, step.u, step.q))
        for m in step.measurements:
            graph.add(_measurement_factor(gtsam, k, m))
            seen.add(m.feature_id)
    for fid in sorted(seen):
        values.insert(_feature_key(gtsam, fid), np.asarray(inputs.feature_values[fid], float))
    return graph, values


@dataclass(frozen=True)
class SmoothingResult:
    """Smoothed trajectory and features, and the EKF-vs-smoothing comparison."""

    method: Method
    poses: FloatArray  # (K, 3)
    features: dict[int, FloatArray]
    ate_ekf_m: float
    ate_smoothing_m: float
    ekf_time_s: float  # the filter's own steps (Σ step timings: no reading, no decoding)
    ekf_wall_s: float  # the whole run as timed by the Result (includes reading the source)
    smoothing_time_s: float  # graph building + optimization
    iterations: int
    initial_error: float
    final_error: float
    factors: int
    variables: int
    unmatched_new_features: int

    @property
    def ratio(self) -> float:
        """ATE(EKF) / ATE(smoothing); the goal is ≤ 1.2."""
        if not np.isfinite(self.ate_smoothing_m) or self.ate_smoothing_m <= 0:
            return float("nan")
        return self.ate_ekf_m / self.ate_smoothing_m

    def to_json(self) -> dict[str, Any]:
        def fin(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return {
            "method": self.method,
            "ate_ekf_m": fin(self.ate_ekf_m),
            "ate_smoothing_m": fin(self.ate_smoothing_m),
            "ratio_ekf_over_smoothing": fin(self.ratio),
            "ekf_time_s": self.ekf_time_s,
            "ekf_wall_s": self.ekf_wall_s,
            "smoothing_time_s": self.smoothing_time_s,
            "iterations": self.iterations,
            "initial_error": self.initial_error,
            "final_error": self.final_error,
            "factors": self.factors,
            "variables": self.variables,
            "unmatched_new_features": self.unmatched_new_features,
        }


def _extract(gtsam: Any, estimate: Any, inputs: InputRecorder) -> tuple[FloatArray, dict]:
    poses = np.empty((len(inputs.steps), 3))
    for k in range(len(inputs.steps)):
        p = estimate.atPose2(_pose_key(gtsam, k))
        poses[k] = (p.x(), p.y(), p.theta())
    features = {}
    for fid in inputs.feature_values:
        key = _feature_key(gtsam, fid)
        if estimate.exists(key):
            features[fid] = np.asarray(estimate.atPoint2(key), dtype=float).copy()
    return poses, features


def smooth(
    result: Result,
    inputs: InputRecorder,
    method: Method = "lm",
    max_iterations: int = 100,
) -> SmoothingResult:
    """Optimize the run's factor graph and compare its ATE with the filter's.

    ``result`` and ``inputs`` must come from the same run (``run(..., on_step=inputs)``).
    """
    gtsam: Any = require("gtsam", "gtsam")
    if len(inputs.steps) != result.steps:
        raise ValueError(
            f"inputs hold {len(inputs.steps)} steps but the result {result.steps}: "
            "record with run(..., on_step=InputRecorder(config.motion))"
        )
    t0 = time.perf_counter()
    graph, initial = build_graph(inputs, result.poses)
    initial_error = float(graph.error(initial))
    if method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-8)
        params.setAbsoluteErrorTol(1e-10)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        estimate = optimizer.optimize()
        iterations = int(optimizer.iterations())
    elif method == "isam2":
        estimate, iterations = _isam2(gtsam, inputs, result.poses)
    else:
        raise ValueError(f"method must be 'lm' or 'isam2', got {method!r}")
    elapsed = time.perf_counter() - t0
    poses, features = _extract(gtsam, estimate, inputs)
    truth = truth_at_steps(result)
    return SmoothingResult(
        method=method,
        poses=poses,
        features=features,
        ate_ekf_m=ate_rmse(result.poses, truth),
        ate_smoothing_m=ate_rmse(poses, truth),
        ekf_time_s=float(np.sum(result.timings.get("step", np.zeros(0)))),
        ekf_wall_s=float(result.runtime_s),
        smoothing_time_s=elapsed,
        iterations=iterations,
        initial_error=initial_error,
        final_error=float(graph.error(estimate)),
        factors=int(graph.size()),
        variables=int(initial.size()),
        unmatched_new_features=inputs.unmatched_new,
    )


def _isam2(gtsam: Any, inputs: InputRecorder, poses: FloatArray) -> tuple[Any, int]:
    """Incremental smoothing: one iSAM2 update per filter step, new variables from the EKF."""
    params = gtsam.ISAM2Params()
    isam = gtsam.ISAM2(params)
    known: set[int] = set()
    assert inputs.initial_pose is not None
    for k, step in enumerate(inputs.steps):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(_pose_key(gtsam, k), gtsam.Pose2(*map(float, poses[k])))
        if k == 0:
            graph.add(
                gtsam.PriorFactorPose2(
                    _pose_key(gtsam, 0),
                    gtsam.Pose2(*map(float, inputs.initial_pose)),
                    gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA),
                )
            )
        if step.u is not None and step.q is not None:
            graph.add(_odometry_factor(gtsam, k, step.u, step.q))
        for m in step.measurements:
            graph.add(_measurement_factor(gtsam, k, m))
            if m.feature_id not in known:
                known.add(m.feature_id)
                value = inputs.feature_values[m.feature_id]
                values.insert(_feature_key(gtsam, m.feature_id), np.asarray(value, float))
        isam.update(graph, values)
    return isam.calculateEstimate(), len(inputs.steps)


def run_and_smooth(
    source: Any,
    config: Any,
    *,
    source_kind: str = "sim",
    method: Method = "lm",
) -> tuple[Result, SmoothingResult]:
    """Run the filter on ``source`` while recording its inputs, then smooth the same problem."""
    from lineslam.jobs.runner import run

    recorder = InputRecorder(config.motion)
    result = run(source, config, source_kind=source_kind, on_step=recorder)
    return result, smooth(result, recorder, method=method)
