"""Data association: Mahalanobis distances, the χ² gate, nearest neighbour, JCBB.

Individual compatibility of observation i with feature j:
    v_ij = z_i ⊖ h(x̂_r, f̂_j)      (angles wrapped, lines aligned to the prediction's sign)
    S_ij = H_j P H_jᵀ + R_i        (H_j touches only the robot and feature j)
    D²_ij = v_ijᵀ S_ij⁻¹ v_ij      compatible when D²_ij < χ²_2(confidence)
Everything is vectorized over the m observations and n features.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import chi2

from lineslam.arrays import FloatArray
from lineslam.features import FeatureKind, model_for
from lineslam.geometry import segment_gaps as line_segment_gaps
from lineslam.geometry import stacked_segments, wrap_angle
from lineslam.records import LineObservations, PointObservations
from lineslam.slam.state import (
    MEASUREMENT_LINEARIZATION,
    JointState,
    Linearization,
    feature_trace_bounds,
    first_estimates_augmentation_jacobian,
    line_anchors,
)

if TYPE_CHECKING:
    from lineslam.config import AssociationConfig, Config

IntArray = np.ndarray


@lru_cache(maxsize=64)
def chi2_threshold(confidence: float, dof: int = 2) -> float:
    """The gate: the χ² quantile with ``dof`` degrees of freedom (the lab's chi_thres)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return float(chi2.ppf(confidence, dof))


@dataclass(frozen=True)
class Compatibility:
    """Innovations, their covariances and Mahalanobis distances for all (obs, feature) pairs.

    ``held`` (``compatibility(..., held_only=True)``): None, or the columns (increasing) whose
    terms were computed, the others having been proved out of every gate (D² = ∞). The five
    term arrays then hold those k columns only, in that order (k in place of n below): read a
    pair's terms at :meth:`slots`, or take :meth:`whole`. ``d2`` always has every column.
    """

    feature_indices: IntArray  # (n,) state indices of the candidate features
    innovations: FloatArray  # (m, n, 2)
    covariances: FloatArray  # (m, n, 2, 2)  S_ij
    observation_covariances: FloatArray  # (m, n, 2, 2)  R_i aligned to prediction j
    d2: FloatArray  # (m, n)
    h_r: FloatArray  # (n, 2, 3)
    h_f: FloatArray  # (n, 2, 2)
    held: IntArray | None = None  # (k,) the columns the five term arrays hold; None: all

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.d2.shape[0]), int(self.d2.shape[1]))

    def slots(self, cols: IntArray) -> IntArray:
        """Where columns ``cols`` sit in the term arrays (``cols`` itself when all are held).

        Raises ValueError for a column not held (its terms were never computed)."""
        if self.held is None:
            return cols
        at = np.searchsorted(self.held, cols)
        if at.size and (at.max() >= self.held.size or (self.held[at] != cols).any()):
            raise ValueError("a column whose terms were not computed (its D² is ∞)")
        return at

    def whole(self) -> Compatibility:
        """This compatibility with the term arrays of every column: NaN where not held."""
        held = self.held
        if held is None:
            return self
        m, n = self.shape
        out = Compatibility(
            self.feature_indices,
            np.full((m, n, 2), np.nan),
            np.full((m, n, 2, 2), np.nan),
            np.full((m, n, 2, 2), np.nan),
            self.d2,
            np.full((n, 2, 3), np.nan),
            np.full((n, 2, 2), np.nan),
        )
        out.innovations[:, held] = self.innovations
        out.covariances[:, held] = self.covariances
        out.observation_covariances[:, held] = self.observation_covariances
        out.h_r[held] = self.h_r
        out.h_f[held] = self.h_f
        return out


