"""Joint compatibility branch and bound: the joint covariance, the search, its budget, and the
map it keeps free of wrong associations where nearest neighbour makes them."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.evaluate import run_metrics
from lineslam.features.base import FeatureKind
from lineslam.features.points import POINT_MODEL
from lineslam.geometry import compose
from lineslam.jobs.runner import run
from lineslam.sim import SimulatedSource, default_world
from lineslam.slam.associate import (
    Association,
    chi2_threshold,
    compatibility,
    jcbb_search,
    joint_compatibility_branch_and_bound,
    joint_predicted_covariance,
    nearest_neighbour,
)
from lineslam.slam.state import JointState

R_POINT = np.diag([0.01**2, np.deg2rad(0.3) ** 2])


def _ambiguous_scan(seed: int) -> tuple[JointState, np.ndarray, np.ndarray]:
    """A 4 × 3 grid of landmarks 0.5 m apart (jittered), mapped precisely; then the robot
    moves with a poor odometry (σ 0.25 m, 4°) and its true motion is 0.28 m longer than
    odometry says: about half a grid spacing, so each observation lies nearer the prediction
    of a neighbour than of its own landmark. Feature j is landmark j."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(4) * 0.5, np.arange(3) * 0.5)
    pts = np.column_stack([gx.ravel() + 3.0, gy.ravel() - 0.5]) + rng.normal(0, 0.05, (12, 2))
    state = JointState(np.zeros(3), covariance=np.diag([1e-8, 1e-8, 1e-8]))
    z0 = POINT_MODEL.predict(np.zeros(3), pts)[0]
    state.augment(z0, np.tile(np.diag([1e-6, 1e-8]), (12, 1, 1)), FeatureKind.POINT)
    state.predict(np.array([0.5, 0.0, 0.0]), np.diag([0.25**2, 0.25**2, np.deg2rad(4.0) ** 2]))
    truth = compose(np.zeros(3), np.array([0.78, -0.05, np.deg2rad(1.0)]))
    noise = rng.normal(size=(12, 2)) * np.sqrt(np.diag(R_POINT))
    z = POINT_MODEL.predict(truth, pts)[0] + noise
    return state, z, np.tile(R_POINT, (12, 1, 1))


def _wrong(assoc: Association, features: np.ndarray) -> int:
    return sum(1 for i, col in assoc.pairs if int(features[col]) != i)


def test_joint_covariance_equals_dense_h_p_ht() -> None:
    """The joint H P Hᵀ, cross blocks included, equals the product with the dense stacked H;
    its diagonal blocks are the individual predicted covariances."""
    state, z, r = _ambiguous_scan(0)
    state.predict(np.array([0.1, 0.05, 0.02]), np.diag([1e-3, 2e-3, 1e-3]))
    compat = compatibility(state, FeatureKind.POINT, z, r)
    cols = np.array([0, 3, 7, 11])
    joint = joint_predicted_covariance(state, compat, cols)
    dense_h = np.zeros((8, state.dim))
    for a, c in enumerate(cols):
        j = int(compat.feature_indices[c])
        dense_h[2 * a : 2 * a + 2, :3] = compat.h_r[c]
        dense_h[2 * a : 2 * a + 2, state.offset(j) : state.offset(j) + 2] = compat.h_f[c]
    np.testing.assert_allclose(joint, dense_h @ state.P @ dense_h.T, atol=1e-12)
    for a, c in enumerate(cols):
        block = joint[2 * a : 2 * a + 2, 2 * a : 2 * a + 2]
        np.testing.assert_allclose(
            block, compat.covariances[0, c] - compat.observation_covariances[0, c], atol=1e-12
        )
    assert np.abs(joint[:2, 2:]).max() > 1e-3  # the robot correlates the predictions


@pytest.mark.parametrize("seed", range(5))
def test_jcbb_pairs_correctly_where_nearest_neighbour_does_not(seed: int) -> None:
    state, z, r = _ambiguous_scan(seed)
    compat = compatibility(state, FeatureKind.POINT, z, r)
    nn = nearest_neighbour(compat, chi2_threshold(0.95), chi2_threshold(0.9999))
    jc = joint_compatibility_branch_and_bound(compat, state, 0.95, new_confidence=0.9999)
    assert _wrong(nn, compat.feature_indices) >= 3
    assert _wrong(jc, compat.feature_indices) == 0
    assert len(jc.pairs) >= 10  # most of the 12 (each correct pairing fails its gate w.p. 5%)
    assert len(jc.pairs) > len(nn.pairs) - _wrong(nn, compat.feature_indices)


