"""Association: χ² gates, Mahalanobis distances, nearest neighbour rules, extent gating."""

from __future__ import annotations

from typing import Literal

import numpy as np
import pytest
from scipy.stats import chi2

from lineslam.features.base import FeatureKind
from lineslam.slam.associate import (
    Compatibility,
    chi2_threshold,
    compatibility,
    gate_by_extent,
    mahalanobis2,
    nearest_neighbour,
    segment_gaps,
)
from lineslam.slam.state import JointState, feature_trace_bounds
from lineslam.slam.update import update_with_pairs


def test_chi2_threshold_is_the_quantile() -> None:
    for conf in (0.5, 0.9, 0.95, 0.99):
        assert chi2_threshold(conf, 2) == pytest.approx(chi2.ppf(conf, 2))
    assert chi2_threshold(0.95, 2) == pytest.approx(5.991464547)
    with pytest.raises(ValueError):
        chi2_threshold(1.0)


def test_mahalanobis_matches_solve() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        s = a @ a.T + 0.1 * np.eye(2)
        v = rng.normal(size=2)
        assert mahalanobis2(v, s) == pytest.approx(v @ np.linalg.solve(s, v))


def compat_from(d2: np.ndarray) -> Compatibility:
    m, n = d2.shape
    return Compatibility(
        np.arange(n),
        np.zeros((m, n, 2)),
        np.zeros((m, n, 2, 2)),
        np.zeros((m, n, 2, 2)),
        d2,
        np.zeros((n, 2, 3)),
        np.zeros((n, 2, 2)),
    )


def test_nearest_neighbour_gives_each_feature_once() -> None:
    gate = chi2_threshold(0.95)
    d2 = np.array(
        [
            [1.0, 50.0, 50.0],  # obs 0 → feature 0
            [0.5, 50.0, 50.0],  # obs 1 wants feature 0 too and is closer: it wins
            [50.0, 50.0, 2.0],  # obs 2 → feature 2
            [500.0, 500.0, 500.0],  # obs 3: new
            [9.0, 500.0, 500.0],  # obs 4: outside the gate, inside the new-feature gate
        ]
    )
    a = nearest_neighbour(compat_from(d2), gate, chi2_threshold(0.9999))
    assert a.pairs == [(1, 0), (2, 2)]
    assert a.new == [3]
    assert sorted(a.ambiguous) == [0, 4]


def test_every_observation_is_new_in_an_empty_map() -> None:
    a = nearest_neighbour(compat_from(np.zeros((3, 0))), chi2_threshold(0.95))
    assert a.new == [0, 1, 2] and not a.pairs


def line_state() -> JointState:
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-4, 1e-4, 1e-5]))
    state.augment(
        np.array([[2.0, np.pi / 2], [2.0, 0.0]]),  # y = 2 and x = 2
        np.array([np.diag([1e-4, 1e-5])] * 2),
        FeatureKind.LINE,
    )
    state.features[0].extent = np.array([[-1.0, 2.0], [1.0, 2.0]])
    state.features[1].extent = np.array([[2.0, -1.0], [2.0, 1.0]])
    return state


def test_compatibility_of_an_exact_observation_is_small() -> None:
    state = line_state()
    z = np.array([[2.0, np.pi / 2], [2.0, 0.0]])
    r = np.array([np.diag([1e-4, 1e-5])] * 2)
    c = compatibility(state, FeatureKind.LINE, z, r)
    assert c.d2[0, 0] < 1e-9 and c.d2[1, 1] < 1e-9
    assert c.d2[0, 1] > 1e3 and c.d2[1, 0] > 1e3


def test_segment_gaps_and_extent_gate() -> None:
    state = line_state()
    # Segments on y = 2: one overlapping the extent, one 4 m beyond its end.
    endpoints = np.array([[[0.5, 2.0], [1.5, 2.0]], [[5.0, 2.0], [6.0, 2.0]]])
    gaps = segment_gaps(state, np.array([0, 1]), endpoints)
    assert gaps[0, 0] == pytest.approx(0.0) and gaps[1, 0] == pytest.approx(4.0)
    z = np.array([[2.0, np.pi / 2], [2.0, np.pi / 2]])
    r = np.array([np.diag([1e-4, 1e-5])] * 2)
    c = gate_by_extent(compatibility(state, FeatureKind.LINE, z, r), state, endpoints, 1.0)
    a = nearest_neighbour(c, chi2_threshold(0.95), chi2_threshold(0.9999))
    assert a.pairs == [(0, 0)]
    assert a.new == [1]  # a distinct collinear wall becomes its own feature


