"""Pairs → one batched update (slam/update.py) against the dense textbook EKF update."""

from __future__ import annotations

import numpy as np

from lineslam.features.base import FeatureKind
from lineslam.features.points import POINT_MODEL
from lineslam.slam.associate import compatibility
from lineslam.slam.state import JointState
from lineslam.slam.update import update_seen, update_with_pairs


def mixed_state(rng: np.random.Generator) -> JointState:
    """Robot, 5 lines (ρ well away from 0: no sign flips) and 3 points, all correlated."""
    state = JointState([0.2, -0.1, 0.3], covariance=np.diag([0.02, 0.03, 0.004]))
    lines = np.column_stack([rng.uniform(2.0, 6.0, 5), rng.uniform(-3.0, 3.0, 5)])
    state.augment(lines, np.tile(np.diag([0.01, 0.002]), (5, 1, 1)), FeatureKind.LINE)
    state.predict(np.array([0.3, 0.05, 0.1]), np.diag([0.01, 0.01, 0.002]))
    points = np.column_stack([rng.uniform(2.0, 6.0, 3), rng.uniform(-2.0, 2.0, 3)])
    state.augment(points, np.tile(np.diag([0.02, 0.001]), (3, 1, 1)), FeatureKind.POINT)
    state.predict(np.array([0.2, -0.05, -0.05]), np.diag([0.01, 0.01, 0.002]))
    return state


def dense_update(state: JointState, groups: list) -> tuple[np.ndarray, np.ndarray]:
    """x + K v and P − K S Kᵀ with the full 2m × N Jacobian H, K = P Hᵀ S⁻¹."""
    x, p = state.x.copy(), state.P.copy()
    rows_h, rows_v, blocks_r = [], [], []
    for compat, pairs in groups:
        for i, col in pairs:
            j = int(compat.feature_indices[col])
            h = np.zeros((2, state.dim))
            h[:, :3] = compat.h_r[col]
            h[:, 3 + 2 * j : 5 + 2 * j] = compat.h_f[col]
            rows_h.append(h)
            rows_v.append(compat.innovations[i, col])
            blocks_r.append(compat.observation_covariances[i, col])
    h_big = np.vstack(rows_h)
    r_big = np.zeros((2 * len(blocks_r), 2 * len(blocks_r)))
    for k, r in enumerate(blocks_r):
        r_big[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = r
    s = h_big @ p @ h_big.T + r_big
    k_gain = p @ h_big.T @ np.linalg.inv(s)
    return x + k_gain @ np.concatenate(rows_v), p - k_gain @ s @ k_gain.T


def test_stacked_pairs_of_two_kinds_equal_one_dense_update() -> None:
    rng = np.random.default_rng(4)
    state = mixed_state(rng)
    truth_lines = state.feature_values(state.indices_of_kind(FeatureKind.LINE))
    z_lines = truth_lines[[3, 0, 4]] + rng.normal(size=(3, 2)) * [0.02, 0.01]
    z_points = state.feature_values(state.indices_of_kind(FeatureKind.POINT))[[2, 1]]
    # Points are observed as range, bearing from the robot: predict them, then perturb.
    z_points = POINT_MODEL.predict(state.pose, z_points)[0] + rng.normal(size=(2, 2)) * 0.01
    c_lines = compatibility(
        state, FeatureKind.LINE, z_lines, np.tile(np.diag([4e-4, 1e-4]), (3, 1, 1))
    )
    c_points = compatibility(
        state, FeatureKind.POINT, z_points, np.tile(np.diag([1e-4, 1e-4]), (2, 1, 1))
    )
    groups = [(c_lines, [(0, 3), (1, 0), (2, 4)]), (c_points, [(0, 2), (1, 1)])]
    x_ref, p_ref = dense_update(state, groups)

    feat, report = update_with_pairs(state, groups)
    assert feat == [3, 0, 4, 5 + 2, 5 + 1]  # state indices, lines first, in pair order
    assert report is not None and report.dof == 10
    np.testing.assert_allclose(state.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(state.P, p_ref, atol=1e-12)
    np.testing.assert_array_equal(state.P, state.P.T)


def test_no_pairs_leave_the_state_alone_and_updated_features_count_as_seen() -> None:
    state = mixed_state(np.random.default_rng(5))
    x0, p0 = state.x.copy(), state.P.copy()
    c = compatibility(state, FeatureKind.LINE, np.array([[3.0, 0.2]]), np.eye(2)[None] * 1e-3)
    assert update_seen(state, [(c, [])], step=7) is None
    np.testing.assert_array_equal(state.x, x0)
    np.testing.assert_array_equal(state.P, p0)

    state.features[1].misses = 2
    before = [f.observed for f in state.features]
    report = update_seen(state, [(c, [(0, 1)])], step=7)
    assert report is not None and report.dof == 2
    seen = state.features[1]
    assert (seen.observed, seen.misses, seen.last_seen_step) == (before[1] + 1, 0, 7)
    others = [f.observed for i, f in enumerate(state.features) if i != 1]
    assert others == [o for i, o in enumerate(before) if i != 1]
