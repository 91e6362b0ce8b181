"""The joint state: predict, augment, update, remove against dense textbook formulas."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.features.base import FeatureKind
from lineslam.geometry import compound
from lineslam.slam.state import JointState

RNG = np.random.default_rng(11)


def random_spd(n: int, rng: np.random.Generator, scale: float = 0.1) -> np.ndarray:
    a = rng.normal(size=(n, n)) * scale
    return a @ a.T + 1e-3 * np.eye(n)


def state_with_features(n: int, rng: np.random.Generator) -> JointState:
    state = JointState([0.3, -0.2, 0.1], covariance=random_spd(3, rng, 0.05))
    z = np.column_stack([rng.uniform(1, 5, n), rng.uniform(-3, 3, n)])
    r = np.array([random_spd(2, rng, 0.05) for _ in range(n)])
    state.augment(z, r, FeatureKind.LINE)
    return state


def dense_augment_reference(state: JointState, z: np.ndarray, r: np.ndarray) -> tuple:
    """x and P after augmentation by the textbook full-size equation P' = F P Fᵀ + G R Gᵀ."""
    from lineslam.features.lines import LINE_MODEL

    n = state.dim
    k = z.shape[0]
    pose = state.pose
    f_big = np.zeros((n + 2 * k, n))
    f_big[:n, :n] = np.eye(n)
    g_big = np.zeros((n + 2 * k, 2 * k))
    x_new = list(state.x)
    for i in range(k):
        f, g_r, g_z = LINE_MODEL.initialize(pose, z[i])
        x_new += list(f)
        f_big[n + 2 * i : n + 2 * i + 2, :3] = g_r
        g_big[n + 2 * i : n + 2 * i + 2, 2 * i : 2 * i + 2] = g_z
    r_big = np.zeros((2 * k, 2 * k))
    for i in range(k):
        r_big[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = r[i]
    return np.array(x_new), f_big @ state.P @ f_big.T + g_big @ r_big @ g_big.T


def test_predict_equals_dense_formula_and_touches_only_robot_rows() -> None:
    state = state_with_features(6, RNG)
    p0, x0 = state.P.copy(), state.x.copy()
    u = np.array([0.2, 0.05, 0.1])
    q = np.diag([0.01, 0.02, 0.003])
    state.predict(u, q)
    pose, j1, j2 = compound(x0[:3], u)
    n = state.dim
    f = np.eye(n)
    f[:3, :3] = j1
    g = np.zeros((n, 3))
    g[:3] = j2
    np.testing.assert_allclose(state.x[:3], pose)
    np.testing.assert_allclose(state.x[3:], x0[3:])
    # The robot–feature cross blocks as read from the lower triangle (before P mirrors it).
    cross = state.robot_feature_covariances(np.arange(6))
    np.testing.assert_allclose(state.P, f @ p0 @ f.T + g @ q @ g.T, atol=1e-14)
    np.testing.assert_array_equal(state.P[3:, 3:], p0[3:, 3:])
    np.testing.assert_array_equal(cross, state.P[:3, 3:].reshape(3, 6, 2).transpose(1, 0, 2))


def test_predict_grows_pose_uncertainty() -> None:
    state = JointState([0, 0, 0])
    traces = []
    for _ in range(20):
        state.predict(np.array([0.1, 0.0, 0.05]), np.diag([1e-4, 1e-4, 1e-3]))
        traces.append(np.trace(state.pose_covariance))
    assert np.all(np.diff(traces) > 0)


def test_augment_equals_dense_formula() -> None:
    state = state_with_features(4, RNG)
    z = np.array([[2.0, 0.5], [3.0, -2.0], [1.0, 3.0]])
    r = np.array([random_spd(2, RNG, 0.05) for _ in range(3)])
    x_ref, p_ref = dense_augment_reference(state, z, r)
    state.augment(z, r, FeatureKind.LINE)
    np.testing.assert_allclose(state.x, x_ref, atol=1e-12)
    np.testing.assert_allclose(state.P, p_ref, atol=1e-12)
    # The new features are correlated with the robot: the cross-covariance is not zero.
    assert np.abs(state.P[:3, -6:]).max() > 1e-6


def test_one_equation_augmentation_equals_sequential() -> None:
    base = state_with_features(3, RNG)
    z = np.column_stack([RNG.uniform(1, 5, 5), RNG.uniform(-3, 3, 5)])
    r = np.array([random_spd(2, RNG, 0.05) for _ in range(5)])
    batch = JointState(base.pose, base.pose_covariance)
    batch.augment(base.feature_values(), base.feature_covariances(), FeatureKind.LINE)
    seq = JointState(base.pose, base.pose_covariance)
    seq.augment(base.feature_values(), base.feature_covariances(), FeatureKind.LINE)
    batch.augment(z, r, FeatureKind.LINE)
    for i in range(5):
        seq.augment(z[i : i + 1], r[i : i + 1], FeatureKind.LINE)
    np.testing.assert_allclose(batch.x, seq.x, atol=1e-12)
    np.testing.assert_allclose(batch.P, seq.P, atol=1e-12)
    assert [f.id for f in batch.features] == [f.id for f in seq.features]


def test_augment_beyond_capacity_keeps_values() -> None:
    state = JointState([0, 0, 0], capacity=1)
    for i in range(40):
        state.augment(
            np.array([[1.0 + i, 0.1 * i]]), np.array([np.eye(2) * 0.01]), FeatureKind.LINE
        )
    assert state.n_features == 40 and state.dim == 83
    np.testing.assert_allclose(state.feature_values()[:, 0], 1.0 + np.arange(40))


def linear_case(m: int, rng: np.random.Generator):
    state = state_with_features(6, rng)
    # Spread the state so the update keeps ρ > 0 and angles small (no re-parametrization).
    idx = rng.choice(6, size=m, replace=False)
    h_r = rng.normal(size=(m, 2, 3)) * 0.5
    h_f = rng.normal(size=(m, 2, 2)) * 0.5 + np.eye(2)
    r = np.array([random_spd(2, rng, 0.1) for _ in range(m)])
    z = rng.normal(size=(m, 2)) * 0.05
    return state, idx, h_r, h_f, r, z


def predicted(state: JointState, j: int, h_r: np.ndarray, h_f: np.ndarray) -> np.ndarray:
    o = state.offset(j)
    return h_r @ state.x[:3] + h_f @ state.x[o : o + 2]


def test_batched_update_equals_sequential_in_linear_case() -> None:
    state, idx, h_r, h_f, r, z = linear_case(4, RNG)
    batch = JointState(state.pose, state.pose_covariance)
    batch.augment(state.feature_values(), state.feature_covariances(), FeatureKind.LINE)
    batch._P[: state.dim, : state.dim] = state.P  # same joint P including cross terms
    seq = JointState(state.pose, state.pose_covariance)
    seq.augment(state.feature_values(), state.feature_covariances(), FeatureKind.LINE)
    seq._P[: state.dim, : state.dim] = state.P
    # Linear model h(x) = H x, measurements z + H x0 so innovations stay small.
    offsets = np.array([predicted(state, j, h_r[i], h_f[i]) for i, j in enumerate(idx)])
    meas = z + offsets
    v = np.array([meas[i] - predicted(batch, j, h_r[i], h_f[i]) for i, j in enumerate(idx)])
    batch.update(idx, v, h_r, h_f, r)
    for i, j in enumerate(idx):
        vi = meas[i] - predicted(seq, j, h_r[i], h_f[i])
        seq.update([j], vi[None], h_r[i : i + 1], h_f[i : i + 1], r[i : i + 1])
    np.testing.assert_allclose(batch.x, seq.x, atol=1e-9)
    np.testing.assert_allclose(batch.P, seq.P, atol=1e-9)


@pytest.mark.parametrize("history", ["augmented", "predicted", "updated"])
def test_update_equals_dense_kalman_formula_and_stays_symmetric_psd(history: str) -> None:
    """From a fresh map, after a prediction (P's robot rows not yet mirrored) and after an
    update (P's upper triangle not yet mirrored): the update reads P the same way."""
    state, idx, h_r, h_f, r, v = linear_case(3, RNG)
    if history != "augmented":
        state.predict(np.array([0.1, 0.02, 0.05]), np.diag([1e-3, 1e-3, 1e-4]))
    if history == "updated":
        state.update(idx[:1], v[:1] * 0.5, h_r[:1], h_f[:1], r[:1] * 4.0)
    n = state.dim
    h = np.zeros((6, n))
    for i, j in enumerate(idx):
        h[2 * i : 2 * i + 2, :3] = h_r[i]
        o = state.offset(j)
        h[2 * i : 2 * i + 2, o : o + 2] = h_f[i]
    r_big = np.zeros((6, 6))
    for i in range(3):
        r_big[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = r[i]
    p0, x0 = state.copy().P.copy(), state.x.copy()  # the copy mirrors P, not the state
    s = h @ p0 @ h.T + r_big
    k = p0 @ h.T @ np.linalg.inv(s)
    report = state.update(idx, v, h_r, h_f, r)
    np.testing.assert_allclose(state.x, x0 + k @ v.ravel(), atol=1e-10)
    i_kh = np.eye(n) - k @ h
    joseph = i_kh @ p0 @ i_kh.T + k @ r_big @ k.T
    np.testing.assert_allclose(state.P, joseph, atol=1e-10)
    np.testing.assert_array_equal(state.P, state.P.T)
    assert np.linalg.eigvalsh(state.P).min() > -1e-12
    assert report.dof == 6
    assert report.nis == pytest.approx(float(v.ravel() @ np.linalg.solve(s, v.ravel())))


def test_update_flips_line_that_crosses_the_origin() -> None:
    state = JointState([0, 0, 0], covariance=np.eye(3) * 1e-4)
    state.augment(np.array([[0.01, 0.3]]), np.array([np.diag([1.0, 0.01])]), FeatureKind.LINE)
    p_before = state.P.copy()
    # An update that pushes ρ below zero must give (−ρ, φ + π) and negate its row and column.
    h_r = np.zeros((1, 2, 3))
    h_f = np.array([np.eye(2)])
    state.update([0], np.array([[-0.5, 0.0]]), h_r, h_f, np.array([np.diag([1e-6, 1e-6])]))
    rho, phi = state.feature_values()[0]
    assert rho > 0 and -np.pi < phi <= np.pi
    assert phi == pytest.approx(0.3 - np.pi, abs=1e-3)
    assert np.sign(state.P[0, 3]) == -np.sign(p_before[0, 3]) or abs(p_before[0, 3]) < 1e-12


def test_remove_deletes_rows_and_columns() -> None:
    state = state_with_features(5, RNG)
    p0, x0 = state.P.copy(), state.x.copy()
    ids = [f.id for f in state.features]
    state.remove([1, 3])
    keep = np.r_[0:3, 3:5, 7:9, 11:13]
    np.testing.assert_array_equal(state.x, x0[keep])
    np.testing.assert_array_equal(state.P, p0[np.ix_(keep, keep)])
    assert [f.id for f in state.features] == [ids[0], ids[2], ids[4]]
    assert state.index_of(ids[4]) == 2
    # Augmenting after a removal still works and gives fresh ids.
    new = state.augment(np.array([[1.0, 0.0]]), np.array([np.eye(2)]), FeatureKind.LINE)
    assert new[0] not in ids and state.n_features == 4


def test_remove_after_an_update_keeps_exactly_the_other_rows_and_columns() -> None:
    """remove() compacts P in place from its lower triangle; the result must be the kept
    rows and columns of the whole (symmetric) P, whatever features go."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = int(rng.integers(2, 90))
        state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-3, 1e-3, 1e-4]), capacity=4)
        z = np.column_stack([rng.uniform(0.5, 30.0, n), rng.uniform(-3.0, 3.0, n)])
        state.augment(z, np.tile(np.diag([1e-3, 1e-4]), (n, 1, 1)), FeatureKind.LINE)
        state.predict(np.array([0.1, 0.0, 0.01]), np.diag([1e-4, 1e-4, 1e-5]))
        seen = rng.choice(n, size=min(n, 3), replace=False)
        h_r = np.tile(np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), (seen.size, 1, 1))
        h_f = np.tile(np.eye(2), (seen.size, 1, 1))
        r = np.tile(np.diag([1e-2, 1e-3]), (seen.size, 1, 1))
        state.update(seen, rng.normal(size=(seen.size, 2)) * 1e-2, h_r, h_f, r)
        p, x = state.P.copy(), state.x.copy()
        drop = set(rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False).tolist())
        keep = [i for i in range(n) if i not in drop]
        rows = np.concatenate([np.arange(3)] + [3 + 2 * i + np.arange(2) for i in keep])
        state.remove(sorted(drop))
        assert np.array_equal(state.P, p[np.ix_(rows, rows)])
        assert np.array_equal(state.x, x[rows])
        assert np.array_equal(state.P, state.P.T)