def test_extent_gate_judging_only_features_under_a_bound_decides_the_same() -> None:
    rng = np.random.default_rng(4)
    n = 30
    world = np.column_stack([rng.uniform(0.5, 6.0, n), rng.uniform(-np.pi, np.pi, n)])
    state = JointState(np.zeros(3), np.diag([1e-3, 1e-3, 1e-4]))
    state.augment(world, np.tile(np.diag([1e-4, 1e-5]), (n, 1, 1)), FeatureKind.LINE)
    for f in state.features:
        f.extent = rng.uniform(-6.0, 6.0, (2, 2))
    z = world[:8] + rng.normal(0.0, 0.01, (8, 2))
    r = np.tile(np.diag([1e-4, 1e-5]), (8, 1, 1))
    endpoints = rng.uniform(-6.0, 6.0, (8, 2, 2))
    compat = compatibility(state, FeatureKind.LINE, z, r)
    bound = chi2_threshold(0.9999)
    full = gate_by_extent(compat, state, endpoints, 0.5)
    judged = gate_by_extent(compat, state, endpoints, 0.5, judged_below=bound)
    under = compat.d2 < bound
    assert under.any() and (~under).any()
    np.testing.assert_array_equal(judged.d2[under], full.d2[under])
    np.testing.assert_array_equal(judged.d2 < bound, full.d2 < bound)  # every gate ≤ bound agrees
    unjudged = ~under.any(axis=0)  # features with no D² under the bound: left as they were
    assert unjudged.any()
    np.testing.assert_array_equal(judged.d2[:, unjudged], compat.d2[:, unjudged])
    assert np.isinf(full.d2[under]).any()  # the gate did reject some pairs under the bound


def _random_line_state(rng: np.random.Generator, n: int) -> JointState:
    """A correlated map of n lines, a robot away from the origin, after a few updates."""
    state = JointState([1.5, -2.0, 0.4], covariance=np.diag([1e-2, 2e-2, 1e-3]), capacity=n)
    z = np.column_stack([rng.uniform(0.2, 20.0, n), rng.uniform(-np.pi, np.pi, n)])
    r = np.tile(np.diag([1e-3, 1e-4]), (n, 1, 1)) * rng.uniform(0.5, 30.0, (n, 1, 1))
    state.augment(z, r, FeatureKind.LINE)
    for _ in range(3):
        state.predict(np.array([0.3, 0.1, 0.2]), np.diag([1e-2, 1e-2, 1e-3]))
        seen = rng.choice(n, size=min(n, 4), replace=False)
        c = compatibility(state, FeatureKind.LINE, z[seen], r[seen], feature_indices=seen)
        update_with_pairs(state, [(c, [(i, i) for i in range(seen.size)])])
    return state


@pytest.mark.parametrize("linearization", ["current", "first"])
def test_judged_compatibility_has_the_bits_of_the_full_one_where_it_matters(
    linearization: str,
) -> None:
    """Columns left out by the bound have a true D² ≥ the gate for every observation; the
    others carry exactly the full computation's values (innovations, S, R, D², H)."""
    rng = np.random.default_rng(7)
    gate = chi2_threshold(0.99)
    excluded_total = 0
    for n in (1, 7, 60, 400, 700):
        state = _random_line_state(rng, n)
        seen = rng.choice(n, size=min(n, 5), replace=False)
        z = np.array([[abs(rho), phi] for rho, phi in state.feature_values(seen)])
        z = np.vstack([z + rng.normal(size=z.shape) * [0.3, 0.05], [[35.0, 1.0]]])
        r = np.tile(np.diag([2e-3, 3e-4]), (z.shape[0], 1, 1))
        lin: Literal["current", "first"] = "first" if linearization == "first" else "current"
        full = compatibility(state, FeatureKind.LINE, z, r, linearization=lin)
        judged = compatibility(state, FeatureKind.LINE, z, r, linearization=lin, judged_below=gate)
        kept = ~np.isnan(judged.h_r[:, 0, 0])
        excluded_total += int((~kept).sum())
        assert np.all(np.isinf(judged.d2[:, ~kept]))
        assert np.all(full.d2[:, ~kept] >= gate)
        for name in ("innovations", "covariances", "observation_covariances", "d2"):
            assert np.array_equal(getattr(full, name)[:, kept], getattr(judged, name)[:, kept])
        assert np.array_equal(full.h_r[kept], judged.h_r[kept])
        assert np.array_equal(full.h_f[kept], judged.h_f[kept])
        assert nearest_neighbour(full, gate).pairs == nearest_neighbour(judged, gate).pairs
    assert excluded_total > 0  # the bound did leave columns out


