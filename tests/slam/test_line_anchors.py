"""The anchored line chart (ekf.line_anchors; slam/state.py anchor_correction): the update equals
an EKF run in the chart (ρ_a, φ), ρ_a = ρ − a·n(φ); with anchors at the origin it is the global
filter bit for bit; it does not depend on where the world origin lies; its first-estimate
Jacobians are the chart's derivatives."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.features.base import FeatureKind
from lineslam.features.lines import LINE_MODEL
from lineslam.slam.associate import (
    _JUDGED_FROM,
    _all_columns,
    _possible_lines,
    anchored_first_estimate_jacobians,
    chi2_threshold,
)
from lineslam.slam.state import JointState, line_anchors


def _normal(phi: np.ndarray) -> np.ndarray:
    return np.column_stack([np.cos(phi), np.sin(phi)])


def _tangent(phi: np.ndarray) -> np.ndarray:
    return np.column_stack([-np.sin(phi), np.cos(phi)])


def chart_jacobian(state: JointState) -> np.ndarray:
    """∂(global x)/∂(anchored x) at the current estimate: identity but ∂ρ/∂φ = a·t(φ)."""
    j = np.eye(state.dim)
    phi = state.feature_values()[:, 1]
    lever = np.einsum("ij,ij->i", line_anchors(state, np.arange(state.n_features)), _tangent(phi))
    for i, c in enumerate(lever):
        o = state.offset(i)
        j[o, o + 1] = c
    return j


def to_anchored(state: JointState) -> tuple[np.ndarray, np.ndarray]:
    """The state in the anchored chart: (ρ − a·n(φ), φ) and J⁻¹ P J⁻ᵀ."""
    x = state.x.copy()
    f = state.feature_values()
    a = line_anchors(state, np.arange(state.n_features))
    x[3::2] = f[:, 0] - np.einsum("ij,ij->i", a, _normal(f[:, 1]))
    j_inv = np.linalg.inv(chart_jacobian(state))
    return x, j_inv @ state.P @ j_inv.T


def built(origin: tuple[float, float], anchored: bool, seed: int = 3) -> JointState:
    """A robot that maps lines at three places and sees them again, all moved by ``origin``."""
    rng = np.random.default_rng(seed)
    state = JointState(
        [origin[0] + 1.0, origin[1] - 2.0, 0.4],
        covariance=np.diag([1e-3, 1e-3, 1e-4]),
        anchored_lines=anchored,
    )
    u = np.array([2.0, 0.3, 0.25])
    q = np.diag([4e-3, 4e-3, 3e-4])
    r = np.array([np.diag([0.02**2, np.deg2rad(1.0) ** 2])] * 4)
    noise = np.random.default_rng(seed + 1)
    for _ in range(3):
        z = np.column_stack([rng.uniform(1.0, 6.0, 4), rng.uniform(-3.0, 3.0, 4)])
        state.augment(z, r, FeatureKind.LINE)
        state.predict(u, q)
        idx = np.arange(state.n_features)
        pred, h_r, h_f = LINE_MODEL.predict(state.pose, state.feature_values(idx))
        # Sightings in the robot's frame (ρ ≥ 0 there), so they do not depend on the world.
        z, _ = LINE_MODEL.canonical(pred)
        z += noise.normal(size=pred.shape) * [0.05, np.deg2rad(2.0)]
        rr = np.array([r[0]] * idx.size)
        v, r_aligned = LINE_MODEL.innovations(z, rr, pred)
        state.update(idx, v[idx, idx], h_r, h_f, r_aligned[idx, idx])
    return state


def test_the_update_equals_an_ekf_in_the_anchored_chart() -> None:
    state = built((80.0, -60.0), anchored=True)
    state.predict(np.array([1.0, 0.0, 0.1]), np.diag([1e-3, 1e-3, 1e-4]))
    idx = np.array([0, 5, 9])
    xa, pa = to_anchored(state)
    a = line_anchors(state, idx)
    # The EKF in the chart: h_ρ = ρ_a + (a − r)·n(φ), h_φ = φ − θ, linearized at the estimate.
    _, h_r, h_f = LINE_MODEL.predict(state.pose, state.feature_values(idx))
    v = np.array([[0.04, 0.01], [-0.03, -0.02], [0.02, 0.015]])
    r = np.array([np.diag([1e-4, 1e-4])] * 3)
    h = np.zeros((6, state.dim))
    for i, j in enumerate(idx):
        o = state.offset(j)
        phi = state.feature_values([j])[0, 1]
        h[2 * i : 2 * i + 2, :3] = h_r[i]
        h[2 * i : 2 * i + 2, o] = h_f[i][:, 0]
        h[2 * i, o + 1] = (a[i] - state.pose[:2]) @ _tangent(np.array([phi]))[0]
        h[2 * i + 1, o + 1] = 1.0
    s = h @ pa @ h.T + np.kron(np.eye(3), r[0])
    k = pa @ h.T @ np.linalg.inv(s)
    xa_new = xa + k @ v.ravel()
    pa_new = pa - k @ s @ k.T
    state.update(idx, v, h_r, h_f, r)
    got_xa, got_pa = to_anchored(state)
    np.testing.assert_allclose(got_xa, xa_new, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got_pa, pa_new, rtol=0, atol=1e-10)
    # Premise: the chart matters here (the global filter ends elsewhere).
    glob = built((80.0, -60.0), anchored=False)
    assert np.abs(glob.P - state.P).max() > 1e-4


def test_anchors_at_the_origin_are_the_global_filter_bit_for_bit() -> None:
    plain = built((0.0, 0.0), anchored=False)
    rng = np.random.default_rng(5)
    anchored = JointState(plain.pose, covariance=plain.pose_covariance, anchored_lines=True)
    reference = JointState(plain.pose, covariance=plain.pose_covariance)
    r = np.array([np.diag([4e-4, 3e-4])] * 5)
    z = np.column_stack([np.arange(1.0, 6.0), np.linspace(-2, 2, 5)])
    for state in (anchored, reference):
        state.augment(z, r, FeatureKind.LINE)
    assert np.abs(line_anchors(anchored, np.arange(5))).min() > 0.5  # at the robot, not 0
    anchored._anchors = np.zeros_like(anchored._anchors)  # every anchor at the world origin
    for _ in range(4):
        v = rng.normal(size=(5, 2)) * 0.03
        for state in (anchored, reference):
            state.predict(np.array([0.5, 0.1, 0.2]), np.diag([1e-3, 1e-3, 1e-4]))
            idx = np.arange(5)
            _, h_r, h_f = LINE_MODEL.predict(state.pose, state.feature_values(idx))
            state.update(idx, v, h_r, h_f, r)
    np.testing.assert_array_equal(anchored.x, reference.x)
    np.testing.assert_array_equal(anchored.P, reference.P)
    current = reference.feature_values()
    first = current + np.array([0.01, 0.02])
    h_f = LINE_MODEL.predict(reference.pose, first)[2]
    same = anchored_first_estimate_jacobians(np.zeros((5, 2)), first, current, h_f)
    np.testing.assert_array_equal(same, h_f)


def _in_frame(state: JointState, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The anchored chart's x and P, the robot's position moved back by ``shift``."""
    x, p = to_anchored(state)
    x[:2] -= shift
    for i in range(state.n_features):  # the chart with ρ_a ≥ 0 (a line has two)
        o = state.offset(i)
        if x[o] < 0.0:
            x[o], x[o + 1] = -x[o], x[o + 1] + np.pi
            p[o, :] *= -1.0
            p[:, o] *= -1.0
        x[o + 1] = np.angle(np.exp(1j * x[o + 1]))
    return x, p


