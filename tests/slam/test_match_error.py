"""The scan match's own error as a noise common to an instant (slam/match_error.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.features.base import FeatureKind
from lineslam.jobs.runner import run_source_tracked
from lineslam.slam.match_error import (
    match_error_in_gate,
    match_error_in_world,
    split_match_error,
    true_pose_covariance,
)
from lineslam.slam.state import JointState
from lineslam.sources.recommended import recommended_config
from tests.conftest import dataset
from tests.slam.test_state import linear_case, random_spd

RNG = np.random.default_rng(5)


def dense_h(state: JointState, idx: np.ndarray, h_r: np.ndarray, h_f: np.ndarray) -> np.ndarray:
    h = np.zeros((2 * len(idx), state.dim))
    for i, j in enumerate(idx):
        h[2 * i : 2 * i + 2, :3] = h_r[i]
        o = state.offset(int(j))
        h[2 * i : 2 * i + 2, o : o + 2] = h_f[i]
    return h


def block_diag(r: np.ndarray) -> np.ndarray:
    out = np.zeros((2 * len(r), 2 * len(r)))
    for i, b in enumerate(r):
        out[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = b
    return out


def test_update_with_a_common_pose_noise_equals_a_temporary_state_marginalized() -> None:
    """The update with Σ_e in S is the textbook update of the state augmented by e (zero
    mean, covariance Σ_e, observed through H_r like the pose), with e then dropped."""
    state, idx, h_r, h_f, r, v = linear_case(3, RNG)
    noise = random_spd(3, RNG, 0.05)
    n = state.dim
    p0, x0 = state.copy().P.copy(), state.x.copy()
    h = dense_h(state, idx, h_r, h_f)
    h_aug = np.hstack([h, h[:, :3]])
    p_aug = np.zeros((n + 3, n + 3))
    p_aug[:n, :n], p_aug[n:, n:] = p0, noise
    s = h_aug @ p_aug @ h_aug.T + block_diag(r)
    k = p_aug @ h_aug.T @ np.linalg.inv(s)
    x_ref = (np.concatenate([x0, np.zeros(3)]) + k @ v.ravel())[:n]
    p_ref = ((np.eye(n + 3) - k @ h_aug) @ p_aug)[:n, :n]
    state.instant_pose_noise = noise
    report = state.update(idx, v, h_r, h_f, r)
    np.testing.assert_allclose(state.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(state.P, p_ref, atol=1e-10)
    assert report.nis == pytest.approx(float(v.ravel() @ np.linalg.solve(s, v.ravel())))
    # The common noise makes the update weaker than the observations' alone.
    s_plain = h @ p0 @ h.T + block_diag(r)
    p_plain = p0 - p0 @ h.T @ np.linalg.solve(s_plain, h @ p0)
    assert np.linalg.eigvalsh(state.P - p_plain).min() > -1e-12
    assert np.trace(state.pose_covariance) > np.trace(p_plain[:3, :3])


def test_without_noise_the_update_is_unchanged() -> None:
    a, idx, h_r, h_f, r, v = linear_case(3, np.random.default_rng(9))
    b = a.copy()
    b.instant_pose_noise = np.zeros((3, 3))
    a.update(idx, v, h_r, h_f, r)
    b.update(idx, v, h_r, h_f, r)
    np.testing.assert_allclose(a.P, b.P, atol=1e-15)
    np.testing.assert_allclose(a.x, b.x, atol=1e-15)


def test_split_keeps_the_step_variance_and_gives_the_lag_one_correlation() -> None:
    q = random_spd(3, RNG, 0.05)
    walk, body = split_match_error(q, "icp", 0.5)
    assert body is not None
    # Var(e_k − e_{k−1} + w_k) = 2 Σ_e + Σ_w = Q; Cov(u_k, u_{k+1}) = −Σ_e.
    np.testing.assert_allclose(2 * body + walk, q, atol=1e-15)
    sd = np.sqrt(np.diag(q))
    np.testing.assert_allclose(-np.diag(body) / sd**2, -0.25)
    # Simulated increments of that model have that autocorrelation (heading only).
    e = RNG.normal(0.0, np.sqrt(body[2, 2]), 40_001)
    w = RNG.normal(0.0, np.sqrt(walk[2, 2]), 40_000)
    u = e[1:] - e[:-1] + w
    assert np.corrcoef(u[1:], u[:-1])[0, 1] == pytest.approx(-0.25, abs=0.02)


@pytest.mark.parametrize(("source", "share"), [("odometry", 0.5), ("icp", 0.0)])
def test_split_is_off_for_odometry_steps_and_share_zero(source: str, share: float) -> None:
    q = random_spd(3, RNG)
    walk, body = split_match_error(q, source, share)
    assert body is None
    np.testing.assert_array_equal(walk, q)


def test_world_frame_noise_rotates_the_position_block() -> None:
    body = np.diag([4e-4, 1e-4, 1e-5])
    world = match_error_in_world(np.array([1.0, 2.0, np.pi / 2]), body)
    assert world is not None
    np.testing.assert_allclose(np.diag(world), [1e-4, 4e-4, 1e-5], atol=1e-18)
    assert match_error_in_world(np.zeros(3), None) is None


def test_gate_context_adds_the_noise_and_restores_p_exactly() -> None:
    state = JointState([0.0, 0.0, 0.1], covariance=random_spd(3, RNG))
    state.augment(np.array([[2.0, 0.3]]), np.array([np.eye(2) * 1e-3]), FeatureKind.LINE)
    before = state.P.copy()
    state.instant_pose_noise = random_spd(3, RNG, 0.02)
    with match_error_in_gate(state, True):
        np.testing.assert_allclose(state.pose_covariance, before[:3, :3] + state.instant_pose_noise)
    np.testing.assert_array_equal(state.P, before)
    with match_error_in_gate(state, False):
        np.testing.assert_array_equal(state.pose_covariance, before[:3, :3])
    np.testing.assert_allclose(
        true_pose_covariance(state), before[:3, :3] + state.instant_pose_noise
    )


def test_dead_reckoning_accumulates_only_the_random_walk(data_dir: Path) -> None:
    """Predict alone on a real log with ICP steps: P is linear in the Q's and the poses do not
    depend on them, so with share σ the reported covariance is (1 − σ)·P(σ = 0) + Σ_e."""
    path = dataset(data_dir, "radish/orebro-drift.clf")
    covs = {}
    for share in (0.0, 0.6):
        over = {
            "stage": "predict",
            "source": {"max_scans": 25},
            "motion": {"match_error_share": share},
        }
        cfg = load_config(None, over, base=recommended_config("carmen", path))
        result, _ = run_source_tracked(path, "carmen", cfg)
        covs[share] = (result.poses, result.covariances)
    np.testing.assert_array_equal(covs[0.0][0], covs[0.6][0])
    p0, p6 = covs[0.0][1][-1], covs[0.6][1][-1]
    extra = p6 - 0.4 * p0  # Σ_e of the last step: share·Q/2, positive definite and small
    assert np.linalg.eigvalsh(extra).min() > 0.0
    assert np.trace(extra) < 0.5 * np.trace(p0)