def test_held_columns_are_the_whole_compatibility_and_update_alike() -> None:
    """With ``held_only`` the term arrays hold the bound's columns only: spread out they are
    the whole compatibility's (NaN elsewhere), pairs read through ``slots`` carry the same
    bits, a column not held is refused, and an update from either form gives the same x, P."""
    rng = np.random.default_rng(11)
    gate = chi2_threshold(0.99)
    partial = 0
    for n in (3, 400, 700):
        state = _random_line_state(rng, n)
        seen = rng.choice(n, size=min(n, 5), replace=False)
        z = np.array([[abs(rho), phi] for rho, phi in state.feature_values(seen)])
        z = np.vstack([z + rng.normal(size=z.shape) * [0.05, 0.01], [[35.0, 1.0]]])
        r = np.tile(np.diag([2e-3, 3e-4]), (z.shape[0], 1, 1))
        whole = compatibility(state, FeatureKind.LINE, z, r, judged_below=gate)
        held = compatibility(state, FeatureKind.LINE, z, r, judged_below=gate, held_only=True)
        assert np.array_equal(held.d2, whole.d2)
        spread = held.whole()
        for name in ("innovations", "covariances", "observation_covariances", "h_r", "h_f"):
            assert np.array_equal(getattr(spread, name), getattr(whole, name), equal_nan=True)
        if held.held is None:
            assert whole.held is None and held.innovations.shape == whole.innovations.shape
            continue
        partial += 1
        k = held.held.size
        assert held.innovations.shape[1] == held.h_r.shape[0] == k < n
        assert np.array_equal(held.slots(held.held), np.arange(k))
        outside = np.setdiff1d(np.arange(n), held.held)
        assert np.all(np.isinf(held.d2[:, outside]))
        with pytest.raises(ValueError, match="not computed"):
            held.slots(outside[:1])
        pairs = nearest_neighbour(held, gate).pairs
        assert pairs and pairs == nearest_neighbour(whole, gate).pairs
        a, b = state.copy(), state.copy()
        update_with_pairs(a, [(held, pairs)])
        update_with_pairs(b, [(whole, pairs)])
        assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
    assert partial > 0  # the bound did leave columns out somewhere


def test_trace_bounds_stay_above_each_features_variance() -> None:
    rng = np.random.default_rng(3)
    state = _random_line_state(rng, 30)
    state.remove([0, 7, 8])
    idx = np.arange(state.n_features)
    traces = np.trace(state.feature_covariances(idx), axis1=1, axis2=2)
    bounds = feature_trace_bounds(state, idx)
    assert bounds.shape == traces.shape and np.all(bounds >= traces) and np.all(traces > 0)


def test_robot_feature_blocks_are_the_blocks_of_p() -> None:
    rng = np.random.default_rng(4)
    state = _random_line_state(rng, 40)
    idx = rng.integers(0, 40, size=25)
    p = state.P
    expected = np.array(
        [p[np.ix_(rows, rows)] for rows in (np.r_[0:3, 3 + 2 * j, 4 + 2 * j] for j in idx)]
    )
    assert np.array_equal(state.robot_feature_blocks(idx), expected)


def test_state_columns_are_those_of_the_whole_covariance() -> None:
    """JointState._columns gives P[:, cols] whether P's upper triangle or robot rows are
    stale (after an update, after a predict) or not."""
    rng = np.random.default_rng(4)
    state = JointState([0.2, -0.1, 0.3], covariance=np.diag([1e-2, 1e-2, 1e-3]), capacity=40)
    z = np.column_stack([rng.uniform(0.5, 10.0, 12), rng.uniform(-np.pi, np.pi, 12)])
    state.augment(z, np.tile(np.diag([1e-3, 1e-4]), (12, 1, 1)), FeatureKind.LINE)
    cols = np.array([3, 4, 9, 10, 25, 26])
    assert np.array_equal(state._columns(cols), state.P[:, cols])
    state.predict(np.array([0.1, 0.0, 0.05]), np.diag([1e-4, 1e-4, 1e-5]))
    assert state._robot_rows_stale
    stale_robot_rows = state._columns(cols)
    assert np.array_equal(stale_robot_rows, state.P[:, cols])
    compat = compatibility(
        state, FeatureKind.LINE, z[:3], np.tile(np.diag([1e-3, 1e-4]), (3, 1, 1))
    )
    update_with_pairs(state, [(compat, [(0, 0), (1, 1), (2, 2)])])
    assert state._upper_stale
    stale_upper = state._columns(cols)
    assert stale_upper.flags.c_contiguous
    assert np.array_equal(stale_upper, state.P[:, cols])
