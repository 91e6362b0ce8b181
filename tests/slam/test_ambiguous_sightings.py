"""Ambiguous sightings against their candidate sets (slam/ambiguous_sightings.py)."""

from __future__ import annotations

import numpy as np
from scipy.stats import multivariate_normal

from lineslam.config import load_config
from lineslam.features.base import FeatureKind
from lineslam.features.points import POINT_MODEL
from lineslam.records import PointObservations
from lineslam.slam.ambiguous_sightings import blend, blended_update, update_with_ambiguous
from lineslam.slam.associate import Association, chi2_threshold, compatibility
from lineslam.slam.state import JointState
from tests.jacobians import numerical_jacobian

R_POINT = np.diag([0.02**2, np.deg2rad(0.6) ** 2])
#: A row of three tubes 0.18 m apart, 4 m ahead (MRCLAM's clusters).
TUBES = np.array([[4.0, -0.18], [4.0, 0.0], [4.0, 0.18]])


def _mapped(points: np.ndarray, pose_cov: np.ndarray, pose: np.ndarray) -> JointState:
    """Landmarks mapped precisely from the origin; then the robot's estimate is ``pose`` with
    covariance ``pose_cov`` (correlations with the map kept from the mapping)."""
    state = JointState(np.zeros(3), covariance=np.diag([1e-10, 1e-10, 1e-10]))
    z0 = POINT_MODEL.predict(np.zeros(3), points)[0]
    state.augment(z0, np.tile(np.diag([1e-6, 1e-8]), (len(points), 1, 1)), FeatureKind.POINT)
    state.predict(np.zeros(3), pose_cov)
    state.x[:3] = pose
    return state


def _compat(state: JointState, z: np.ndarray):  # type: ignore[no-untyped-def]
    return compatibility(state, FeatureKind.POINT, z, np.tile(R_POINT, (len(z), 1, 1)))


def _by_hand(state: JointState, z: np.ndarray, cols: list[int]) -> tuple[np.ndarray, ...]:
    """The moment-matched observation written out: PDAF weights from the Gaussian densities,
    H by differentiating the weighted mean prediction numerically."""
    x, p = state.x.copy(), state.P.copy()
    preds, s_list = [], []
    for c in cols:
        h = numerical_jacobian(lambda v, c=c: _h(v, c), x)
        preds.append(_h(x, c))
        s_list.append(h @ p @ h.T + R_POINT)
    nu = [np.array([z[0] - zc[0], np.angle(np.exp(1j * (z[1] - zc[1])))]) for zc in preds]
    w = np.array(
        [multivariate_normal(np.zeros(2), s).pdf(v) for v, s in zip(nu, s_list, strict=True)]
    )
    w /= w.sum()
    mean = sum(wc * v for wc, v in zip(w, nu, strict=True))
    spread = sum(wc * np.outer(v - mean, v - mean) for wc, v in zip(w, nu, strict=True))
    h_bar = numerical_jacobian(
        lambda v: sum(wc * _h(v, c) for wc, c in zip(w, cols, strict=True)), x
    )
    s_bar = h_bar @ p @ h_bar.T + R_POINT + spread
    return w, mean, h_bar, s_bar, x, p


def _h(v: np.ndarray, feature: int) -> np.ndarray:
    f = v[3 + 2 * feature : 5 + 2 * feature]
    return POINT_MODEL.predict(v[:3], f[None])[0][0]


def test_blend_and_robot_update_match_the_hand_computed_schmidt_update() -> None:
    pose = np.array([0.05, -0.03, np.deg2rad(3.0)])
    state = _mapped(TUBES, np.diag([0.05**2, 0.05**2, np.deg2rad(6.0) ** 2]), pose)
    z = POINT_MODEL.predict(np.zeros(3), TUBES[1:2])[0]
    compat = _compat(state, z)
    cols = [0, 1, 2]
    w, mean, h, s, x, p = _by_hand(state, z[0], cols)
    b = blend(compat, 0, cols)
    np.testing.assert_allclose(b.weights, w, rtol=1e-6)
    np.testing.assert_allclose(b.innovation, mean, atol=1e-9)
    k = p @ h.T @ np.linalg.inv(s)
    nis = blended_update(state, compat, [b], joint=False)
    assert np.isclose(nis, mean @ np.linalg.solve(s, mean), rtol=1e-5)
    # Schmidt: the robot moves by K_r ν, its rows of P by K_r H P; the map does not move.
    np.testing.assert_allclose(state.x[:3], x[:3] + k[:3] @ mean, atol=1e-8)
    np.testing.assert_allclose(state.x[3:], x[3:], atol=0)
    expected = p.copy()
    expected[:3] -= k[:3] @ h @ p
    expected[:, :3] = expected[:3].T
    expected[:3, :3] = p[:3, :3] - k[:3] @ s @ k[:3].T
    np.testing.assert_allclose(state.P, expected, atol=1e-9)
    np.testing.assert_array_equal(state.P[3:, 3:], p[3:, 3:])


