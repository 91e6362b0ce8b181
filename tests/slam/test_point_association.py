"""Points without ids (slam/point_association.py and MapKeeper.new_points): joint compatibility
on clustered landmarks, the new-landmark gate, tentative points, the window of held scans."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.features.base import FeatureKind
from lineslam.features.points import POINT_MODEL
from lineslam.geometry import compose, inverse
from lineslam.records import MotionRecord, PointObservations
from lineslam.slam.associate import Association, compatibility, jcbb_search
from lineslam.slam.point_association import (
    PointGates,
    SightingWindow,
    associate_points,
    carry_sightings,
)
from lineslam.slam.state import JointState
from lineslam.slam.step import Slam
from tests.jacobians import numerical_jacobian

R_POINT = np.diag([0.05**2, np.deg2rad(0.5) ** 2])


def _gates(method: str, **points: Any) -> PointGates:
    config = load_config(None, {"association": {"method": method}, "points": points})
    return PointGates.from_config(config)


def _mapped(points: np.ndarray, pose_cov: np.ndarray) -> JointState:
    """Landmarks mapped precisely from the origin, then a robot uncertainty ``pose_cov``."""
    state = JointState(np.zeros(3), covariance=np.diag([1e-10, 1e-10, 1e-10]))
    z0 = POINT_MODEL.predict(np.zeros(3), points)[0]
    state.augment(z0, np.tile(np.diag([1e-6, 1e-8]), (len(points), 1, 1)), FeatureKind.POINT)
    state.predict(np.zeros(3), pose_cov)
    return state


def _row_of_tubes(seed: int) -> tuple[JointState, np.ndarray, np.ndarray]:
    """Five landmarks in a row 0.3 m apart, 4 m ahead (MRCLAM-like), and a robot whose
    heading is 4.3° off its estimate (within its 5° σ): every sighting lands next to the
    prediction of its neighbour, one place along the row."""
    rng = np.random.default_rng(seed)
    pts = np.column_stack([np.full(5, 4.0), np.arange(5) * 0.3 - 0.6])
    state = _mapped(pts, np.diag([0.02**2, 0.02**2, np.deg2rad(5.0) ** 2]))
    truth = np.array([0.0, 0.0, -np.arctan2(0.3, 4.0)])
    see = [1, 2, 3, 4]  # the first tube is out of view
    z = POINT_MODEL.predict(truth, pts[see])[0]
    z += rng.normal(size=z.shape) * np.sqrt(np.diag(R_POINT)) * 0.3
    return state, z, np.array(see)


def _wrong(assoc: Association, truth: np.ndarray, features: np.ndarray) -> int:
    return sum(1 for i, col in assoc.pairs if int(features[col]) != int(truth[i]))


def test_clustered_row_nn_pairs_wrongly_and_joint_compatibility_does_not() -> None:
    for seed in range(5):
        state, z, truth = _row_of_tubes(seed)
        compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (len(z), 1, 1)))
        nn = associate_points(compat, state, _gates("nn"))
        jc = associate_points(compat, state, _gates("jcbb"))
        assert _wrong(nn, truth, compat.feature_indices) >= 3
        assert _wrong(jc, truth, compat.feature_indices) == 0
        assert len(jc.pairs) == 4


def test_jcbb_ties_go_to_the_smaller_joint_distance() -> None:
    """Two sightings, one landmark: the line path's search keeps the first one listed; with
    ``points.break_ties`` the closer one (the other is ambiguous, or new when the landmark
    paired in the same scan is excluded from its new-landmark gate)."""
    state = _mapped(np.array([[4.0, 0.0]]), np.diag([1e-4, 1e-4, 1e-6]))
    truth_z = POINT_MODEL.predict(np.zeros(3), np.array([[4.0, 0.0]]))[0][0]
    z = np.array([truth_z + np.array([0.08, 0.0]), truth_z + np.array([0.01, 0.0])])
    r = np.tile(R_POINT, (2, 1, 1))
    compat = compatibility(state, FeatureKind.POINT, z, r)
    assert jcbb_search(compat, state, 0.95).pairs == [(0, 0)]
    search = jcbb_search(compat, state, 0.95, keep_ties=True)
    assert search.pairs == [(1, 0)]
    assert sorted(map(tuple, search.ties)) == [((0, 0),), ((1, 0),)]
    assert associate_points(compat, state, _gates("jcbb")).pairs == [(0, 0)]
    assoc = associate_points(compat, state, _gates("jcbb", break_ties=True))
    assert assoc.pairs == [(1, 0)] and assoc.ambiguous == [0]
    excluding = _gates("jcbb", break_ties=True, same_scan_exclusion=True)
    assert associate_points(compat, state, excluding).new == [0]


def test_unique_pairings_margin_decides_a_sighting_its_neighbour_fits_much_worse() -> None:
    """Two tubes 0.2 m apart at 4 m, a heading σ that puts both inside the pairing gate of a
    sighting of the first: with ``unique_pairings`` the sighting is ambiguous (a hypothesis
    pairs it with the neighbour); with a margin below the neighbour's extra joint D² the best
    hypothesis's pairing is kept, and with a margin above it the sighting stays ambiguous."""
    pts = np.array([[4.0, 0.0], [4.0, 0.2]])
    state = _mapped(pts, np.diag([1e-6, 1e-6, np.deg2rad(1.4) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), pts[:1])[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (1, 1, 1)))
    search = jcbb_search(compat, state, 0.95, keep_ties=True)
    assert sorted(map(tuple, search.ties)) == [((0, 0),), ((0, 1),)]
    gap = max(search.tie_d2) - min(search.tie_d2)
    assert search.d2 == min(search.tie_d2) and 1.0 < gap < _gates("jcbb").pair
    strict = associate_points(compat, state, _gates("jcbb", unique_pairings=True))
    assert strict.pairs == [] and strict.ambiguous == [0]
    for margin, pairs in ((gap - 0.5, [(0, 0)]), (gap + 0.5, [])):
        gates = _gates("jcbb", unique_pairings=True, unique_pairings_margin=margin)
        assert associate_points(compat, state, gates).pairs == pairs, margin


