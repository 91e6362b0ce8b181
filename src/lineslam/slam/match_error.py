"""The scan match's own error as a common noise of the instant (``motion.match_error_share``).

Local-map scan matching registers each scan against a map of the recent scans. Its pose then
carries the match's error e_k against that map, which the next match undoes: the increment's
error is e_k − e_{k−1} + w_k (w_k: what the local map itself drifts), not independent from step
to step. The development logs show it (lag-1 autocorrelation of ICP's heading increment errors
−0.22…−0.34; over 16 / 64 steps the accumulated error is 0.24–0.54× the σ of summed Q).

Let the filter's robot state be the *matched* pose s_k = r_k ⊕ e_k (what the matcher holds) in
place of the true pose r_k. Then s_k = s_{k−1} ⊕ u_k with noise w_k alone, and every
observation of instant k sees the world from r_k, i.e. through the one e_k common to all of
them, white from instant to instant and independent of the state's error. With Q the step's
covariance, a share σ of it is the white part: Var(e_k − e_{k−1}) = 2 Σ_e = σ Q, Σ_w = (1 − σ) Q,
and the increments' lag-1 autocorrelation is −σ/2. So:

- predict with (1 − σ) Q;
- add H_r Σ_e H_rᵀ (dense over the instant's stacked observations) to S in every update of the
  instant: the gain P Hᵀ S⁻¹ and P ← P − K S Kᵀ stay exact, since e_k is not a state;
- gate with Σ_e added to the pose's covariance (the observations' marginal S), optionally;
- report the true pose's covariance as P_rr + Σ_e (conservative: it ignores what the instant's
  observations told about e_k).

Not modelled: new features are initialized from s_k without e_k's share, and the several
updates of one instant (main, confirmations, revisit) count e_k as independent of each other.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from lineslam.features.base import FloatArray
from lineslam.geometry import rotation
from lineslam.slam.state import POSE_DIM, JointState

#: Motion sources whose Q is a scan match's (slam/motion.py); odometry steps are independent.
MATCHED_SOURCES = frozenset({"icp", "scan_to_map"})


def split_match_error(
    q: FloatArray, source: str, share: float
) -> tuple[FloatArray, FloatArray | None]:
    """(the random-walk part (1 − share)·Q to predict with, the match error's Σ_e = share·Q/2
    in the increment's frame, or None when off or the step was not matched)."""
    if share <= 0.0 or source not in MATCHED_SOURCES:
        return q, None
    q = np.asarray(q, dtype=float)
    return (1.0 - share) * q, 0.5 * share * q


def match_error_in_world(pose: FloatArray, body: FloatArray | None) -> FloatArray | None:
    """Σ_e of :func:`split_match_error` (robot frame) in the world frame at ``pose``."""
    if body is None:
        return None
    g = np.eye(POSE_DIM)
    g[:2, :2] = rotation(float(pose[2]))
    return g @ body @ g.T


def true_pose_covariance(state: JointState) -> FloatArray:
    """The covariance of the true pose r = s ⊕ e: the state's pose block plus Σ_e."""
    cov = state.pose_covariance
    noise = state.instant_pose_noise
    return cov if noise is None else cov + noise


@contextmanager
def match_error_in_gate(state: JointState, enabled: bool) -> Iterator[None]:
    """Within the block, the pose's covariance block holds P_rr + Σ_e (association's gates:
    the observations' marginal innovation covariance); restored exactly on leaving it."""
    noise = state.instant_pose_noise
    if not enabled or noise is None:
        yield
        return
    block = state._P[:POSE_DIM, :POSE_DIM]
    kept = block.copy()
    block += noise
    try:
        yield
    finally:
        state._P[:POSE_DIM, :POSE_DIM] = kept
