"""Data association: Mahalanobis distances, the χ² gate, nearest neighbour, JCBB.

Individual compatibility of observation i with feature j:
    v_ij = z_i ⊖ h(x̂_r, f̂_j)      (angles wrapped, lines aligned to the prediction's sign)
    S_ij = H_j P H_jᵀ + R_i        (H_j touches only the robot and feature j)
    D²_ij = v_ijᵀ S_ij⁻¹ v_ij      compatible when D²_ij < χ²_2(confidence)
Everything is vectorized over the m observations and n features.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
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
        return joint_compatibility_branch_and_bound(
            compat,
            state,
            config.confidence,
            new_confidence=config.new_feature_confidence,
            max_nodes=config.jcbb_max_nodes,
        )
    return nearest_neighbour(compat, threshold, new_threshold)


# -- joint compatibility ----------------------------------------------------------------------


@dataclass(frozen=True)
class JcbbSearch:
    """The outcome of the interpretation-tree search (before the NN fallback is applied).

    ``pairs`` are (observation, column) of the best jointly compatible hypothesis, ``d2`` its
    joint Mahalanobis distance, ``nodes`` the hypotheses tested, ``exhausted`` whether the node
    budget ran out before the search was complete (then ``pairs`` is only the best so far).
    """

    pairs: list[tuple[int, int]]
    d2: float
    nodes: int
    exhausted: bool
    #: With ``keep_ties``: every jointly compatible hypothesis with the best one's pairings.
    ties: list[list[tuple[int, int]]] = field(default_factory=list)


def joint_predicted_covariance(
    state: JointState, compat: Compatibility, columns: IntArray
) -> FloatArray:
    """H P Hᵀ (2k × 2k) for the features at ``columns`` of ``compat``, cross blocks included.

    The off-diagonal blocks H_a P H_bᵀ are what makes joint compatibility worth its cost: every
    prediction shares the robot's error, so the innovations of a correct hypothesis are
    correlated and a set of individually plausible but mutually inconsistent pairings is not.
    Uses the Jacobians ``compatibility`` computed (the one place they are evaluated).
    """
    cols = np.asarray(columns, dtype=int)
    k = cols.shape[0]
    idx = compat.feature_indices[cols]
    rows = np.concatenate([np.arange(3), (3 + 2 * idx[:, None] + np.arange(2)).ravel()]).astype(int)
    p_sub = state.P[np.ix_(rows, rows)]
    h = np.zeros((2 * k, 3 + 2 * k))
    h[:, :3] = compat.h_r[cols].reshape(2 * k, 3)
    for a in range(k):
        h[2 * a : 2 * a + 2, 3 + 2 * a : 5 + 2 * a] = compat.h_f[cols[a]]
    c = h @ p_sub @ h.T
    return np.asarray(0.5 * (c + c.T))


def _chol2_inverse(m: FloatArray) -> FloatArray | None:
    """L⁻¹ for the lower Cholesky factor L of a 2×2 matrix, None unless positive definite."""
    a = float(m[0, 0])
    if not a > 0.0:
        return None
    l00 = np.sqrt(a)
    l10 = float(m[1, 0]) / l00
    d = float(m[1, 1]) - l10 * l10
    if not d > 0.0:
        return None
    l11 = np.sqrt(d)
    return np.array([[1.0 / l00, 0.0], [-l10 / (l00 * l11), 1.0 / l11]])


def jcbb_search(
    compat: Compatibility,
    state: JointState,
    confidence: float,
    max_nodes: int = 5000,
    conditional: bool = True,
    groups: np.ndarray | None = None,
    keep_ties: bool = False,
) -> JcbbSearch:
    """Branch and bound over the interpretation tree of the individually compatible pairs.

    Each level is one observation (those with no individually compatible feature are skipped:
    they can only stay unpaired); its branches are its compatible, still unused features in
    increasing D², then the "unpaired" branch. A hypothesis with k pairings is kept only if its
    joint D² = νᵀ S⁻¹ ν < χ²(2k, confidence), with S = H P Hᵀ + R including the cross blocks.
    With S = L Lᵀ, the inverse factor L⁻¹ and the whitened innovation L⁻¹ν are grown by one
    2×2 Schur complement per pairing — O(k²) per node with plain matrix products, instead of
    a fresh O(k³) factorization. The best hypothesis has the most pairings, ties broken by the
    smaller joint D²; a subtree is cut as soon as it cannot reach the best hypothesis's
    pairings, and the "unpaired" branch is explored only while it can still exceed them.

    ``conditional``: each new pairing must also pass the individual χ²(2, confidence) gate
    *given the pairings already in the hypothesis* (its conditional D², the increment of the
    joint D²). The joint gate alone, at 2k degrees of freedom, has room for one wrong pairing
    among many right ones — and maximizing pairings then prefers it; once the others pin the
    robot, a wrong neighbour 0.3 m away is far outside its conditional gate.

    ``groups`` (m,) optionally labels each observation with the scan it came from, when the
    sightings of several scans are decided together: a feature is then used at most once per
    scan instead of once overall. ``keep_ties`` also explores and returns every hypothesis
    with as many pairings as the best (``ties``), so that a caller can keep only the pairings
    they all share.
    """
    m, _ = compat.shape
    gate = chi2_threshold(confidence, 2)
    ok = compat.d2 < gate
    levels = [i for i in range(m) if ok[i].any()]
    if not levels:
        return JcbbSearch([], 0.0, 0, False, [[]] if keep_ties else [])
    cand_cols = np.flatnonzero(ok.any(axis=0))
    c_full = joint_predicted_covariance(state, compat, cand_cols)
    block_of = {int(c): b for b, c in enumerate(cand_cols)}
    options: list[list[int]] = []
    for i in levels:
        cols = np.flatnonzero(ok[i])
        options.append([int(c) for c in cols[np.argsort(compat.d2[i, cols], kind="stable")]])
    thresholds = [chi2_threshold(confidence, 2 * k) for k in range(1, len(levels) + 1)]
    n_levels = len(levels)

    best_pairs: list[tuple[int, int]] = []
    best_d2 = np.inf
    ties: list[list[tuple[int, int]]] = []
    nodes = 0
    exhausted = False

    def recurse(
        level: int,
        pairs: list[tuple[int, int]],
        rows: list[int],
        used: set[object],
        l_inv: FloatArray,
        white: FloatArray,
        d2: float,
    ) -> None:
        nonlocal best_pairs, best_d2, nodes, exhausted, ties
        s = len(pairs)
        if exhausted or s + (n_levels - level) < len(best_pairs):
            return
        if level == n_levels:
            if keep_ties:
                if s > len(best_pairs) or not ties:
                    ties = []
                if s >= len(best_pairs):
                    ties.append(list(pairs))
            if s > len(best_pairs) or (s == len(best_pairs) and d2 < best_d2):
                best_pairs, best_d2 = list(pairs), d2
            return
        i = levels[level]
        for col in options[level]:
            key = col if groups is None else (int(groups[i]), col)
            if key in used:
                continue
            nodes += 1
            if nodes > max_nodes:
                exhausted = True
                return
            b = 2 * block_of[col]
            d_blk = c_full[b : b + 2, b : b + 2] + compat.observation_covariances[i, col]
            v = compat.innovations[i, col]
            if s:
                cb = l_inv @ c_full[rows, b : b + 2]  # L⁻¹ B, (2s, 2)
                l22_inv = _chol2_inverse(d_blk - cb.T @ cb)
                if l22_inv is None:
                    continue
                w_new = l22_inv @ (v - cb.T @ white)
            else:
                l22_inv = _chol2_inverse(d_blk)
                if l22_inv is None:
                    continue
                cb = np.zeros((0, 2))
                w_new = l22_inv @ v
            step_d2 = float(w_new @ w_new)
            d2_new = d2 + step_d2
            if d2_new >= thresholds[s] or (conditional and step_d2 >= gate):
                continue
            # [[L, 0], [Cᵀ, L22]]⁻¹ = [[L⁻¹, 0], [−L22⁻¹ Cᵀ L⁻¹, L22⁻¹]]
            inv_new = np.zeros((2 * s + 2, 2 * s + 2))
            inv_new[: 2 * s, : 2 * s] = l_inv
            inv_new[2 * s :, : 2 * s] = -(l22_inv @ cb.T) @ l_inv
            inv_new[2 * s :, 2 * s :] = l22_inv
            pairs.append((i, col))
            used.add(key)
            recurse(
                level + 1,
                pairs,
                [*rows, b, b + 1],
                used,
                inv_new,
                np.concatenate([white, w_new]),
                d2_new,
            )
            pairs.pop()
            used.discard(key)
            if exhausted:
                return
        # The unpaired branch, only if it can still beat the best hypothesis.
        if s + (n_levels - level - 1) > len(best_pairs) - (1 if keep_ties else 0):
            recurse(level + 1, pairs, rows, used, l_inv, white, d2)

    recurse(0, [], [], set(), np.zeros((0, 0)), np.zeros(0), 0.0)
    return JcbbSearch(
        sorted(best_pairs), float(best_d2) if best_pairs else 0.0, nodes, exhausted, ties
    )


def joint_compatibility_branch_and_bound(
    compat: Compatibility,
    state: JointState,
    confidence: float,
    *,
    new_confidence: float | None = None,
    max_nodes: int = 5000,
) -> Association:
    """JCBB (Neira & Tardós 2001): the largest jointly compatible set of pairings.

    Nearest neighbour judges each pairing alone, so a robot pose error comparable to the
    spacing of features makes it pair observations with the wrong neighbours; JCBB requires
    the whole hypothesis to be consistent with one robot pose (see :func:`jcbb_search`). When
    the search exceeds ``max_nodes`` hypotheses it falls back to nearest neighbour, whose cost
    is bounded. Result semantics are those of :func:`nearest_neighbour`: unpaired observations
    are new when outside every feature's ``new_confidence`` gate, ambiguous otherwise.
    """
    threshold = chi2_threshold(confidence, 2)
    new_threshold = chi2_threshold(new_confidence, 2) if new_confidence is not None else threshold
    m, n = compat.shape
    if m == 0 or n == 0:
        return nearest_neighbour(compat, threshold, new_threshold)
    search = jcbb_search(compat, state, confidence, max_nodes)
    if search.exhausted:
        return nearest_neighbour(compat, threshold, new_threshold)
    result = Association(pairs=list(search.pairs))
    paired = {i for i, _ in search.pairs}
    near = compat.d2 < new_threshold
    for i in range(m):
        if i not in paired:
            (result.ambiguous if near[i].any() else result.new).append(i)
    return result


def segment_gaps(state: JointState, feature_indices: IntArray, endpoints: FloatArray) -> FloatArray:
    """Distance along each line between observed segments and each feature's observed extent.

    ``endpoints`` (m, 2, 2) are the observed segments in the robot frame. Each is placed in
    the world with the current pose estimate and projected onto feature j's line; the gap is
    0 when the two intervals overlap. Features with no extent yet get gap 0. Returns (m, n).
    """
    idx = np.asarray(feature_indices, dtype=int)
    m, n = int(endpoints.shape[0]), int(idx.size)
    gaps = np.zeros((m, n))
    if m == 0 or n == 0:
        return gaps
    x, y, theta = state.pose
    c, s = np.cos(theta), np.sin(theta)
    world = endpoints @ np.array([[c, s], [-s, c]]) + np.array([x, y])  # (m, 2, 2)
    values = state.feature_values(idx)
    direction = np.column_stack([-np.sin(values[:, 1]), np.cos(values[:, 1])])  # (n, 2)
    t_obs = np.einsum("mkd,nd->mnk", world, direction)  # (m, n, 2)
    lo_obs, hi_obs = t_obs.min(axis=2), t_obs.max(axis=2)
    none = np.full((2, 2), np.nan)
    extents = np.array(
        [none if (e := state.features[int(j)].extent) is None else e for j in idx]
    )  # (n, 2, 2)
    t_f = np.einsum("nkd,nd->nk", extents, direction)  # (n, 2)
    known = np.isfinite(t_f).all(axis=1)
    lo_f = np.where(known, np.nanmin(np.where(known[:, None], t_f, 0.0), axis=1), -np.inf)
    hi_f = np.where(known, np.nanmax(np.where(known[:, None], t_f, 0.0), axis=1), np.inf)
    return np.maximum(0.0, np.maximum(lo_obs - hi_f[None], lo_f[None] - hi_obs))


def gate_by_extent(
    compat: Compatibility, state: JointState, endpoints: FloatArray, max_gap: float
) -> Compatibility:
    """Make pairs whose segment lies farther than ``max_gap`` from the feature's extent
    incompatible (D² = ∞), so they neither associate nor block a new feature."""
    if compat.d2.size == 0:
        return compat
    far = segment_gaps(state, compat.feature_indices, endpoints) > max_gap
    if not far.any():
        return compat
    return replace(compat, d2=np.where(far, np.inf, compat.d2))