def test_new_landmark_gate_leaves_in_between_sightings_ambiguous() -> None:
    """Outside the pairing gate but inside the wider new-landmark gate: neither paired nor
    new. Far outside: new. The same sighting becomes new with a narrower new-landmark gate."""
    state = _mapped(np.array([[4.0, 0.0]]), np.diag([1e-6, 1e-6, 1e-8]))
    base = POINT_MODEL.predict(np.zeros(3), np.array([[4.0, 0.0]]))[0][0]
    s_r = np.sqrt(R_POINT[0, 0])
    z = np.array([base + np.array([4.0 * s_r, 0.0]), base + np.array([20.0 * s_r, 0.0])])
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (2, 1, 1)))
    gates = _gates("jcbb", confidence=0.95, new_landmark_confidence=0.99999)
    assert gates.pair < float(compat.d2[0, 0]) < gates.new
    assoc = associate_points(compat, state, gates)
    assert assoc.pairs == [] and assoc.ambiguous == [0] and assoc.new == [1]
    narrow = _gates("jcbb", confidence=0.95, new_landmark_confidence=0.999)
    assert float(compat.d2[0, 0]) > narrow.new
    assert associate_points(compat, state, narrow).new == [0, 1]


def test_second_tube_seen_with_the_first_is_new_not_ambiguous() -> None:
    """Two tubes 0.2 m apart, only one mapped: the sighting of the other lies inside the
    mapped one's wide gate, but that landmark is paired by the other sighting of the same scan,
    so it is new (one scan sees a landmark once)."""
    pts = np.array([[4.0, 0.0], [4.0, 0.2]])
    state = _mapped(pts[:1], np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), pts)[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (2, 1, 1)))
    gates = _gates("jcbb", new_landmark_confidence=0.99999, same_scan_exclusion=True)
    assert (compat.d2[:, 0] < gates.new).all()
    assoc = associate_points(compat, state, gates)
    assert assoc.pairs == [(0, 0)] and assoc.new == [1] and assoc.ambiguous == []
    plain = associate_points(compat, state, _gates("jcbb", new_landmark_confidence=0.99999))
    assert plain.pairs == [(0, 0)] and plain.ambiguous == [1]


def _slam(**points: Any) -> Slam:
    config = load_config(
        None,
        {"association": {"method": "jcbb", "known": False}, "points": points},
    )
    return Slam(config)


def _sight(slam: Slam, stamp: float, pose: np.ndarray, landmarks: np.ndarray) -> None:
    z = POINT_MODEL.predict(pose, landmarks)[0]
    slam.process(MotionRecord(stamp, np.zeros(3), np.diag([1e-6, 1e-6, 1e-8])))
    slam.process(PointObservations(stamp, z, np.tile(R_POINT, (len(z), 1, 1))))


def test_tentative_points_enter_the_map_at_the_kth_sighting_and_time_out() -> None:
    slam = _slam(min_observations=3, tentative_timeout_steps=2)
    pose = np.zeros(3)
    lm = np.array([[4.0, 1.0]])
    _sight(slam, 1.0, pose, lm)
    assert slam.state is not None
    assert len(slam.snapshot()) == 0 and slam.state.n_features == 1
    _sight(slam, 2.0, pose, lm)
    assert len(slam.snapshot()) == 0 and slam.state.n_features == 1
    _sight(slam, 3.0, pose, lm)
    snap = slam.snapshot()
    assert len(snap) == 1 and np.allclose(snap.values[0], lm[0], atol=0.05)
    # A one-off sighting elsewhere stays tentative and leaves the state after the timeout.
    _sight(slam, 4.0, pose, np.array([[-3.0, 2.0]]))
    assert slam.state.n_features == 2
    _sight(slam, 5.0, pose, lm)
    _sight(slam, 6.0, pose, lm)
    assert slam.state.n_features == 1 and len(slam.snapshot()) == 1


