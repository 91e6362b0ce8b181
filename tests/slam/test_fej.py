"""The first-estimates Jacobian option: where H is evaluated, what stays the same, and that the
filter with it is still consistent on the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.config import Config
from lineslam.features.base import FeatureKind
from lineslam.features.lines import LINE_MODEL
from lineslam.geometry import observe_line
from lineslam.slam.associate import compatibility
from lineslam.slam.state import JointState


def moved_state() -> JointState:
    """A state whose features moved away from their first estimates (one update)."""
    state = JointState([0.2, -0.1, 0.3], covariance=np.diag([0.04, 0.04, 0.01]))
    z = np.array([[2.0, 0.4], [3.5, 2.0], [1.2, -1.8]])
    r = np.array([np.diag([0.02, 0.004])] * 3)
    state.augment(z, r, FeatureKind.LINE)
    compat = compatibility(state, FeatureKind.LINE, z + np.array([0.1, 0.05]), r)
    state.update([0, 1, 2], compat.innovations[[0, 1, 2], [0, 1, 2]], compat.h_r, compat.h_f, r)
    return state


def test_fej_jacobians_are_taken_at_the_first_estimates() -> None:
    state = moved_state()
    first = np.array([f.first_estimate for f in state.features])
    assert not np.allclose(first, state.feature_values())  # the update moved them
    z = np.array([[2.05, 0.45]])
    r = np.array([np.diag([0.02, 0.004])])
    standard = compatibility(state, FeatureKind.LINE, z, r)
    fej = compatibility(state, FeatureKind.LINE, z, r, linearization="first")
    _, h_r_first, h_f_first = LINE_MODEL.predict(state.pose, first)
    _, h_r_now, h_f_now = LINE_MODEL.predict(state.pose, state.feature_values())
    np.testing.assert_array_equal(fej.h_r, h_r_first)
    np.testing.assert_array_equal(fej.h_f, h_f_first)
    np.testing.assert_array_equal(standard.h_r, h_r_now)
    np.testing.assert_array_equal(standard.h_f, h_f_now)
    assert not np.allclose(fej.h_f, standard.h_f)
    # Innovations use the current estimate in both; only S (and so D²) changes.
    np.testing.assert_array_equal(fej.innovations, standard.innovations)
    assert not np.allclose(fej.covariances, standard.covariances)


def test_fej_uses_the_first_estimate_in_the_current_representation() -> None:
    """A line through the origin region flips (ρ, φ) → (−ρ, φ + π) between the first and the
    current estimate: the Jacobian must be taken in the current representation."""
    state = JointState([1.0, 1.0, 0.0], covariance=np.diag([1e-4, 1e-4, 1e-5]))
    line = np.array([0.02, 0.7])  # passes 2 cm from the world origin
    z = observe_line(state.pose, line)[0]
    state.augment(z[None], np.diag([1e-4, 1e-5])[None], FeatureKind.LINE)
    # Pretend it was first seen on the other side of the origin: same line, other chart.
    state.features[0].first_estimate = np.array([0.01, 0.7 - np.pi])
    z_obs = observe_line(state.pose, line)[0][None]
    r = np.diag([1e-4, 1e-5])[None]
    fej = compatibility(state, FeatureKind.LINE, z_obs, r, linearization="first")
    standard = compatibility(state, FeatureKind.LINE, z_obs, r)
    # In the current chart the first estimate is (−0.01, 0.7): Jacobians close to the current.
    np.testing.assert_allclose(fej.h_r, standard.h_r, atol=1e-12)
    np.testing.assert_allclose(fej.h_f, standard.h_f, atol=0.02)
    assert fej.d2[0, 0] == pytest.approx(standard.d2[0, 0], rel=0.05)


def test_fej_is_a_config_option_that_changes_the_run() -> None:
    from lineslam.jobs.runner import run
    from lineslam.sim import SimConfig, SimulatedSource

    sim = SimConfig(seed=3, laps=0.3)
    standard = run(SimulatedSource(sim), Config(sim=sim))
    fej_config = Config.model_validate({"sim": sim.model_dump(), "ekf": {"jacobians": "fej"}})
    assert fej_config.ekf.jacobians == "fej"
    fej = run(SimulatedSource(sim), fej_config)
    assert standard.steps == fej.steps
    assert not np.array_equal(standard.poses, fej.poses)
    assert np.max(np.abs(standard.poses[:, :2] - fej.poses[:, :2])) < 0.01  # same solution


def test_fej_monte_carlo_anees_is_inside_the_band() -> None:
    from lineslam.jobs.montecarlo import evaluate_runs

    cfg = Config.model_validate({"sim": {"laps": 1.0}, "ekf": {"jacobians": "fej"}})
    s = evaluate_runs(cfg, range(20), label="fej")
    lo, hi = s.nees_band
    assert lo <= s.anees <= hi