def predicted_covariances(
    state: JointState, feature_indices: IntArray, h_r: FloatArray, h_f: FloatArray
) -> FloatArray:
    """H_j P H_jᵀ for each feature j (n, 2, 2), from the robot, cross and feature blocks.

    With H_j = [H_r,j  H_f,j] (2 × 5) and P_j the joint 5 × 5 covariance of the robot and
    feature j: two batched products, one gather of P.
    """
    h = np.concatenate([h_r, h_f], axis=2)  # (n, 2, 5)
    return np.asarray(h @ state.robot_feature_blocks(feature_indices) @ np.swapaxes(h, 1, 2))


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
    linearization: Linearization | None = None,
    judged_below: float | None = None,
    gate_at_current: bool = False,
    held_only: bool = False,
) -> Compatibility:
    """Individual compatibility of observations z (m, 2) of one kind with that kind's features.

    ``linearization`` says where the Jacobians H_r, H_f are evaluated: at the current
    estimates, or (``"first"``, the first-estimates Jacobian EKF) at each feature's first
    estimate with the robot at ``state.linearization_pose`` (the step's propagated pose in a
    first-estimates state, else the current pose); ``"constrained"`` (the
    observability-constrained EKF): at the current estimates, then projected onto H N = 0
    (:func:`constrained_jacobians`); ``"robot_constrained"``: H_f at the current feature
    estimates with the robot at ``state.linearization_pose`` and H_r the one that then keeps
    H N = 0 (:func:`robot_jacobians_keeping_null_space`); None: the state's own rule
    (``state.linearization``), so that every update of a step — confirmations, revisits —
    linearizes alike. Predictions and innovations always use the current estimate; S and
    everything downstream (gating, JCBB, the update) use these H.

    ``judged_below``: a caller whose every gate on D² is at most this may let features that
    provably have D² ≥ it for every observation skip S (their D² is ∞, their S NaN): the
    gather of P's blocks and the products are then made only for the rest (same bits).
    ``held_only``: the terms of those are then not spread over every column either
    (``Compatibility.held``; for callers that read pairs through ``slots``).

    ``gate_at_current`` (``ekf.gate_jacobians: current``): S and D² from the current-estimate
    Jacobians, the innovation's own linearization, while H_r, H_f (the update's) follow
    ``linearization``: the test asks whether z fits the estimate, the update must not gain
    information along N.
    """
    every_feature = False
    if feature_indices is None:
        feature_indices = state.indices_of_kind(kind)
        every_feature = len(feature_indices) == state.n_features  # then idx is 0, 1, …, n − 1
    idx = np.asarray(feature_indices, dtype=int)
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
    if linearization is None:
        linearization = state.linearization
    current = state.feature_values(None if every_feature else idx)  # a copy, not a gather
    r = np.asarray(r, dtype=float)
    if judged_below is not None and kind == FeatureKind.LINE and idx.size >= _JUDGED_FROM:
        cols = _possible_lines(state, idx, z, r, current, judged_below)
        if cols.size < idx.size:
            held = _some_columns(
                state, kind, idx, z, r, current, linearization, cols, gate_at_current
            )
            return held if held_only else held.whole()
    return _all_columns(state, kind, idx, z, r, current, linearization, gate_at_current)


def _all_columns(
    state: JointState,
    kind: FeatureKind,
    idx: IntArray,
    z: FloatArray,
    r: FloatArray,
    current: FloatArray,
    linearization: Linearization,
    gate_at_current: bool = False,
) -> Compatibility:
    """:func:`compatibility` of features ``idx`` (current values ``current``), all computed."""
    model = model_for(kind)
    predicted, h_r, h_f = model.predict(state.pose, current)
    h_r_now, h_f_now = h_r, h_f
    if linearization != "current":
        first = np.array([state.features[j].first_estimate for j in idx], dtype=float)
        first = _in_chart_of(kind, first, current)
        at = state.linearization_pose
        if linearization == "first":
            _, h_r, h_f = model.predict(at, first)
            if state.anchored_lines and kind == FeatureKind.LINE:
                anchors = line_anchors(state, idx)
                h_f = anchored_first_estimate_jacobians(anchors, first, current, h_f)
        elif linearization == "constrained":
            h_r, h_f = constrained_jacobians(kind, at, first, h_r, h_f)
        else:
            _, _, h_f = model.predict(at, current)
            h_r = robot_jacobians_keeping_null_space(kind, at, first, h_f)
    if gate_at_current:
        h_r_gate, h_f_gate = h_r_now, h_f_now
    else:
        h_r_gate, h_f_gate = h_r, h_f
    hph = predicted_covariances(state, idx, h_r_gate, h_f_gate)
    v, r_aligned = model.innovations(z, r, predicted)
    s = hph[None] + r_aligned
    return Compatibility(idx, v, s, r_aligned, mahalanobis2(v, s), h_r, h_f)