def test_carried_sightings_match_a_sighting_from_the_new_frame() -> None:
    lm = np.array([[3.0, 1.5], [5.0, -2.0]])
    pose_a = np.array([0.3, -0.2, 0.4])
    delta = np.array([0.5, 0.2, -0.3])
    pose_b = compose(pose_a, delta)
    z_a = POINT_MODEL.predict(pose_a, lm)[0]
    z_b, _ = carry_sightings(z_a, np.tile(R_POINT, (2, 1, 1)), delta, np.zeros((3, 3)))
    assert np.allclose(z_b, POINT_MODEL.predict(pose_b, lm)[0], atol=1e-12)
    # Its covariance is J R Jᵀ + J_δ Q J_δᵀ: compare J_δ with central differences.
    q = np.diag([0.01, 0.02, 0.003])
    _, r_q = carry_sightings(z_a[:1], np.zeros((1, 2, 2)), delta, q)

    def carried(d: np.ndarray) -> np.ndarray:
        return carry_sightings(z_a[:1], np.zeros((1, 2, 2)), d, np.zeros((3, 3)))[0][0]

    j = numerical_jacobian(carried, delta, angle_outputs=(1,))
    assert np.allclose(r_q[0], j @ q @ j.T, atol=1e-9)
    assert np.allclose(inverse(inverse(delta)[0])[0], delta)


def test_window_holds_sparse_scans_and_releases_them_together() -> None:
    window = SightingWindow(scans=3, min_sightings=3)
    one = PointObservations(1.0, np.array([[4.0, 0.1]]), np.tile(R_POINT, (1, 1, 1)))
    assert window.offer(one) is None
    window.move(np.array([0.1, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-6]))
    two = PointObservations(2.0, np.array([[3.0, 0.2], [5.0, -0.3]]), np.tile(R_POINT, (2, 1, 1)))
    released = window.offer(two)
    assert released is not None and len(window) == 0
    assert released.groups.tolist() == [0, 1, 1]
    assert released.observations.stamp == 2.0
    # The held sighting was carried 0.1 m along: its range shrinks by about that much, and
    # the carried covariance includes the motion's.
    assert np.isclose(released.observations.measurements[0, 0], 3.9, atol=0.01)
    assert released.observations.covariances[0, 0, 0] > R_POINT[0, 0]


def test_sightings_of_different_held_scans_may_pair_with_one_landmark() -> None:
    """A released window holds the same landmark twice (two scans): with groups both pair with
    it; without, one sighting per landmark leaves the second unpaired."""
    state = _mapped(np.array([[4.0, 0.0], [4.0, 2.0]]), np.diag([1e-4, 1e-4, 1e-6]))
    z = POINT_MODEL.predict(np.zeros(3), np.array([[4.0, 0.0], [4.0, 0.0], [4.0, 2.0]]))[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (3, 1, 1)))
    for method in ("jcbb", "nn"):
        grouped = associate_points(compat, state, _gates(method), np.array([0, 1, 1]))
        assert grouped.pairs == [(0, 0), (1, 0), (2, 1)]
        single = associate_points(compat, state, _gates(method))
        assert len(single.pairs) == 2 and single.ambiguous == [1]


# -- refined tentative points and lone pairings -------------------------------------------------


def _correlated_state(seed: int) -> JointState:
    """Robot and three points seen from two poses: a P with robot–feature correlations."""
    rng = np.random.default_rng(seed)
    state = JointState(np.array([0.2, -0.1, 0.3]), covariance=np.diag([0.01, 0.02, 0.003]))
    pts = rng.uniform(-4.0, 4.0, size=(3, 2)) + np.array([5.0, 0.0])
    state.augment(POINT_MODEL.predict(state.pose, pts)[0], np.tile(R_POINT, (3, 1, 1)), 1)
    state.predict(np.array([0.5, 0.1, 0.05]), np.diag([0.004, 0.004, 0.002]))
    return state


def test_consider_update_refines_the_feature_alone_as_a_schmidt_kalman_filter() -> None:
    from lineslam.slam.state import consider_update

    state = _correlated_state(3)
    f = 1
    _, h_r, h_f = POINT_MODEL.predict(state.pose, state.feature_values([f]))
    v = np.array([0.07, -0.01])
    x0, p0 = state.x.copy(), state.P.copy()
    # Dense reference: the optimal gain with every row but the feature's set to zero.
    n = state.dim
    h = np.zeros((2, n))
    h[:, :3] = h_r[0]
    c = slice(3 + 2 * f, 5 + 2 * f)
    h[:, c] = h_f[0]
    s = h @ p0 @ h.T + R_POINT
    k = np.zeros((n, 2))
    k[c] = (p0 @ h.T @ np.linalg.inv(s))[c]
    a = np.eye(n) - k @ h
    p_ref = a @ p0 @ a.T + k @ R_POINT @ k.T
    d2 = consider_update(state, f, v, h_r[0], h_f[0], R_POINT)
    np.testing.assert_allclose(state.x, x0 + k @ v, atol=1e-12)
    np.testing.assert_allclose(state.P, p_ref, atol=1e-12)
    assert d2 == pytest.approx(float(v @ np.linalg.solve(s, v)))
    others = np.r_[0:3, 3 : 3 + 2 * f, 5 + 2 * f : n]
    np.testing.assert_array_equal(state.x[others], x0[others])  # robot and map stay put
    np.testing.assert_allclose(state.P[np.ix_(others, others)], p0[np.ix_(others, others)])
    assert np.linalg.eigvalsh(state.P).min() > 0.0
    assert np.trace(state.P[c, c]) < np.trace(p0[c, c])


