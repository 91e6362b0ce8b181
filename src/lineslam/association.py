"""Data association: Mahalanobis distances, the χ² gate, nearest neighbour.

Individual compatibility of observation i with feature j:
    v_ij = z_i ⊖ h(x̂_r, f̂_j)      (angles wrapped, lines aligned to the prediction's sign)
    S_ij = H_j P H_jᵀ + R_i        (H_j touches only the robot and feature j)
    D²_ij = v_ijᵀ S_ij⁻¹ v_ij      compatible when D²_ij < χ²_2(confidence)
Everything is vectorized over the m observations and n features.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.stats import chi2

from lineslam.features.base import FeatureKind, FloatArray, model_for
from lineslam.geometry import wrap_angle
from lineslam.state import JointState

if TYPE_CHECKING:
    from lineslam.config import AssociationConfig

IntArray = np.ndarray


@lru_cache(maxsize=64)
def chi2_threshold(confidence: float, dof: int = 2) -> float:
    """The gate: the χ² quantile with ``dof`` degrees of freedom (the lab's chi_thres)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return float(chi2.ppf(confidence, dof))


@dataclass(frozen=True)
class Compatibility:
    """Innovations, their covariances and Mahalanobis distances for all (obs, feature) pairs."""

    feature_indices: IntArray  # (n,) state indices of the candidate features
    innovations: FloatArray  # (m, n, 2)
    covariances: FloatArray  # (m, n, 2, 2)  S_ij
    observation_covariances: FloatArray  # (m, n, 2, 2)  R_i aligned to prediction j
    d2: FloatArray  # (m, n)
    h_r: FloatArray  # (n, 2, 3)
    h_f: FloatArray  # (n, 2, 2)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.d2.shape[0]), int(self.d2.shape[1]))


def predicted_covariances(
    state: JointState, feature_indices: IntArray, h_r: FloatArray, h_f: FloatArray
) -> FloatArray:
    """H_j P H_jᵀ for each feature j (n, 2, 2), from the robot, cross and feature blocks."""
    p_rr = state.P[:3, :3]
    p_rf = state.robot_feature_covariances(feature_indices)  # (n, 3, 2)
    p_ff = state.feature_covariances(feature_indices)  # (n, 2, 2)
    h_r_t = np.swapaxes(h_r, 1, 2)
    b = h_r @ p_rf @ np.swapaxes(h_f, 1, 2)
    return (h_r @ p_rr) @ h_r_t + b + np.swapaxes(b, 1, 2) + h_f @ p_ff @ np.swapaxes(h_f, 1, 2)


def mahalanobis2(v: FloatArray, s: FloatArray) -> FloatArray:
    """vᵀ S⁻¹ v for stacks of 2-vectors and 2×2 matrices (closed-form inverse)."""
    a, b, d = s[..., 0, 0], s[..., 0, 1], s[..., 1, 1]
    det = a * d - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (v[..., 0] ** 2 * d - 2.0 * v[..., 0] * v[..., 1] * b + v[..., 1] ** 2 * a) / det
    return np.where(det > 0.0, q, np.inf)


def compatibility(
    state: JointState,
    kind: FeatureKind,
    z: FloatArray,
    r: FloatArray,
    feature_indices: IntArray | None = None,
    linearization: Literal["current", "first"] = "current",
) -> Compatibility:
    """Individual compatibility of observations z (m, 2) of one kind with that kind's features.

    ``linearization`` says where the Jacobians H_r, H_f are evaluated: at the current feature
    estimates, or (``"first"``, the first-estimates Jacobian EKF) at each feature's first
    estimate, with the robot at its current estimate. Predictions and innovations always use
    the current estimate; S and everything downstream (gating, JCBB, the update) use these H.
    """
    if feature_indices is None:
        feature_indices = state.indices_of_kind(kind)
    idx = np.asarray(feature_indices, dtype=int)
    model = model_for(kind)
    m = np.asarray(z).reshape(-1, 2).shape[0]
    if idx.size == 0 or m == 0:
        n = int(idx.size)
        return Compatibility(
            idx,
            np.zeros((m, n, 2)),
            np.zeros((m, n, 2, 2)),
            np.zeros((m, n, 2, 2)),
            np.full((m, n), np.inf),
            np.zeros((n, 2, 3)),
            np.zeros((n, 2, 2)),
        )
    current = state.feature_values(idx)
    predicted, h_r, h_f = model.predict(state.pose, current)
    if linearization == "first":
        first = np.array([state.features[j].first_estimate for j in idx], dtype=float)
        _, h_r, h_f = model.predict(state.pose, _in_chart_of(kind, first, current))
    v, r_aligned = model.innovations(z, np.asarray(r, dtype=float), predicted)
    s = predicted_covariances(state, idx, h_r, h_f)[None] + r_aligned
    return Compatibility(idx, v, s, r_aligned, mahalanobis2(v, s), h_r, h_f)


def _in_chart_of(kind: FeatureKind, values: FloatArray, reference: FloatArray) -> FloatArray:
    """``values`` in the representation of ``reference`` (row by row), for Jacobians at them.

    A line has two representations, (ρ, φ) and (−ρ, φ + π); the state keeps ρ ≥ 0, so a line
    whose estimate crossed the world origin since its first estimate changed representation,
    and a Jacobian at the first estimate must be taken in the current one. Points have one.
    """
    if kind != FeatureKind.LINE:
        return values
    out = np.array(values, dtype=float)
    flip = np.abs(wrap_angle(out[:, 1] - reference[:, 1])) > np.pi / 2
    out[flip, 0] *= -1.0
    out[flip, 1] = wrap_angle(out[flip, 1] + np.pi)
    return out


@dataclass
class Association:
    """Result of association for one scan."""

    pairs: list[tuple[int, int]] = field(default_factory=list)  # (observation, column)
    new: list[int] = field(default_factory=list)  # compatible with no feature: new features
    ambiguous: list[int] = field(default_factory=list)  # compatible, but lost their feature


def nearest_neighbour(
    compat: Compatibility, threshold: float, new_threshold: float | None = None
) -> Association:
    """Gated nearest neighbour with one feature per observation and one observation per feature.

    Pairs are taken in increasing D², so when two observations want the same feature the closer
    one gets it; the other is reported ambiguous (not a new feature: that would duplicate it).
    An unpaired observation is new only if its D² to every feature is ≥ ``new_threshold``
    (default: ``threshold``); otherwise it is ambiguous.
    """
    new_threshold = threshold if new_threshold is None else new_threshold
    m, n = compat.shape
    result = Association()
    if m == 0:
        return result
    if n == 0:
        result.new = list(range(m))
        return result
    d2 = compat.d2
    gated = d2 < threshold
    obs_idx, feat_idx = np.nonzero(gated)
    order = np.argsort(d2[obs_idx, feat_idx], kind="stable")
    taken_obs: set[int] = set()
    taken_feat: set[int] = set()
    for k in order:
        i, j = int(obs_idx[k]), int(feat_idx[k])
        if i in taken_obs or j in taken_feat:
            continue
        taken_obs.add(i)
        taken_feat.add(j)
        result.pairs.append((i, j))
    result.pairs.sort()
    near = d2 < new_threshold
    for i in range(m):
        if i in taken_obs:
            continue
        (result.ambiguous if near[i].any() else result.new).append(i)
    return result


def associate(compat: Compatibility, state: JointState, config: AssociationConfig) -> Association:
    """The configured association method on one scan's individual compatibilities."""
    threshold = chi2_threshold(config.confidence, 2)
    new_threshold = chi2_threshold(config.new_feature_confidence, 2)
    if config.method == "jcbb":
        return joint_compatibility_branch_and_bound(compat, state, config.confidence)
    return nearest_neighbour(compat, threshold, new_threshold)


def joint_compatibility_branch_and_bound(
    compat: Compatibility, state: JointState, confidence: float
) -> Association:
    """JCBB (Neira & Tardós 2001)."""
    raise NotImplementedError("JCBB is not implemented yet")