def anchored_first_estimate_jacobians(
    anchors: FloatArray, first: FloatArray, current: FloatArray, h_f: FloatArray
) -> FloatArray:
    """H_f (n, 2, 2) of lines in the anchored chart (state.anchor_correction) at their first
    estimates, as the global chart's at the current estimate sees it: ∂h/∂(ρ_a, φ) at
    (ρ_a⁰, φ⁰) with the robot at the linearization pose, times ∂(ρ_a, φ)/∂(ρ, φ) at the
    current φ. Only the lever arm changes: −r·t(φ⁰) (global) becomes (a − r)·t(φ⁰) −
    a·t(φ), so a first estimate's φ error Δφ costs |Δφ|·|r − a| (the robot's distance from
    the anchor), not |Δφ|·|r| (from the world origin)."""
    out = np.array(h_f, dtype=float)
    t_first = np.column_stack([-np.sin(first[:, 1]), np.cos(first[:, 1])])
    t_now = np.column_stack([-np.sin(current[:, 1]), np.cos(current[:, 1])])
    out[:, 0, 1] += np.einsum("ij,ij->i", anchors, t_first - t_now)
    return out


def _some_columns(
    state: JointState,
    kind: FeatureKind,
    idx: IntArray,
    z: FloatArray,
    r: FloatArray,
    current: FloatArray,
    linearization: Linearization,
    cols: IntArray,
    gate_at_current: bool = False,
) -> Compatibility:
    """:func:`compatibility` computed for columns ``cols`` only (elementwise and per-feature
    work: the same bits as all columns), held as such (``Compatibility.held``); the others'
    D² is ∞."""
    m, n = int(np.asarray(z).reshape(-1, 2).shape[0]), int(idx.size)
    d2 = np.empty((m, n))
    d2.fill(np.inf)
    held = np.asarray(cols, dtype=np.intp)
    if held.size == 0:
        return Compatibility(
            idx,
            np.zeros((m, 0, 2)),
            np.zeros((m, 0, 2, 2)),
            np.zeros((m, 0, 2, 2)),
            d2,
            np.zeros((0, 2, 3)),
            np.zeros((0, 2, 2)),
            held,
        )
    some = _all_columns(state, kind, idx[held], z, r, current[held], linearization, gate_at_current)
    d2[:, held] = some.d2
    return Compatibility(
        idx,
        some.innovations,
        some.covariances,
        some.observation_covariances,
        d2,
        some.h_r,
        some.h_f,
        held,
    )


#: Slack on the exclusion bound, far above the rounding of its few operations.
_BOUND_SLACK = 2.0
#: Below this many candidate features (P within a few MB, caches warm) the bound costs more
#: than the work it saves (measured: 7 % slower at 300 features warm, 13 % faster at 400 cold).
_JUDGED_FROM = 384