def _two_tentatives(refine: bool) -> tuple[PointGates, JointState, np.ndarray]:
    """Two tentative points 0.18 m apart across the line of sight, 3 m ahead, and a robot whose
    heading is uncertain: a sighting between them fits both pairing gates."""
    gates = _gates("jcbb", refine_tentatives=refine, min_observations=3)
    pts = np.array([[3.0, -0.09], [3.0, 0.09]])
    state = _mapped(pts, np.diag([1e-4, 1e-4, np.deg2rad(2.0) ** 2]))
    for info in state.features:
        info.confirmed = False
    return gates, state, pts


def test_a_sighting_that_fits_two_tentative_points_is_held_not_counted() -> None:
    from lineslam.slam.point_association import decide_tentative_sightings

    z_between = POINT_MODEL.predict(np.zeros(3), np.array([[3.0, -0.02]]))[0]
    z_far = POINT_MODEL.predict(np.zeros(3), np.array([[1.0, 2.5]]))[0]
    decided = {}
    for refine in (False, True):
        gates, state, _ = _two_tentatives(refine)
        z = np.vstack([z_between, z_far])
        compat = compatibility(
            state, FeatureKind.POINT, z, np.tile(R_POINT, (2, 1, 1)), np.arange(2)
        )
        assert (compat.d2[0] < gates.pair).all()  # both tentative points fit the first
        decided[refine] = decide_tentative_sightings(compat, gates)
    assert decided[False].pairs == [(0, 0)]  # nearest neighbour counts it for the nearer
    assert decided[True].pairs == [] and decided[True].ambiguous == [0]
    assert decided[False].new == decided[True].new == [1]


def test_an_unambiguous_sighting_refines_its_tentative_point() -> None:
    from lineslam.slam.point_association import decide_tentative_sightings, refine_tentative

    gates = _gates("jcbb", refine_tentatives=True, min_observations=3)
    pts = np.array([[3.0, -0.09], [3.0, 0.09]])
    state = _mapped(pts, np.diag([1e-6, 1e-6, 1e-8]))
    for info in state.features:
        info.confirmed = False
    z = POINT_MODEL.predict(np.zeros(3), pts[:1] + np.array([0.0, -0.01]))[0]
    compat = compatibility(state, FeatureKind.POINT, z, R_POINT[None], np.arange(2))
    assoc = decide_tentative_sightings(compat, gates)
    if assoc.pairs != [(0, 0)]:
        pytest.fail(f"expected the sighting to count for tentative 0, got {assoc}")
    pose0, before = state.pose.copy(), state.feature_covariances([0])[0].copy()
    refine_tentative(state, compat, 0, 0)
    np.testing.assert_array_equal(state.pose, pose0)
    assert np.trace(state.feature_covariances([0])[0]) < np.trace(before)


def test_refined_tentative_points_confirm_at_the_kth_sighting() -> None:
    slam = _slam(min_observations=3, refine_tentatives=True)
    lm = np.array([[4.0, 1.0], [-2.0, 3.0]])
    for k in range(3):
        _sight(slam, 1.0 + k, np.zeros(3), lm)
        assert len(slam.snapshot()) == (2 if k == 2 else 0)
    np.testing.assert_allclose(
        np.sort(slam.snapshot().values, axis=0), np.sort(lm, axis=0), atol=0.02
    )