@pytest.mark.parametrize("shift", [(300.0, -200.0), (-1000.0, 50.0)])
def test_the_anchored_filter_does_not_depend_on_where_the_origin_lies(shift: tuple) -> None:
    d = np.asarray(shift)
    here, there = built((0.0, 0.0), anchored=True), built(tuple(d), anchored=True)
    x0, p0 = _in_frame(here, np.zeros(2))
    x1, p1 = _in_frame(there, d)
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-8)
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-9)
    # The global chart does depend on it (the premise of the option).
    g0, g1 = built((0.0, 0.0), anchored=False), built(tuple(d), anchored=False)
    assert np.abs(to_anchored(g1)[1] - to_anchored(g0)[1]).max() > 1e-6


def test_first_estimate_jacobians_are_the_charts_derivatives() -> None:
    """H_f at the first estimate in the anchored chart, times ∂(ρ_a, φ)/∂(ρ, φ) at the current
    estimate, by central differences of h(r, (ρ_a, φ)) = (ρ_a + (a − r)·n(φ), φ − θ)."""
    rng = np.random.default_rng(9)
    at = np.array([120.0, -45.0, 0.7])
    anchors = at[:2] + rng.normal(size=(6, 2)) * 8.0
    current = np.column_stack([rng.uniform(100, 150, 6), rng.uniform(-3, 3, 6)])
    first = current + np.column_stack([rng.normal(size=6) * 0.5, rng.normal(size=6) * 0.03])
    h_f = LINE_MODEL.predict(at, first)[2]
    got = anchored_first_estimate_jacobians(anchors, first, current, h_f)
    for i in range(6):
        a = anchors[i]

        def h(fa: np.ndarray, a: np.ndarray = a) -> np.ndarray:
            n = np.array([np.cos(fa[1]), np.sin(fa[1])])
            return np.array([fa[0] + (a - at[:2]) @ n, fa[1] - at[2]])

        fa0 = np.array([first[i, 0] - a @ [np.cos(first[i, 1]), np.sin(first[i, 1])], first[i, 1]])
        eps = 1e-6
        d = np.column_stack([(h(fa0 + e) - h(fa0 - e)) / (2 * eps) for e in np.eye(2) * eps])
        t = np.array([-np.sin(current[i, 1]), np.cos(current[i, 1])])
        to_chart = np.array([[1.0, -(a @ t)], [0.0, 1.0]])  # ∂(ρ_a, φ)/∂(ρ, φ) at the current φ
        np.testing.assert_allclose(got[i], d @ to_chart, rtol=0, atol=1e-6)
        assert abs(got[i][0, 1] - h_f[i][0, 1]) > 1e-3  # the premise: the lever arm changed