def _possible_lines(
    state: JointState,
    idx: IntArray,
    z: FloatArray,
    r: FloatArray,
    current: FloatArray,
    judged_below: float,
) -> IntArray:
    """Columns of lines whose D² may lie under ``judged_below`` for some observation.

    D² = vᵀ S⁻¹ v ≥ |v|² / λ_max(S). Whatever the alignment, |v_ρ| = |±ρ_z − ρ̂| ≥
    | |ρ_z| − |ρ̂| | and |v_φ| = min(d, π − d) with d = (φ_z − φ + θ) mod π. And λ_max(S) ≤
    tr S ≤ ‖H_j‖²_F λ_max(P_j) + tr R_i ≤ ‖H_j‖²_F (tr P_rr + tr P_jj) + tr R_i, P_j the
    5 × 5 joint covariance of the robot and feature j. For a line ‖H_j‖²_F = 4 + (x sin φ −
    y cos φ)² ≤ 4 + x² + y² (at any linearization point), the aligned R_i keeps R_i's
    diagonal, and tr P_jj comes from the state's bounds: neither a block of P, a Jacobian
    nor an innovation is computed for the bound. A column is excluded only when |v|²'s bound
    exceeds slack × ``judged_below`` × tr S's for every observation (NaN never excludes)."""
    x, y, theta = state.pose.tolist()
    rho_hat = current[:, 0] - x * np.cos(current[:, 1]) - y * np.sin(current[:, 1])
    # ‖H_j‖ is that of the Jacobians' robot position (the step's propagated pose in a
    # first-estimates state): the larger of the two bounds holds for either.
    at = state.linearization_pose
    x_h, y_h = max((x, y), (float(at[0]), float(at[1])), key=lambda p: p[0] ** 2 + p[1] ** 2)
    lever_term = 4.0 + x_h * x_h + y_h * y_h
    if state.anchored_lines:  # |(a − r)·t(φ⁰) − a·t(φ)| ≤ |r| + 2|a| (the anchored FEJ lever)
        lever_term = 4.0 + np.square(
            np.hypot(x_h, y_h) + 2.0 * np.hypot(*line_anchors(state, idx).T)
        )
    p_rr = state.pose_covariance
    trace_rr = p_rr[0, 0] + p_rr[1, 1] + p_rr[2, 2]  # np.trace's sum, without its dispatch
    tr_s = lever_term * (trace_rr + feature_trace_bounds(state, idx))
    tr_s = (r[:, 0, 0] + r[:, 1, 1])[:, None] + tr_s  # (m, n)
    tr_s *= _BOUND_SLACK * judged_below
    z = np.asarray(z, dtype=float).reshape(-1, 2)
    # Broadcasting, not ufunc.outer, and no np.mod (≈ 20 ns an element): the distance of the
    # angle difference from the nearest multiple of π, min(d mod π, π − d mod π), is
    # |d − π·rint(d/π)|, to within rounding far below the slack.
    gap = np.abs(z[:, 0])[:, None] - np.abs(rho_hat)
    gap *= gap
    turn = z[:, 1][:, None] - (current[:, 1] - theta)
    nearest = turn / np.pi
    np.rint(nearest, out=nearest)
    nearest *= np.pi
    turn -= nearest
    turn *= turn
    gap += turn
    excluded = (gap > tr_s).all(axis=0)
    return (~excluded).nonzero()[0]