def test_a_lone_pairing_under_a_wide_heading_gate_is_not_made() -> None:
    pts = np.array([[3.0, 0.0], [3.0, 2.0]])
    state = _mapped(pts, np.diag([1e-4, 1e-4, np.deg2rad(8.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), pts)[0]
    r = np.tile(R_POINT, (2, 1, 1))
    lone = compatibility(state, FeatureKind.POINT, z[:1], r[:1], np.arange(2))
    both = compatibility(state, FeatureKind.POINT, z, r, np.arange(2))
    plain, strict = _gates("jcbb"), _gates("jcbb", lone_pairing_max_bearing_sigma_deg=4.0)
    assert associate_points(lone, state, plain).pairs == [(0, 0)]
    held = associate_points(lone, state, strict)
    assert held.pairs == [] and held.ambiguous == [0]
    assert associate_points(both, state, strict).pairs == [(0, 0), (1, 1)]


def _neighbours_and_far_landmark(pose_cov: np.ndarray) -> tuple[JointState, np.ndarray]:
    """Two tubes 0.25 m apart across the line of sight, 3.7 m ahead, and a far landmark."""
    pts = np.array([[3.7, 0.0], [3.7, 0.25], [2.0, -3.0]])
    return _mapped(pts, pose_cov), pts


def test_a_lone_sighting_that_a_mapped_neighbour_also_explains_is_not_paired() -> None:
    state, pts = _neighbours_and_far_landmark(np.diag([1e-4, 1e-4, np.deg2rad(2.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), pts)[0]
    r = np.tile(R_POINT, (3, 1, 1))
    lone = compatibility(state, FeatureKind.POINT, z[:1], r[:1], np.arange(3))
    # Under a 2° heading σ the neighbour is inside the sighting's 99% gate too.
    assert float(lone.d2[0, 1]) < 9.21
    plain = _gates("jcbb")
    strict = _gates("jcbb", lone_pairing_rival_confidence=0.99)
    assert associate_points(lone, state, plain).pairs == [(0, 0)]
    held = associate_points(lone, state, strict)
    assert held.pairs == [] and held.ambiguous == [0]
    # Seen with the far landmark, the two sightings check each other: both pair.
    pair = compatibility(state, FeatureKind.POINT, z[[0, 2]], r[:2], np.arange(3))
    assert associate_points(pair, state, strict).pairs == [(0, 0), (1, 2)]


def test_a_lone_sighting_with_no_mapped_neighbour_near_is_paired() -> None:
    state, pts = _neighbours_and_far_landmark(np.diag([1e-4, 1e-4, np.deg2rad(0.2) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), pts)[0]
    r = np.tile(R_POINT, (3, 1, 1))
    lone = compatibility(state, FeatureKind.POINT, z[2:], r[2:], np.arange(3))
    strict = _gates("jcbb", lone_pairing_rival_confidence=0.99)
    assert associate_points(lone, state, strict).pairs == [(0, 2)]
    # With a precise heading the tubes 0.25 m apart are told apart, even alone.
    near = compatibility(state, FeatureKind.POINT, z[:1], r[:1], np.arange(3))
    assert float(near.d2[0, 1]) > 9.21
    assert associate_points(near, state, strict).pairs == [(0, 0)]


def test_pairings_are_judged_against_the_creating_label_and_by_majority() -> None:
    from lineslam.slam.telemetry import AssociationCounts

    pts = np.array([[3.0, 0.0], [3.0, 2.0]])
    state = JointState(np.zeros(3), covariance=np.diag([1e-10, 1e-10, 1e-10]))
    z0 = POINT_MODEL.predict(np.zeros(3), pts)[0]
    r = np.tile(R_POINT, (2, 1, 1))
    state.augment(z0, r, FeatureKind.POINT, truth_ids=[7, 9])  # created from 7 and from 9
    counts = AssociationCounts()
    compat = compatibility(state, FeatureKind.POINT, z0, r, np.arange(2))
    # Feature 0 (made from landmark 7) is then paired with landmark 8 three times, 7 once;
    # feature 1 with 9 twice.
    for labels in ([8, 9], [8, 9], [8, -1], [7, -1]):
        counts.score(
            state, Association(pairs=[(0, 0), (1, 1)]), compat, np.array(labels), set(), True
        )
    assert (counts.correct, counts.wrong) == (3, 3)
    assert counts.wrong_by_majority == 1


# -- contested points and re-localization --------------------------------------------------------


def _between_two_tubes(second_mapped: bool) -> tuple[JointState, Any]:
    """One point mapped between two tubes 0.2 m apart, 3 m ahead (optionally a second point
    beside one tube), and one scan that sees both tubes."""
    tubes = np.array([[3.0, 0.1], [3.0, -0.1]])
    mapped = np.array([[3.0, 0.0]] + ([[3.0, 0.25]] if second_mapped else []))
    state = _mapped(mapped, np.diag([1e-4, 1e-4, np.deg2rad(1.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), tubes)[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (2, 1, 1)))
    return state, (z, compat)


def test_a_point_between_two_tubes_seen_together_is_split_into_both() -> None:
    from lineslam.slam.point_association import remove_features, split_contested

    gates = _gates("jcbb", unique_pairings=True, break_ties=True, split_contested=True)
    state, (z, compat) = _between_two_tubes(second_mapped=False)
    assert (compat.d2[:, 0] < gates.pair).all()  # both sightings fit the point
    assoc = associate_points(compat, state, gates)
    assert assoc.pairs == [] and assoc.ambiguous == [0, 1]
    obs = PointObservations(0.0, z, np.tile(R_POINT, (2, 1, 1)))
    new, contested = split_contested(state, obs, (assoc, compat), None, 1, gates)
    assert len(new) == 2 and contested == [state.features[0].id]
    remove_features(state, contested)
    assert [f.id for f in state.features] == new
    np.testing.assert_allclose(state.feature_values([0, 1]), [[3.0, 0.1], [3.0, -0.1]], atol=1e-6)
    # Off: nothing is split.
    off = _gates("jcbb", unique_pairings=True, break_ties=True)
    assert split_contested(state, obs, (assoc, compat), None, 1, off) == ([], [])


def test_a_sighting_that_also_fits_another_point_does_not_split() -> None:
    from lineslam.slam.point_association import contested_points

    gates = _gates("jcbb", unique_pairings=True, break_ties=True, split_contested=True)
    state, (_, compat) = _between_two_tubes(second_mapped=True)
    assert compat.d2[0, 1] < gates.pair  # the first tube is inside the second point's gate too
    assoc = associate_points(compat, state, gates)
    assert contested_points(compat, assoc, None, gates) == []


def _two_alike_clusters(extra: bool) -> tuple[JointState, Any, np.ndarray]:
    """Two mapped clusters of two tubes at the same range, one 40° round from the other, a
    robot heading σ of 30° (after a gap), and sightings of the first cluster (plus, with
    ``extra``, of two landmarks that no turn of 40° maps onto another)."""

    def at(r: float, deg: float) -> list[float]:
        return [r * np.cos(np.radians(deg)), r * np.sin(np.radians(deg))]

    cluster_a = [at(3.0, -3.0), at(3.0, 3.0)]
    cluster_b = [at(3.0, 37.0), at(3.0, 43.0)]
    others = [at(5.0, -60.0), at(2.0, 100.0)]
    pts = np.array(cluster_a + cluster_b + others)
    state = _mapped(pts, np.diag([1e-4, 1e-4, np.deg2rad(30.0) ** 2]))
    seen = [0, 1, 4, 5] if extra else [0, 1]
    z = POINT_MODEL.predict(np.zeros(3), pts[seen])[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (len(z), 1, 1)))
    return state, compat, np.array(seen)


def test_an_ambiguous_window_hypothesis_is_held_and_a_unique_one_applied() -> None:
    gates = _gates(
        "jcbb", relocalize_heading_sigma_deg=10.0, relocalize_min_landmarks=3, break_ties=True
    )
    state, compat, seen = _two_alike_clusters(extra=False)
    assert gates.relocalizing(state)
    # Scan by scan the cluster pairs (either copy fits); the re-localization rule holds it.
    assert len(associate_points(compat, state, _gates("jcbb")).pairs) == 2
    held = associate_points(compat, state, gates)
    assert held.pairs == [] and held.new == []
    state, compat, seen = _two_alike_clusters(extra=True)
    applied = associate_points(compat, state, gates)
    assert [int(compat.feature_indices[c]) for _, c in applied.pairs] == seen.tolist()


def test_few_landmarks_under_a_large_heading_sigma_are_applied_only_for_a_small_turn() -> None:
    from lineslam.slam.point_association import implied_pose_correction
    from lineslam.slam.update import update_with_pairs

    pts = np.array([[3.0, 0.0], [4.0, 2.0]])
    state = _mapped(pts, np.diag([1e-4, 1e-4, np.deg2rad(20.0) ** 2]))
    for turn_deg, applied in ((3.0, True), (15.0, False)):
        z = POINT_MODEL.predict(np.array([0.0, 0.0, np.radians(turn_deg)]), pts)[0]
        compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (2, 1, 1)))
        pairs = [(0, 0), (1, 1)]
        correction = implied_pose_correction(compat, state, pairs)
        updated = state.copy()
        update_with_pairs(updated, [(compat, pairs)])
        np.testing.assert_allclose(correction, updated.pose - state.pose, atol=1e-9)
        assert correction[2] == pytest.approx(np.radians(turn_deg), abs=np.radians(0.5))
        gates = _gates(
            "jcbb",
            relocalize_heading_sigma_deg=10.0,
            relocalize_min_landmarks=3,
            relocalize_max_turn_deg=10.0,
        )
        assert (associate_points(compat, state, gates).pairs == pairs) is applied


def test_the_turn_bound_grows_with_the_heading_sigma_when_asked() -> None:
    """A lost robot (heading σ 50°) needs a correction larger than a fixed 10° bound: with
    ``relocalize_max_turn_sigma_fraction`` 0.4 the bound is 20° there, a 15° turn applies and
    a 30° one is still held; without it, both are held."""
    pts = np.array([[3.0, 0.0], [4.0, 2.0]])
    state = _mapped(pts, np.diag([1e-4, 1e-4, np.deg2rad(50.0) ** 2]))
    fixed = {"relocalize_heading_sigma_deg": 10.0, "relocalize_min_landmarks": 3}
    fixed["relocalize_max_turn_deg"] = 10.0
    for turn_deg, scaled_applies in ((15.0, True), (30.0, False)):
        z = POINT_MODEL.predict(np.array([0.0, 0.0, np.radians(turn_deg)]), pts)[0]
        compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (2, 1, 1)))
        assert associate_points(compat, state, _gates("jcbb", **fixed)).pairs == []
        scaled = _gates("jcbb", relocalize_max_turn_sigma_fraction=0.4, **fixed)
        assert (associate_points(compat, state, scaled).pairs == [(0, 0), (1, 1)]) is (
            scaled_applies
        )


def test_a_window_never_pairs_two_sightings_of_one_scan_with_one_landmark() -> None:
    """Under a re-localization window, two sightings of one scan that both fit one landmark
    pair at most one of them; the same two sightings from two scans both pair."""
    state = _mapped(np.array([[4.0, 0.0], [4.0, 2.0]]), np.diag([1e-4, 1e-4, 1e-6]))
    z = POINT_MODEL.predict(np.zeros(3), np.array([[4.0, 0.0], [4.0, 0.02], [4.0, 2.0]]))[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (3, 1, 1)))
    for groups, first_two in (([0, 0, 0], 1), ([0, 1, 1], 2)):
        search = jcbb_search(compat, state, 0.95, groups=np.array(groups), keep_ties=True)
        for hypothesis in [search.pairs, *search.ties]:
            assert sum(1 for i, c in hypothesis if i < 2 and c == 0) <= first_two
        assert sum(1 for i, c in search.pairs if i < 2 and c == 0) == first_two