def test_joint_update_matches_the_hand_computed_ekf_update() -> None:
    pose = np.array([0.0, 0.04, np.deg2rad(-4.0)])
    state = _mapped(TUBES, np.diag([0.03**2, 0.03**2, np.deg2rad(5.0) ** 2]), pose)
    z = POINT_MODEL.predict(np.zeros(3), TUBES[2:3])[0]
    compat = _compat(state, z)
    _, mean, h, s, x, p = _by_hand(state, z[0], [1, 2])
    blended_update(state, compat, [blend(compat, 0, [1, 2])], joint=True)
    k = p @ h.T @ np.linalg.inv(s)
    np.testing.assert_allclose(state.x, x + k @ mean, atol=1e-8)
    np.testing.assert_allclose(state.P, p - k @ s @ k.T, atol=1e-9)


def test_two_equal_candidates_weigh_alike_and_their_spread_is_added() -> None:
    """Hand case: tubes at (4, ±0.09), the robot at the origin, the sighting straight ahead at
    4 m. Both fit alike (mirror images): β = ½ each, ν = (4 − r, 0) with r = √(16 + 0.09²),
    and the spread is diag(0, a²) with a = atan(0.09 / 4)."""
    tubes = np.array([[4.0, -0.09], [4.0, 0.09]])
    state = _mapped(tubes, np.diag([1e-6, 1e-6, np.deg2rad(3.0) ** 2]), np.zeros(3))
    z = np.array([[4.0, 0.0]])
    b = blend(_compat(state, z), 0, [0, 1])
    np.testing.assert_allclose(b.weights, [0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(b.innovation, [4.0 - np.hypot(4.0, 0.09), 0.0], atol=1e-12)
    a = np.arctan(0.09 / 4.0)
    np.testing.assert_allclose(b.r - R_POINT, np.diag([0.0, a * a]), atol=1e-12)
    np.testing.assert_allclose(b.h_r[1], [0.0, -4.0 / (16.0 + 0.09**2), -1.0], atol=1e-12)
    # A repeated sighting: R scaled component-wise, the spread by its own factor.
    again = blend(_compat(state, z), 0, [0, 1], np.array([4.0, 9.0]), spread_scale=5.0)
    np.testing.assert_allclose(again.r, np.diag([4.0, 9.0]) @ R_POINT + np.diag([0, 5 * a * a]))


def test_a_cluster_sighting_improves_the_pose_and_leaves_every_landmark_alone() -> None:
    """The robot's heading is off by up to 10° (σ 8°); one scan sees one tube of the row (which
    one is drawn), all three inside the gate. The blended update brings the heading error
    to about the bearing spread of the row (2° on average) and is consistent with its covariance;
    no landmark's estimate or covariance changes."""
    rng = np.random.default_rng(3)
    errors_before, errors_after = [], []
    for _ in range(40):
        truth = np.array([0.0, 0.0, 0.0])
        offset = np.array([0.02, -0.02, np.deg2rad(rng.uniform(-10.0, 10.0))])
        cov = np.diag([0.03**2, 0.03**2, np.deg2rad(8.0) ** 2])
        state = _mapped(TUBES, cov, truth + offset)
        seen = int(rng.integers(3))
        z = POINT_MODEL.predict(truth, TUBES[seen : seen + 1])[0]
        z += rng.normal(size=2) * np.sqrt(np.diag(R_POINT))
        compat = _compat(state, z)
        cols = [int(c) for c in np.flatnonzero(compat.d2[0] < chi2_threshold(0.99, 2))]
        assert len(cols) == 3
        map_x, map_p = state.x[3:].copy(), state.P[3:, 3:].copy()
        blended_update(state, compat, [blend(compat, 0, cols)], joint=False)
        np.testing.assert_array_equal(state.x[3:], map_x)
        np.testing.assert_array_equal(state.P[3:, 3:], map_p)
        assert np.all(np.linalg.eigvalsh(state.P) > -1e-12)
        err = state.x[2] - truth[2]
        errors_before.append(abs(offset[2]))
        errors_after.append(abs(err))
        assert abs(err) < 3.0 * np.sqrt(state.P[2, 2]) + 1e-9
    assert np.mean(errors_after) < 0.4 * np.mean(errors_before)
    assert np.mean(errors_after) < np.deg2rad(2.0)


def test_a_joint_cluster_update_moves_the_landmarks_little_and_keeps_their_spacing() -> None:
    """``joint``: the candidates take their weighted share of the gain, but precisely mapped
    tubes barely move (< 5 mm) and stay 0.18 m apart (< 1 mm), while the heading improves."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        turn = rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 10.0)  # beyond the row's ±2.6°
        offset = np.array([0.02, -0.02, np.deg2rad(turn)])
        state = _mapped(TUBES, np.diag([0.03**2, 0.03**2, np.deg2rad(8.0) ** 2]), offset)
        seen = int(rng.integers(3))
        z = POINT_MODEL.predict(np.zeros(3), TUBES[seen : seen + 1])[0]
        compat = _compat(state, z)
        blended_update(state, compat, [blend(compat, 0, [0, 1, 2], uniform=True)], joint=True)
        tubes = state.x[3:].reshape(-1, 2)
        assert np.max(np.linalg.norm(tubes - TUBES, axis=1)) < 0.005
        gaps = np.linalg.norm(np.diff(tubes, axis=0), axis=1)
        np.testing.assert_allclose(gaps, 0.18, atol=0.001)
        assert abs(state.x[2]) < abs(offset[2])
        assert np.all(np.linalg.eigvalsh(state.P) > -1e-12)


def test_only_ambiguous_sightings_with_enough_candidates_are_used() -> None:
    config = load_config(None, {"points": {"ambiguous_update": "robot"}})
    gate = chi2_threshold(0.99, 2)
    pose = np.array([0.0, 0.0, np.deg2rad(2.0)])
    state = _mapped(TUBES, np.diag([0.03**2, 0.03**2, np.deg2rad(8.0) ** 2]), pose)
    z = POINT_MODEL.predict(np.zeros(3), TUBES[:2])[0]
    points = PointObservations(0.0, z, np.tile(R_POINT, (2, 1, 1)))
    compat = _compat(state, z)
    before = state.x.copy()
    paired = Association(pairs=[(0, 0)], ambiguous=[1])
    # Sighting 1 keeps tubes 1 and 2 (tube 0 was paired in its scan): two candidates.
    assert update_with_ambiguous(state, points, (paired, compat), None, config, gate, False) == 1
    assert not np.allclose(state.x[:3], before[:3])
    state = _mapped(TUBES, np.diag([0.03**2, 0.03**2, np.deg2rad(8.0) ** 2]), pose)
    off = load_config(None, {"points": {"ambiguous_update": False}})  # YAML's bare "off"
    assert off.points.ambiguous_update == "off"
    assert update_with_ambiguous(state, points, (paired, compat), None, off, gate, False) == 0
    assert update_with_ambiguous(state, points, (paired, compat), None, config, gate, True) == 0
    few = load_config(
        None, {"points": {"ambiguous_update": "robot", "ambiguous_min_candidates": 3}}
    )
    assert update_with_ambiguous(state, points, (paired, compat), None, few, gate, False) == 0
    np.testing.assert_array_equal(state.x, before)
    calm = load_config(
        None, {"points": {"ambiguous_update": "robot", "ambiguous_min_heading_sigma_deg": 9.0}}
    )
    assert update_with_ambiguous(state, points, (paired, compat), None, calm, gate, False) == 0


def test_a_sighting_near_a_tentative_point_is_not_blended() -> None:
    """The landmark seen may be the one the map does not hold yet (a tentative point next to
    the candidates): then none of the candidates is right."""
    settings = {"ambiguous_update": "robot", "ambiguous_tentative_confidence": 0.99}
    config = load_config(None, {"points": settings})
    gate = chi2_threshold(0.99, 2)
    state = _mapped(TUBES[:2], np.diag([0.03**2, 0.03**2, np.deg2rad(8.0) ** 2]), np.zeros(3))
    z = POINT_MODEL.predict(np.zeros(3), TUBES[1:])[0]  # tubes 1 and 2: 2 is not mapped
    points = PointObservations(0.0, z, np.tile(R_POINT, (2, 1, 1)))
    compat = _compat(state, z)
    assoc = Association(pairs=[], ambiguous=[0, 1])
    with_both = update_with_ambiguous(
        state.copy(), points, (assoc, compat), None, config, gate, False
    )
    assert with_both == 2
    state.augment(z[1:], np.tile(R_POINT, (1, 1, 1)), FeatureKind.POINT, confirmed=False)
    # The sighting of tube 2 fits the tentative point and is left out; tube 1's does not.
    assert update_with_ambiguous(state, points, (assoc, compat), None, config, gate, False) == 1