def constrained_jacobians(
    kind: FeatureKind,
    linearization_pose: FloatArray,
    first: FloatArray,
    h_r: FloatArray,
    h_f: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """The Jacobians (n, 2, 3), (n, 2, 2) nearest (Frobenius) to ``h_r``, ``h_f`` that keep
    the unobservable directions (Huang, Mourikis & Roumeliotis 2010, the OC-EKF): with N_j
    (5 × 3) the robot's and feature j's rows of N — the robot's at ``linearization_pose``,
    the feature's G_r N_r at its first estimate ``first`` (the rows its augmentation carried
    over) — H*_j = H_j (I − N_j (N_jᵀ N_j)⁻¹ N_jᵀ), so that H*_j N_j = 0."""
    x, y = float(linearization_pose[0]), float(linearization_pose[1])
    n_r = np.array([[1.0, 0.0, -y], [0.0, 1.0, x], [0.0, 0.0, 1.0]])
    g_r = first_estimates_augmentation_jacobian(kind, linearization_pose, first)
    n_f = (g_r @ n_r).reshape(-1, 2, 3)
    null = np.concatenate([np.broadcast_to(n_r, (n_f.shape[0], 3, 3)), n_f], axis=1)  # (n,5,3)
    h = np.concatenate([h_r, h_f], axis=2)  # (n, 2, 5)
    nt = np.swapaxes(null, 1, 2)
    h = h - (h @ null) @ np.linalg.solve(nt @ null, nt)
    return np.ascontiguousarray(h[:, :, :3]), np.ascontiguousarray(h[:, :, 3:])


def robot_jacobians_keeping_null_space(
    kind: FeatureKind, linearization_pose: FloatArray, first: FloatArray, h_f: FloatArray
) -> FloatArray:
    """H_r (n, 2, 3) with H_r N_r + H_f N_f = 0 for the given H_f (n, 2, 2): N_r (3 × 3,
    the robot's rows of N at ``linearization_pose``) is invertible, so H_r = −H_f N_f N_r⁻¹,
    N_f = G_r N_r the features' rows at their first estimates ``first``. For a line this is
    [[−cos φ_f, −sin φ_f, L_f − L], [0, 0, −1]] with L, L_f the lever arm x sin φ − y cos φ
    at the current and the first φ; for a point [−H_f, H_f J (p* − p_f)]."""
    g_r = first_estimates_augmentation_jacobian(kind, linearization_pose, first)
    g_r = g_r.reshape(-1, 2, 3)  # N_f N_r⁻¹ = G_r N_r N_r⁻¹ = G_r
    return np.asarray(-(h_f @ g_r), dtype=float)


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
    obs_idx, feat_idx = gated.nonzero()  # the methods: no Python-level wrapper a call
    order = d2[obs_idx, feat_idx].argsort(kind="stable")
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
    near_new = gated if new_threshold == threshold else d2 < new_threshold
    near: list[bool] = np.any(near_new, axis=1).tolist()  # one call, not m
    for i in range(m):
        if i in taken_obs:
            continue
        (result.ambiguous if near[i] else result.new).append(i)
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
    #: The joint D² of each of ``ties``.
    tie_d2: list[float] = field(default_factory=list)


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
    p_sub = state.robot_and_features_covariance(idx)
    h = np.zeros((2 * k, 3 + 2 * k))
    at = compat.slots(cols)
    h[:, :3] = compat.h_r[at].reshape(2 * k, 3)
    for a in range(k):
        h[2 * a : 2 * a + 2, 3 + 2 * a : 5 + 2 * a] = compat.h_f[at[a]]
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
    unpaired_cost: float | None = None,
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
    scan instead of once overall. ``keep_ties`` also explores every hypothesis with as many
    pairings as the best (the smallest joint D² among them wins, not the first found) and
    returns them all (``ties``), so that a caller can keep only the pairings they share.

    ``unpaired_cost`` c: the best hypothesis is instead the one of least joint D² + c × its
    unpaired sightings (of those with a compatible feature), the jointly compatible ones only:
    a sighting left unpaired is charged a fixed new-landmark (clutter) cost, as in a
    likelihood ratio of hypotheses (−2 log), instead of "most pairings first". A row of evenly
    spaced landmarks one of whose ends is not mapped is the case: shifted by one place it
    pairs one sighting more, at the price of a pose that the prior and the sightings fit worse.
    ``keep_ties`` is not used with it.
    """
    compat = compat.whole()  # the tree reads the terms of any column
    m, _ = compat.shape
    gate = chi2_threshold(confidence, 2)
    ok = compat.d2 < gate
    levels = [i for i in range(m) if ok[i].any()]
    if not levels:
        return JcbbSearch([], 0.0, 0, False, [[]] if keep_ties else [], [0.0] if keep_ties else [])
    if unpaired_cost is not None:
        keep_ties = False
    cand_cols = np.flatnonzero(ok.any(axis=0))
    options: list[list[int]] = []
    for i in levels:
        cols = np.flatnonzero(ok[i])
        options.append([int(c) for c in cols[np.argsort(compat.d2[i, cols], kind="stable")]])
    tree = _InterpretationTree(
        compat,
        joint_predicted_covariance(state, compat, cand_cols),
        {int(c): b for b, c in enumerate(cand_cols)},
        levels,
        options,
        [chi2_threshold(confidence, 2 * k) for k in range(1, len(levels) + 1)],
        gate if conditional else None,
        max_nodes,
        groups,
        keep_ties,
        unpaired_cost,
    )
    tree.recurse(0, [], [], set(), np.zeros((0, 0)), np.zeros(0), 0.0)
    best = tree.best_pairs
    return JcbbSearch(
        sorted(best),
        float(tree.best_d2) if best else 0.0,
        tree.nodes,
        tree.exhausted,
        tree.ties,
        tree.tie_d2,
    )


class _InterpretationTree:
    """The depth-first search of :func:`jcbb_search`, with its best hypothesis so far."""

    def __init__(
        self,
        compat: Compatibility,
        c_full: FloatArray,
        block_of: dict[int, int],
        levels: list[int],
        options: list[list[int]],
        thresholds: list[float],
        conditional_gate: float | None,
        max_nodes: int,
        groups: np.ndarray | None = None,
        keep_ties: bool = False,
        unpaired_cost: float | None = None,
    ) -> None:
        self.compat = compat
        self.c_full = c_full  # H P Hᵀ of the candidate features, cross blocks included
        self.block_of = block_of  # column → its block in c_full
        self.levels = levels  # the observations with an individually compatible feature
        self.options = options  # per level: its compatible columns in increasing D²
        self.thresholds = thresholds  # joint gate for 1, 2, … pairings
        self.conditional_gate = conditional_gate
        self.max_nodes = max_nodes
        self.best_pairs: list[tuple[int, int]] = []
        self.best_d2 = np.inf
        self.nodes = 0
        self.exhausted = False
        self.groups = groups  # scan of each observation (a feature is used once per scan)
        self.keep_ties = keep_ties
        self.ties: list[list[tuple[int, int]]] = []
        self.tie_d2: list[float] = []
        self.unpaired_cost = unpaired_cost
        # With unpaired_cost: the best's score; the empty hypothesis (all unpaired) to beat.
        self.best_score = np.inf if unpaired_cost is None else unpaired_cost * len(levels)

    def _key(self, level: int, col: int) -> object:
        """What ``used`` holds for pairing this level's observation with ``col``."""
        return col if self.groups is None else (int(self.groups[self.levels[level]]), col)

    def recurse(
        self,
        level: int,
        pairs: list[tuple[int, int]],
        rows: list[int],
        used: set[object],
        l_inv: FloatArray,
        white: FloatArray,
        d2: float,
    ) -> None:
        if self.unpaired_cost is not None:
            self._recurse_scored(level, pairs, rows, used, l_inv, white, d2)
            return
        s = len(pairs)
        n_levels = len(self.levels)
        if self.exhausted or s + (n_levels - level) < len(self.best_pairs):
            return
        if level == n_levels:
            self._leaf(pairs, d2)
            return
        self._pair_each_option(level, pairs, rows, used, l_inv, white, d2)
        if self.exhausted:
            return
        # The unpaired branch, only if it can still beat the best hypothesis.
        if s + (n_levels - level - 1) > len(self.best_pairs) - (1 if self.keep_ties else 0):
            self.recurse(level + 1, pairs, rows, used, l_inv, white, d2)

    def _leaf(self, pairs: list[tuple[int, int]], d2: float) -> None:
        """A complete hypothesis: the best so far if it pairs more, or as many at a smaller
        D²; with ``keep_ties`` also kept among the ties."""
        s = len(pairs)
        if self.keep_ties:
            if s > len(self.best_pairs):
                self.ties, self.tie_d2 = [], []
            if s >= len(self.best_pairs):
                self.ties.append(list(pairs))
                self.tie_d2.append(d2)
        if s > len(self.best_pairs) or (s == len(self.best_pairs) and d2 < self.best_d2):
            self.best_pairs, self.best_d2 = list(pairs), d2

    def _recurse_scored(
        self,
        level: int,
        pairs: list[tuple[int, int]],
        rows: list[int],
        used: set[object],
        l_inv: FloatArray,
        white: FloatArray,
        d2: float,
    ) -> None:
        """:meth:`recurse` for ``unpaired_cost``: least D² + cost × unpaired, cut as soon as
        the partial score (which only grows) reaches the best's."""
        cost = float(self.unpaired_cost or 0.0)
        score = d2 + cost * (level - len(pairs))
        if self.exhausted or score >= self.best_score:
            return
        if level == len(self.levels):
            self.best_pairs, self.best_d2, self.best_score = list(pairs), d2, score
            return
        self._pair_each_option(level, pairs, rows, used, l_inv, white, d2)
        if self.exhausted:
            return
        if score + cost < self.best_score:
            self.recurse(level + 1, pairs, rows, used, l_inv, white, d2)

    def _pair_each_option(
        self,
        level: int,
        pairs: list[tuple[int, int]],
        rows: list[int],
        used: set[object],
        l_inv: FloatArray,
        white: FloatArray,
        d2: float,
    ) -> None:
        """Descend through every still-free candidate of this level's observation, until the
        node budget runs out (``exhausted``)."""
        for col in self.options[level]:
            if self._key(level, col) in used:
                continue
            self.nodes += 1
            if self.nodes > self.max_nodes:
                self.exhausted = True
                return
            self._pair(level, col, pairs, rows, used, l_inv, white, d2)
            if self.exhausted:
                return

    def _pair(
        self,
        level: int,
        col: int,
        pairs: list[tuple[int, int]],
        rows: list[int],
        used: set[object],
        l_inv: FloatArray,
        white: FloatArray,
        d2: float,
    ) -> None:
        """The branch pairing this level's observation with column ``col``, if jointly (and
        conditionally) compatible with the pairings so far."""
        i = self.levels[level]
        s = len(pairs)
        b = 2 * self.block_of[col]
        d_blk = self.c_full[b : b + 2, b : b + 2] + self.compat.observation_covariances[i, col]
        v = self.compat.innovations[i, col]
        if s:
            cb = l_inv @ self.c_full[rows, b : b + 2]  # L⁻¹ B, (2s, 2)
            l22_inv = _chol2_inverse(d_blk - cb.T @ cb)
            if l22_inv is None:
                return
            w_new = l22_inv @ (v - cb.T @ white)
        else:
            l22_inv = _chol2_inverse(d_blk)
            if l22_inv is None:
                return
            cb = np.zeros((0, 2))
            w_new = l22_inv @ v
        step_d2 = float(w_new @ w_new)
        d2_new = d2 + step_d2
        gate = self.conditional_gate
        if d2_new >= self.thresholds[s] or (gate is not None and step_d2 >= gate):
            return
        # [[L, 0], [Cᵀ, L22]]⁻¹ = [[L⁻¹, 0], [−L22⁻¹ Cᵀ L⁻¹, L22⁻¹]]
        inv_new = np.zeros((2 * s + 2, 2 * s + 2))
        inv_new[: 2 * s, : 2 * s] = l_inv
        inv_new[2 * s :, : 2 * s] = -(l22_inv @ cb.T) @ l_inv
        inv_new[2 * s :, 2 * s :] = l22_inv
        pairs.append((i, col))
        key = self._key(level, col)
        used.add(key)
        white_new = np.concatenate([white, w_new])
        self.recurse(level + 1, pairs, [*rows, b, b + 1], used, inv_new, white_new, d2_new)
        pairs.pop()
        used.discard(key)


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
    near: list[bool] = np.any(compat.d2 < new_threshold, axis=1).tolist()
    for i in range(m):
        if i not in paired:
            (result.ambiguous if near[i] else result.new).append(i)
    return result


def segment_gaps(state: JointState, feature_indices: IntArray, endpoints: FloatArray) -> FloatArray:
    """Distance along each line between observed segments and each feature's observed extent.

    ``endpoints`` (m, 2, 2) are the observed segments in the robot frame. Each is placed in
    the world with the current pose estimate and measured against feature j's extent by
    :func:`lineslam.geometry.segment_gaps` (the lab's lineDist). Features with no extent yet
    get gap 0. Returns (m, n).
    """
    idx = np.asarray(feature_indices, dtype=int)
    m, n = int(endpoints.shape[0]), int(idx.size)
    if m == 0 or n == 0:
        return np.zeros((m, n))
    x, y, theta = state.pose
    c, s = np.cos(theta), np.sin(theta)
    world = endpoints @ np.array([[c, s], [-s, c]]) + np.array([x, y])  # (m, 2, 2)
    features = state.features
    extents = stacked_segments([features[j].extent for j in idx.tolist()])  # (n, 2, 2)
    return line_segment_gaps(world, state.feature_values(idx), extents)


def gate_by_extent(
    compat: Compatibility,
    state: JointState,
    endpoints: FloatArray,
    max_gap: float,
    judged_below: float | None = None,
) -> Compatibility:
    """Make pairs whose segment lies farther than ``max_gap`` from the feature's extent
    incompatible (D² = ∞), so they neither associate nor block a new feature.

    ``judged_below``: only features with some D² under it are measured (the others are left
    as they are: a caller whose every gate is at most this cannot tell them from ∞)."""
    if compat.d2.size == 0:
        return compat
    if judged_below is None:
        far = segment_gaps(state, compat.feature_indices, endpoints) > max_gap
    else:
        cols = np.flatnonzero((compat.d2 < judged_below).any(axis=0))
        far = np.zeros(compat.d2.shape, dtype=bool)
        if cols.size:
            far[:, cols] = segment_gaps(state, compat.feature_indices[cols], endpoints) > max_gap
    if not far.any():
        return compat
    return replace(compat, d2=np.where(far, np.inf, compat.d2))


# -- one step's association -------------------------------------------------------------------


def sub_compatibility(compat: Compatibility, rows: np.ndarray, cols: np.ndarray) -> Compatibility:
    """The compatibility of a subset of observations (rows) and candidate features (cols)."""
    compat = compat.whole()
    return Compatibility(
        compat.feature_indices[cols],
        compat.innovations[np.ix_(rows, cols)],
        compat.covariances[np.ix_(rows, cols)],
        compat.observation_covariances[np.ix_(rows, cols)],
        compat.d2[np.ix_(rows, cols)],
        compat.h_r[cols],
        compat.h_f[cols],
    )


def known_association(
    compat: Compatibility,
    ids: np.ndarray,
    state: JointState,
    landmark_feature: Mapping[int, int],
    config: AssociationConfig,
) -> Association:
    """Pair observations with id ≥ 0 with the feature made from that id; new ids are new.

    ``landmark_feature`` maps landmark ids to the ids of the features made from them.
    Observations with id −1 are associated by the configured method among the features
    no known id claimed. ``known_outlier_confidence`` optionally rejects known pairings
    with an implausible D² (they are reported ambiguous: neither updated nor augmented).
    """
    column = {int(j): c for c, j in enumerate(compat.feature_indices)}
    outlier = (
        None
        if config.known_outlier_confidence is None
        else chi2_threshold(config.known_outlier_confidence, 2)
    )
    result = Association()
    claimed: set[int] = set()
    seen_new: set[int] = set()
    unknown: list[int] = []
    for i, lid in enumerate(int(v) for v in ids):
        if lid < 0:
            unknown.append(i)
            continue
        fid = landmark_feature.get(lid)
        if fid is None:
            # New landmark; a second sighting of it in the same instant waits a step.
            (result.ambiguous if lid in seen_new else result.new).append(i)
            seen_new.add(lid)
            continue
        col = column[state.index_of(fid)]
        if col in claimed or (outlier is not None and compat.d2[i, col] >= outlier):
            result.ambiguous.append(i)
            continue
        claimed.add(col)
        result.pairs.append((i, col))
    if unknown:
        cols = np.array([c for c in range(compat.shape[1]) if c not in claimed], dtype=int)
        sub = sub_compatibility(compat, np.array(unknown, dtype=int), cols)
        inner = associate(sub, state, config)
        result.pairs += [(unknown[i], int(cols[c])) for i, c in inner.pairs]
        result.new += [unknown[i] for i in inner.new]
        result.ambiguous += [unknown[i] for i in inner.ambiguous]
    result.pairs.sort()
    result.new.sort()
    result.ambiguous.sort()
    return result


def associate_observations(
    state: JointState,
    obs: LineObservations | PointObservations,
    config: Config,
    landmark_feature: Mapping[int, int],
    point_decision: Callable[[Compatibility], Association] | None = None,
) -> tuple[Association, Compatibility]:
    """One record's observations against the confirmed features of their kind: individual
    compatibility, the extent gate for lines, then known ids or the configured method.
    ``point_decision``: how points without ids are decided, when not by ``config.association``
    (the point path of slam/point_association.py)."""
    is_lines = isinstance(obs, LineObservations)
    kind = FeatureKind.LINE if is_lines else FeatureKind.POINT
    z = obs.lines if isinstance(obs, LineObservations) else obs.measurements
    # Every later gate on the D² of lines (association, new features, deletion's "near") is
    # one of these two: only features that may lie under one of them need S or their gap.
    # (Points are decided with other gates too: slam/point_association.py.)
    widest = max(
        chi2_threshold(config.association.confidence, 2),
        chi2_threshold(config.association.new_feature_confidence, 2),
    )
    compat = compatibility(
        state,
        kind,
        z,
        obs.covariances,
        feature_indices=state.indices_of_kind(kind, confirmed=True),
        linearization=MEASUREMENT_LINEARIZATION[config.ekf.jacobians],
        judged_below=widest if is_lines else None,
        gate_at_current=config.ekf.gate_jacobians == "current",
        held_only=is_lines,  # the step reads line pairs through slots (JCBB: associate)
    )
    max_gap = config.association.max_segment_gap_m
    if isinstance(obs, LineObservations) and max_gap is not None:
        compat = gate_by_extent(compat, state, obs.endpoints, max_gap, judged_below=widest)
    if isinstance(obs, PointObservations) and config.association.known and obs.ids is not None:
        assoc = known_association(compat, obs.ids, state, landmark_feature, config.association)
        return assoc, compat
    if isinstance(obs, PointObservations) and point_decision is not None:
        return point_decision(compat), compat
    return associate(compat, state, config.association), compat