def test_the_exclusion_bound_keeps_every_anchored_line_under_the_gate() -> None:
    """``_possible_lines`` (used from 384 candidate lines on) may skip a line only when its D²
    is over the gate for every observation. Lines anchored 300 m down their normal, seen again
    from near the origin with first estimates 5° off their current φ, have an anchored FEJ
    lever −r·t(φ⁰) + a·(t(φ⁰) − t(φ)) ≈ |a|·5° ≈ 26 m while their stored (global) ρ has only
    the variance of a sighting (a·t(φ) ≈ 0): the bound must hold for the anchored lever (with
    the global chart's, |r|, it drops lines that are compatible)."""
    rng = np.random.default_rng(5)
    n = _JUDGED_FROM + 16
    state = JointState(
        [300.0, 0.0, 0.0],
        covariance=np.diag([1e-4, 1e-4, 1e-8]),
        jacobians="fej",
        anchored_lines=True,
    )
    r_line = np.diag([0.03**2, np.deg2rad(1.0) ** 2])
    z = np.column_stack([rng.uniform(1.0, 1000.0, n), rng.uniform(-0.01, 0.01, n)])
    state.augment(z, np.array([r_line] * n), FeatureKind.LINE)
    for j in range(n):  # settled 5° off the current estimate: the anchored lever grows
        state.features[j].first_estimate = state.feature_values([j])[0] + [0.0, np.deg2rad(5.0)]
    state.predict(np.array([-299.0, 0.5, 0.0]), np.diag([1e-4, 1e-4, 1e-8]))
    idx = np.arange(n)
    current = state.feature_values(idx)
    obs, _ = LINE_MODEL.canonical(LINE_MODEL.predict(state.pose, current)[0])
    obs[:, 0] += rng.normal(size=n) * 0.8
    r = np.array([r_line] * n)
    gate = chi2_threshold(0.95, 2)
    every = _all_columns(state, FeatureKind.LINE, idx, obs, r, current, "first")
    needed = np.flatnonzero((every.d2 < gate).any(axis=0))
    assert needed.size > 10
    assert np.isin(needed, _possible_lines(state, idx, obs, r, current, gate)).all()
    state.anchored_lines = False  # the premise: the global chart's lever would drop some
    assert not np.isin(needed, _possible_lines(state, idx, obs, r, current, gate)).all()