def test_the_relocalization_window_holds_a_fixed_number_of_scans() -> None:
    window = SightingWindow(1, 3)
    z = np.array([[3.0, 0.0], [3.0, 0.1], [3.0, -0.1]])
    scan = PointObservations(0.0, z, np.tile(R_POINT, (3, 1, 1)))
    assert window.offer(scan) is not None  # three sightings: released at once
    assert window.offer(scan, 3) is None and window.offer(scan, 3) is None
    released = window.offer(scan, 3)
    assert released is not None and released.groups.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2]


def _static_sightings(stamps: list[float], **points: Any) -> float:
    """Variance along the range of a landmark 4 m ahead, seen with the same sighting at each
    stamp by a robot that stands still (known ids)."""
    config = load_config(None, {"association": {"known": True}, "points": points})
    slam = Slam(config)
    z = np.array([[4.0, 0.0]])
    for stamp in stamps:
        slam.process(MotionRecord(stamp, np.zeros(3), np.diag([1e-12, 1e-12, 1e-14])))
        slam.process(PointObservations(stamp, z, R_POINT[None], ids=np.array([7])))
    assert slam.state is not None and slam.state.n_features == 1
    return float(slam.state.feature_covariances([0])[0, 0, 0])


def test_repeated_sightings_count_by_their_effective_sample_size() -> None:
    """With a correlation ρ(Δt) = ρ0 exp(−Δt/τ) between a point's sightings, N sightings Δt
    apart carry 1 + (N − 1)(1 − ρ)/(1 + ρ) sightings' information (AR(1)); independent ones N."""
    stamps = [1.0 + 0.1 * k for k in range(20)]
    var_r = R_POINT[0, 0]
    independent = _static_sightings(stamps)
    assert independent == pytest.approx(var_r / 20, rel=0.02)
    rho = 0.9 * np.exp(-0.1 / 5.0)
    correlated = _static_sightings(stamps, repeat_range_correlation=0.9, repeat_range_time_s=5.0)
    assert correlated == pytest.approx(var_r / (1 + 19 * (1 - rho) / (1 + rho)), rel=0.02)
    # Long after (Δt ≫ τ) a sighting is nearly independent again: two of them ≈ two sightings.
    apart = _static_sightings([1.0, 101.0], repeat_range_correlation=0.9, repeat_range_time_s=5.0)
    assert apart == pytest.approx(var_r / 2, rel=0.02)