def test_incremental_joint_distance_equals_the_batch_one() -> None:
    """The D² grown pairing by pairing (Schur complements) equals νᵀ S⁻¹ ν with the full S,
    and lies inside the χ²(2k) gate."""
    state, z, r = _ambiguous_scan(1)
    compat = compatibility(state, FeatureKind.POINT, z, r)
    search = jcbb_search(compat, state, 0.95)
    cols = np.array([c for _, c in search.pairs])
    s = joint_predicted_covariance(state, compat, cols)
    for a, (i, c) in enumerate(search.pairs):
        s[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] += compat.observation_covariances[i, c]
    v = np.concatenate([compat.innovations[i, c] for i, c in search.pairs])
    assert search.d2 == pytest.approx(float(v @ np.linalg.solve(s, v)), rel=1e-9)
    assert search.d2 < chi2_threshold(0.95, 2 * len(search.pairs))
    assert not search.exhausted and search.nodes > 0


def test_node_budget_falls_back_to_nearest_neighbour() -> None:
    state, z, r = _ambiguous_scan(2)
    compat = compatibility(state, FeatureKind.POINT, z, r)
    assert jcbb_search(compat, state, 0.95, max_nodes=5).exhausted
    jc = joint_compatibility_branch_and_bound(
        compat, state, 0.95, new_confidence=0.9999, max_nodes=5
    )
    nn = nearest_neighbour(compat, chi2_threshold(0.95), chi2_threshold(0.9999))
    assert (jc.pairs, jc.new, jc.ambiguous) == (nn.pairs, nn.new, nn.ambiguous)


def test_result_semantics_new_and_ambiguous() -> None:
    """An observation far from every feature is new; every observation is accounted for once;
    no feature is paired twice; empty inputs behave like nearest neighbour."""
    state, z, r = _ambiguous_scan(3)
    far = POINT_MODEL.predict(state.pose, np.array([[-6.0, 4.0]]))[0]
    z = np.vstack([z, far])
    r = np.vstack([r, R_POINT[None]])
    compat = compatibility(state, FeatureKind.POINT, z, r)
    jc = joint_compatibility_branch_and_bound(compat, state, 0.95, new_confidence=0.9999)
    assert 12 in jc.new
    seen = [i for i, _ in jc.pairs] + jc.new + jc.ambiguous
    assert sorted(seen) == list(range(13))
    assert len({c for _, c in jc.pairs}) == len(jc.pairs)
    empty = compatibility(state, FeatureKind.POINT, np.zeros((0, 2)), np.zeros((0, 2, 2)))
    assert joint_compatibility_branch_and_bound(empty, state, 0.95).pairs == []
    bare = JointState(np.zeros(3))
    fresh = compatibility(bare, FeatureKind.POINT, z[:2], r[:2])
    assert joint_compatibility_branch_and_bound(fresh, bare, 0.95).new == [0, 1]


def _clustered_run(method: str, seed: int) -> dict[str, object]:
    """Three clusters of 15 landmarks 0.3 m apart along the simulated route (range 4 m)."""
    gx, gy = np.meshgrid(np.arange(5) * 0.3, np.arange(3) * 0.3)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    rng = np.random.default_rng(0)
    corners = np.array([[1.0, 1.2], [5.0, 4.2], [6.0, -1.2]])
    points = np.vstack([grid + corner for corner in corners])
    points += rng.normal(0.0, 0.04, points.shape)
    sim = {
        "observations": False,
        "points": True,
        "laps": 1.0,
        "seed": seed,
        "odom_sigma_xy_m": 0.02,
        "odom_sigma_theta_deg": 1.0,
        "point_range_sigma_m": 0.02,
        "point_bearing_sigma_deg": 0.5,
        "point_max_range_m": 4.0,
    }
    config = load_config(
        None,
        {
            "sim": sim,
            "motion": {"sigma_xy_m": 0.02, "sigma_theta_deg": 1.0},
            "association": {"method": method, "confidence": 0.99},
        },
    )
    source = SimulatedSource(config.sim, world=default_world().with_points(points))
    return run_metrics(run(source, config, source_kind="sim"))


@pytest.mark.parametrize("seed", [0, 1])
def test_jcbb_keeps_a_clustered_map_free_of_wrong_associations(seed: int) -> None:
    nn = _clustered_run("nn", seed)
    jc = _clustered_run("jcbb", seed)
    nn_counts = nn["associations"]
    jc_counts = jc["associations"]
    assert isinstance(nn_counts, dict) and isinstance(jc_counts, dict)
    assert nn_counts["wrong"] > 0
    assert jc_counts["wrong"] == 0
    assert jc_counts["correct"] > 2500
    assert jc_counts["duplicates"] <= 2
    assert isinstance(jc["map_rmse_m"], float) and jc["map_rmse_m"] < 0.1