def _explicit_anchored_update(
    state: JointState, h: np.ndarray, v: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """An EKF update run in the anchored chart from ``state`` (H in the global chart at the
    estimate, as the filter is given it), mapped back to the global chart at the new estimate
    and brought to the canonical form (ρ ≥ 0: (ρ, φ) → (−ρ, φ + π) negates ρ's row)."""
    xa, pa = to_anchored(state)
    j = chart_jacobian(state)
    ha = h @ j
    s = ha @ pa @ ha.T + r
    k = np.linalg.solve(s, ha @ pa).T
    xa, pa = xa + k @ v, pa - k @ s @ k.T
    a = line_anchors(state, np.arange(state.n_features))
    x = xa.copy()
    x[3::2] += np.einsum("ij,ij->i", a, _normal(xa[4::2]))
    lever = np.einsum("ij,ij->i", a, _tangent(xa[4::2]))
    j_new = np.eye(state.dim)
    for i, c in enumerate(lever):
        j_new[3 + 2 * i, 4 + 2 * i] = c
    p = j_new @ pa @ j_new.T
    for i in range(state.n_features):
        o = 3 + 2 * i
        if x[o] < 0.0:
            x[o], x[o + 1] = -x[o], x[o + 1] + np.pi
            p[o, :] *= -1.0
            p[:, o] *= -1.0
        x[o + 1] = np.angle(np.exp(1j * x[o + 1]))
    x[2] = np.angle(np.exp(1j * x[2]))
    return x, p


def _stacked(state: JointState, idx: np.ndarray, h_r: np.ndarray, h_f: np.ndarray) -> np.ndarray:
    h = np.zeros((2 * idx.size, state.dim))
    for b, j in enumerate(idx):
        h[2 * b : 2 * b + 2, :3] = h_r[b]
        h[2 * b : 2 * b + 2, state.offset(j) : state.offset(j) + 2] += h_f[b]
    return h


def _augmented_in_chart(
    pose: np.ndarray, p_rr: np.ndarray, z: np.ndarray, r: np.ndarray
) -> np.ndarray:
    """The new lines' anchored covariance by central differences of g_a(x_r, z): the line seen
    as z from x_r, as (ρ − a·n(φ), φ) with the anchor a held at the robot's position."""
    a = pose[:2].copy()

    def g(xr: np.ndarray, zz: np.ndarray) -> np.ndarray:
        phi = zz[1] + xr[2]
        n = np.array([np.cos(phi), np.sin(phi)])
        return np.array([zz[0] + xr[:2] @ n - a @ n, phi])

    eps = 1e-6
    out = np.zeros((2 * len(z), 2 * len(z)))
    gr = [
        np.column_stack([(g(pose + e, zi) - g(pose - e, zi)) / (2 * eps) for e in np.eye(3) * eps])
        for zi in z
    ]
    for i, zi in enumerate(z):
        gz = np.column_stack(
            [(g(pose, zi + e) - g(pose, zi - e)) / (2 * eps) for e in np.eye(2) * eps]
        )
        for k in range(len(z)):
            out[2 * i : 2 * i + 2, 2 * k : 2 * k + 2] = gr[i] @ p_rr @ gr[k].T
        out[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] += gz @ r[i] @ gz.T
    for i, zi in enumerate(z):  # the state keeps ρ ≥ 0: (ρ, φ) → (−ρ, φ + π) negates ρ_a
        phi = zi[1] + pose[2]
        if zi[0] + pose[:2] @ [np.cos(phi), np.sin(phi)] < 0.0:
            out[2 * i, :] *= -1.0
            out[:, 2 * i] *= -1.0
    return out


def _block(r: np.ndarray) -> np.ndarray:
    out = np.zeros((2 * len(r), 2 * len(r)))
    for b, rb in enumerate(r):
        out[2 * b : 2 * b + 2, 2 * b : 2 * b + 2] = rb
    return out


def test_alias_pairings_sign_flips_and_fusion_are_the_explicit_anchored_ekf() -> None:
    """Far from the origin (the corridor's case): every augment is the chart's own augmentation,
    a prediction leaves the lines' chart alone, and every update — lines paired through their
    (−ρ, φ + π) alias, a line through the world origin whose ρ changes sign (the canonical
    flip), and a fusion of two lines with different anchors — equals the EKF run explicitly in
    the anchored chart, to 1e-9."""
    from lineslam.slam.state import constrain_features

    rng = np.random.default_rng(11)
    start = np.array([140.0, -60.0, 2.8])
    state = JointState(start, covariance=np.diag([0.04, 0.03, 3e-4]), anchored_lines=True)
    r_line = np.diag([0.02**2, np.deg2rad(1.0) ** 2])
    q = np.diag([4e-3, 4e-3, 3e-4])
    # A wall whose extension passes 5 cm from the world origin: its global ρ changes sign.
    phi0 = np.arctan2(start[1], start[0]) + np.pi / 2
    through_origin = np.array([[0.05 - start[:2] @ _normal(np.array([phi0]))[0], phi0 - start[2]]])
    flips = aliases = 0
    for leg in range(5):
        z = np.column_stack([rng.uniform(0.5, 6.0, 3), rng.uniform(-np.pi, np.pi, 3)])
        if leg == 0:
            z = np.vstack([LINE_MODEL.canonical(through_origin)[0], z])
        r = np.array([r_line] * len(z))
        before = to_anchored(state)[1]
        pose, p_rr = state.pose.copy(), state.pose_covariance.copy()
        state.augment(z, r, FeatureKind.LINE)
        pa = to_anchored(state)[1]
        old = before.shape[0]
        np.testing.assert_allclose(pa[:old, :old], before, rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            pa[old:, old:], _augmented_in_chart(pose, p_rr, z, r), rtol=0, atol=1e-9
        )
        kept = pa[3:, 3:].copy()
        state.predict(np.array([1.5, 0.4, 0.6 + 0.3 * leg]), q)
        np.testing.assert_allclose(to_anchored(state)[1][3:, 3:], kept, rtol=0, atol=1e-12)
        idx = np.arange(state.n_features)
        pred, h_r, h_f = LINE_MODEL.predict(state.pose, state.feature_values(idx))
        obs, _ = LINE_MODEL.canonical(pred + rng.normal(size=pred.shape) * [0.05, 0.02])
        v, r_al = LINE_MODEL.innovations(obs, np.array([r_line] * idx.size), pred)
        v, r_al = v[idx, idx], r_al[idx, idx]
        aliases += int(np.sum(pred[:, 0] < 0.0))  # paired through (−ρ, φ + π)
        want = _explicit_anchored_update(
            state, _stacked(state, idx, h_r, h_f), v.ravel(), _block(r_al)
        )
        phi_before = state.feature_values(idx)[:, 1].copy()
        state.update(idx, v, h_r, h_f, r_al)
        turned = np.abs(np.angle(np.exp(1j * (state.feature_values(idx)[:, 1] - phi_before))))
        flips += int(np.sum(turned > np.pi / 2))
        d = state.x - want[0]
        d[2], d[4::2] = np.angle(np.exp(1j * d[2])), np.angle(np.exp(1j * d[4::2]))
        np.testing.assert_allclose(d, 0.0, rtol=0, atol=1e-9)
        np.testing.assert_allclose(state.P, want[1], rtol=0, atol=1e-9)
    # Fusion (slam/fuse.py): a constraint between two lines with different anchors.
    a, b = np.array([1]), np.array([9])
    assert np.abs(line_anchors(state, a) - line_anchors(state, b)).max() > 1.0
    d = (state.feature_values(a) - state.feature_values(b)).reshape(1, 2)
    h = np.zeros((2, state.dim))
    h[:, state.offset(1) : state.offset(1) + 2] = np.eye(2)
    h[:, state.offset(9) : state.offset(9) + 2] = -np.eye(2)
    rf = np.array([np.diag([1e-4, 1e-6])])
    want = _explicit_anchored_update(state, h, -d.ravel(), rf[0])
    constrain_features(state, (a, b), -d, np.stack([np.eye(2)[None], -np.eye(2)[None]]), rf)
    dx = state.x - want[0]
    dx[2], dx[4::2] = np.angle(np.exp(1j * dx[2])), np.angle(np.exp(1j * dx[4::2]))
    np.testing.assert_allclose(dx, 0.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(state.P, want[1], rtol=0, atol=1e-9)
    assert aliases > 0 and flips > 0  # the premises: both paths were taken