def _lost_between_two_tubes() -> tuple[JointState, PointObservations, Any]:
    """One point mapped precisely between two tubes 0.2 m apart, 3 m ahead; then the robot's
    heading σ grows to 8° (a gap without sightings), and a scan sees both tubes from where
    the robot believes it is."""
    tubes = np.array([[3.0, 0.1], [3.0, -0.1]])
    state = _mapped(np.array([[3.0, 0.0]]), np.diag([1e-4, 1e-4, np.deg2rad(8.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), tubes)[0]
    r = np.tile(R_POINT, (2, 1, 1))
    compat = compatibility(state, FeatureKind.POINT, z, r)
    return state, PointObservations(0.0, z, r), compat


def test_a_split_point_constrains_its_successors_and_keeps_the_heading() -> None:
    """Without the constraint the two successors start from the robot's pose alone and the
    split point's information (the map's frame, an 8° heading σ re-anchored) leaves with it;
    with it, "the point lay between them" re-anchors the heading."""
    from lineslam.slam.point_association import remove_features, split_contested

    sigma_after = {}
    for constrained in (False, True):
        gates = _gates(
            "jcbb",
            unique_pairings=True,
            break_ties=True,
            split_contested=True,
            split_contested_constraint=constrained,
        )
        state, obs, compat = _lost_between_two_tubes()
        assoc = associate_points(compat, state, gates)
        assert assoc.pairs == [] and assoc.ambiguous == [0, 1]
        new, contested = split_contested(state, obs, (assoc, compat), None, 1, gates)
        assert len(new) == 2 and contested == [state.features[0].id]
        remove_features(state, contested)
        assert [f.id for f in state.features] == new
        np.testing.assert_allclose(
            state.feature_values([0, 1]), [[3.0, 0.1], [3.0, -0.1]], atol=1e-6
        )
        sigma_after[constrained] = float(np.degrees(np.sqrt(state.pose_covariance[2, 2])))
    assert sigma_after[False] > 7.9  # the successors said nothing about the heading
    # The point was known to 1 mm and ±0.1 m along the segment at 3 m: a ~2° heading σ.
    assert sigma_after[True] < 2.5


def test_constrain_between_is_the_ekf_update_and_skips_a_point_far_off() -> None:
    from lineslam.slam.point_association import constrain_between

    rng = np.random.default_rng(3)
    state = _mapped(
        np.array([[3.03, 0.04], [3.0, 0.1], [3.1, -0.1], [5.0, 1.0]]),  # on the segment
        np.diag([0.01, 0.02, np.deg2rad(5.0) ** 2]),
    )
    a = rng.normal(size=(state.dim, state.dim)) * 0.01
    state.predict(np.zeros(3), a[:3, :3] @ a[:3, :3].T)
    x, p = state.x.copy(), state.P.copy()
    n = state.dim
    h = np.zeros((2, n))
    h[:, 3:5], h[:, 5:7], h[:, 7:9] = np.eye(2), -0.5 * np.eye(2), -0.5 * np.eye(2)
    d = x[5:7] - x[7:9]
    r = 0.25 * np.outer(d, d) + 1e-6 * np.eye(2)
    nu = 0.5 * (x[5:7] + x[7:9]) - x[3:5]
    s = h @ p @ h.T + r
    k = p @ h.T @ np.linalg.inv(s)
    assert constrain_between(state, [0], [1], [2], 9.21) == 1
    np.testing.assert_allclose(state.x, x + k @ nu, atol=1e-12)
    np.testing.assert_allclose(state.P, p - k @ s @ k.T, atol=1e-12)
    # A point 2 m from the pair's midpoint did not lie between them: nothing is applied.
    before = state.x.copy()
    assert constrain_between(state, [3], [1], [2], 9.21) == 0
    np.testing.assert_array_equal(state.x, before)


def _row_with_unmapped_end() -> tuple[JointState, Any]:
    """Five landmarks 0.5 m apart along the line of sight (x = 2 … 4 m at y = 0.2 m), the
    farthest not mapped, a robot lost in heading (15°) and 0.25 m in position, and the
    sightings of the far four from the true pose (the origin). Moved back 0.5 m, the robot
    would see every mapped landmark where the next one stands: that shifted hypothesis pairs
    all four sightings, the true one three (the far end is new)."""
    row = np.column_stack([2.0 + 0.5 * np.arange(5), np.full(5, 0.2)])
    state = _mapped(row[:4], np.diag([0.25**2, 0.25**2, np.deg2rad(15.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), row[1:])[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (4, 1, 1)))
    return state, compat


def test_a_row_with_an_unmapped_end_is_not_paired_shifted_by_one_place() -> None:
    true_pairs = [(0, 1), (1, 2), (2, 3)]
    shifted = [(0, 0), (1, 1), (2, 2), (3, 3)]
    state, compat = _row_with_unmapped_end()
    # Most pairings first (JCBB) prefers the shifted row; charging the unpaired far end a
    # new-landmark cost (D² + c × unpaired) prefers the true one, whose fit needs no shift.
    assert jcbb_search(compat, state, 0.95).pairs == shifted
    assert jcbb_search(compat, state, 0.95, unpaired_cost=1.0).pairs == true_pairs
    # The shift is a translation along the row: its joint D² is the prior's alone, (0.5/0.25)².
    assert jcbb_search(compat, state, 0.95).d2 == pytest.approx(4.0, rel=0.05)
    # A cost above that D² pays for the extra pairing: the shifted row wins again.
    assert jcbb_search(compat, state, 0.95, unpaired_cost=5.0).pairs == shifted
    reloc = {"relocalize_heading_sigma_deg": 10.0, "relocalize_margin": 1}
    old = associate_points(compat, state, _gates("jcbb", **reloc))
    new = associate_points(compat, state, _gates("jcbb", relocalize_unpaired_cost=1.0, **reloc))
    assert old.pairs == shifted
    assert new.pairs == true_pairs and new.new == [] and new.ambiguous == [3]


def test_a_window_is_held_when_a_shifted_rival_scores_almost_as_well() -> None:
    """With the cost, uniqueness asks the disjoint rival (here the shifted row) to score
    worse by cost × margin: at margin 2 (c = 1) the shifted row's D² of 4 is 3 above the true
    hypothesis's score of 1, enough; at margin 4 it is not, and nothing is paired."""
    state, compat = _row_with_unmapped_end()
    for margin, applied in ((2, True), (4, False)):
        gates = _gates(
            "jcbb",
            relocalize_heading_sigma_deg=10.0,
            relocalize_margin=margin,
            relocalize_unpaired_cost=1.0,
        )
        assert bool(associate_points(compat, state, gates).pairs) is applied


def test_repeats_inside_a_released_window_are_inflated_as_repeats() -> None:
    """One landmark sighted in three held scans 0.2 s apart: with
    ``points.repeat_within_window`` the second and third pairings get their R scaled by
    (1 + ρ)/(1 − ρ), ρ = ρ₀ exp(−0.2 s / τ) (each repeats the scan before); without it the
    three count as fresh sightings (the point was never seen before the window)."""
    from lineslam.slam.repeats import PointRepeats, repeat_inflation

    state = _mapped(np.array([[3.0, 0.0]]), np.diag([1e-4, 1e-4, 1e-6]))
    z = POINT_MODEL.predict(np.zeros(3), np.array([[3.0, 0.0]] * 3))[0]
    compat = compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (3, 1, 1)))
    item = (Association(pairs=[(0, 0), (1, 0), (2, 0)]), compat)
    stamps = np.array([10.0, 10.2, 10.4])
    rho = {"repeat_range_correlation": 0.9, "repeat_bearing_correlation": 0.5}
    for within in (False, True):
        points = load_config(None, {"points": {**rho, "repeat_within_window": within}}).points
        repeats = PointRepeats(points)
        _, out = repeats.inflate(state, item, 1, 10.4, stamps)  # type: ignore[misc]
        scale = out.observation_covariances[:, 0, 0, 0] / R_POINT[0, 0]
        expected = repeat_inflation(0.9 * np.exp(-0.2 / points.repeat_range_time_s))
        if within:
            np.testing.assert_allclose(scale, [1.0, expected, expected])
        else:
            np.testing.assert_allclose(scale, [1.0, 1.0, 1.0])
