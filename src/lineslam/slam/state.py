"""THE joint state of EKF-SLAM: robot pose and every map feature, with one covariance P.

This module is the single owner of x and P. Every operation that changes them — prediction,
augmentation, update, removal — lives here, together with the bookkeeping of which rows belong
to which feature (open_vins' StateHelper idea). Layout of x (N = 3 + 2n):

    x = [x_r (3) | f_0 (2) | f_1 (2) | ... | f_{n−1} (2)]

Costs: predict O(N) (only the robot block and columns change), augment O(k·N) for k new
features (P is kept in a buffer with spare capacity, so growing does not copy N² entries),
update O(m·N²) for m observations, never building a dense N×N Jacobian.

Storage of P. The buffer is Fortran-ordered and the update is a BLAS ``dsyrk`` downdate of its
lower triangle in place (no N×N temporary, half the arithmetic and half the memory traffic of a
full update): the lower triangle (i ≥ j) and the robot block are always current; the upper
triangle, the robot rows included, is brought up to date only when the whole P is asked for
(``P``). Every reader inside this class takes what it needs from the lower triangle, so the
prediction writes only the robot columns (contiguous in the buffer) and no step writes or reads
the robot rows (one cache line per column of P: 2,000 lines at n = 1,000, each a miss).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf, dtrtri

from lineslam.arrays import FloatArray
from lineslam.features import FEATURE_DIM, FeatureKind, model_for
from lineslam.geometry import compound, wrap_scalar
from lineslam.slam.blas import syrk_lower_inplace

POSE_DIM = 3
#: The robot block's entries as read from the lower triangle: P[max(i, j), min(i, j)].
_ROBOT_LOWER = (
    np.maximum.outer(np.arange(POSE_DIM), np.arange(POSE_DIM)),
    np.minimum.outer(np.arange(POSE_DIM), np.arange(POSE_DIM)),
)

Indices = Sequence[int] | NDArray[np.integer]
#: Where measurement Jacobians are taken: slam/associate.py ``compatibility``.
Linearization = Literal["current", "first", "constrained", "robot_constrained"]


@dataclass
class FeatureInfo:
    """Bookkeeping of one feature in the state (its values live in x, P)."""

    id: int
    kind: FeatureKind
    created_step: int
    last_seen_step: int
    observed: int = 1
    misses: int = 0
    first_estimate: FloatArray = field(default_factory=lambda: np.zeros(FEATURE_DIM))
    #: Updates that moved ``first_estimate`` along (ekf.first_estimate_updates).
    settling_updates: int = 0
    settled: bool = False
    extent: FloatArray | None = None  # (2, 2) world endpoints of the observed part (lines)
    truth_id: int = -1  # the true landmark it was created from, when the source knows it
    #: False while the feature is tentative (map.min_observations): it is in x and P from its
    #: first sighting, so its correlation with the robot at that instant is kept, but it is
    #: not associated for updates, drawn or counted until it is confirmed.
    confirmed: bool = True

    # The life cycle (the only places these counters change):

    def seen(self, step: int) -> None:
        """Updated at ``step``: one more observation, no misses in a row."""
        self.observed += 1
        self.misses = 0
        self.last_seen_step = step

    def sighted(self, step: int) -> int:
        """A tentative feature seen again (counted, not updated): its sightings so far."""
        self.observed += 1
        self.last_seen_step = step
        return self.observed

    def missed(self) -> int:
        """Predicted in view but not seen: its misses in a row."""
        self.misses += 1
        return self.misses


@dataclass(frozen=True)
class UpdateReport:
    """What one batched update did: its joint NIS and degrees of freedom."""

    nis: float
    dof: int


Jacobians = Literal["standard", "fej", "oc", "oc_robot"]
#: The measurement Jacobians' rule of each ``ekf.jacobians`` (docs/theory.md §12).
MEASUREMENT_LINEARIZATION: dict[str, Linearization] = {
    "standard": "current",
    "fej": "first",
    "oc": "constrained",
    "oc_robot": "robot_constrained",
}


class JointState:
    """Robot pose and features with their joint covariance, and the operations on them."""

    def __init__(
        self,
        pose: Sequence[float] | FloatArray,
        covariance: FloatArray | None = None,
        capacity: int = 32,
        jacobians: Jacobians = "standard",
        anchored_lines: bool = False,
    ) -> None:
        """``jacobians`` (``ekf.jacobians``): where the filter linearizes (docs/theory.md §12;
        all but "standard" propagate and augment at the first estimates)."""
        cap = POSE_DIM + FEATURE_DIM * max(capacity, 1)
        self._x = np.zeros(cap)
        self._P = np.zeros((cap, cap), order="F")
        self._upper_stale = False  # the upper triangle (robot rows included) lags the lower
        self._robot_rows_stale = False  # only the robot rows of the upper triangle lag
        self._dim = POSE_DIM
        self._x[:POSE_DIM] = np.asarray(pose, dtype=float)
        self.first_estimates = jacobians != "standard"
        self.linearization = MEASUREMENT_LINEARIZATION[jacobians]  # for ``compatibility``
        self._linearization_pose = self._x[:POSE_DIM].copy()
        if covariance is not None:
            self._P[:POSE_DIM, :POSE_DIM] = covariance
        self.features: list[FeatureInfo] = []
        self._kinds = np.zeros(0, dtype=int)  # kind of each feature, for vectorized passes
        self._trace_bound = np.zeros(0)  # per feature: see feature_trace_bounds
        self.anchored_lines, self._anchors = anchored_lines, np.zeros((0, 2))  # line_anchors
        #: The feature indices of each kind, kept up to date by augment (remove resets it).
        self._kind_indices: dict[FeatureKind, NDArray[np.intp]] | None = {}
        self._index_of_id: dict[int, int] = {}
        self._next_id = 0
        #: Σ_e (3, 3, world): a pose noise the instant's observations share (match_error.py).
        self.instant_pose_noise: FloatArray | None = None

    def copy(self) -> JointState:
        """An independent copy (used by benchmarks, Monte Carlo and JCBB-style look-ahead)."""
        import copy as _copy

        out = _copy.copy(self)
        out._x = self._x.copy()
        out._linearization_pose = self._linearization_pose.copy()
        out._P = self._P.copy(order="F")
        out.features = [_copy.copy(f) for f in self.features]
        out._kinds = self._kinds.copy()
        out._trace_bound = self._trace_bound.copy()
        out._index_of_id = dict(self._index_of_id)
        return out

    # -- views ------------------------------------------------------------------------------

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def x(self) -> FloatArray:
        """The state vector (a view: do not keep it across augment or remove)."""
        return self._x[: self._dim]

    @property
    def P(self) -> FloatArray:
        """The covariance (a view: do not keep it across augment, update or remove)."""
        n = self._dim
        if self._upper_stale:
            _mirror_lower(self._P, n)
        elif self._robot_rows_stale:
            self._P[:POSE_DIM, POSE_DIM:n] = self._P[POSE_DIM:n, :POSE_DIM].T
        self._upper_stale = self._robot_rows_stale = False
        return self._P[:n, :n]

    def _lower_take(self, rows: NDArray[np.integer], cols: NDArray[np.integer]) -> FloatArray:
        """P[rows, cols] (broadcast index arrays) read from the lower triangle only."""
        return self._P[np.maximum(rows, cols), np.minimum(rows, cols)]

    def covariance_block(self, rows: Indices) -> FloatArray:
        """P[rows][:, rows] (the joint covariance of a subset of the state's entries)."""
        r = np.asarray(rows, dtype=int)
        return self._lower_take(r[:, None], r[None, :])

    def _columns(self, cols: NDArray[np.integer]) -> FloatArray:
        """Whole columns P[:, cols] as a C-ordered (N, len(cols)) array, O(N) per column."""
        if self._upper_stale:
            return _columns_from_lower(self._P, self._dim, cols)
        out = np.ascontiguousarray(self._P[: self._dim, cols])
        if self._robot_rows_stale:  # their top rows from the robot columns
            out[:POSE_DIM] = self._P[cols, :POSE_DIM].T
        return out

    @property
    def pose(self) -> FloatArray:
        return self._x[:POSE_DIM].copy()

    @property
    def linearization_pose(self) -> FloatArray:
        """The robot's Jacobians' pose: x̂_{k|k−1} with first estimates, else the current."""
        return self._linearization_pose.copy() if self.first_estimates else self.pose

    @property
    def pose_covariance(self) -> FloatArray:
        return self._P[:POSE_DIM, :POSE_DIM].copy()

    @property
    def n_features(self) -> int:
        return len(self.features)

    @staticmethod
    def offset(index: int) -> int:
        """Row of the first component of feature ``index``."""
        return POSE_DIM + FEATURE_DIM * index

    def feature_values(self, indices: Indices | None = None) -> FloatArray:
        """Values (k, 2) of the features at ``indices`` (all when None)."""
        f = self._x[POSE_DIM : self._dim].reshape(-1, FEATURE_DIM)
        return f.copy() if indices is None else f[np.asarray(indices, dtype=int)]

    def feature_covariances(self, indices: Indices | None = None) -> FloatArray:
        """Marginal covariances (k, 2, 2) of features."""
        idx = np.arange(self.n_features) if indices is None else np.asarray(indices, dtype=int)
        rows = self.offset(0) + FEATURE_DIM * idx[:, None] + np.arange(FEATURE_DIM)  # (k, 2)
        return self._lower_take(rows[:, :, None], rows[:, None, :])

    def robot_feature_covariances(self, indices: Indices) -> FloatArray:
        """Cross covariances (k, 3, 2) between the robot pose and features."""
        idx = np.asarray(indices, dtype=int)
        cols = self.offset(0) + FEATURE_DIM * idx[:, None] + np.arange(FEATURE_DIM)  # (k, 2)
        return np.ascontiguousarray(self._P[cols, :POSE_DIM].transpose(0, 2, 1))

    def robot_feature_blocks(self, indices: Indices) -> FloatArray:
        """Joint covariances (k, 5, 5) of the robot pose and each feature at ``indices``."""
        return _robot_feature_blocks(self._P, self._dim, np.asarray(indices, dtype=int))

    def indices_of_kind(self, kind: FeatureKind, confirmed: bool | None = None) -> NDArray[np.intp]:
        """Indices of the features of one kind (only confirmed or tentative ones if asked)."""
        idx = self._indices_by_kind().get(kind, _NO_INDICES).copy()  # kept until features change
        if confirmed is None:
            return idx
        return idx[[self.features[i].confirmed == confirmed for i in idx.tolist()]].astype(np.intp)

    def index_of(self, feature_id: int) -> int:
        return self._index_of_id[feature_id]

    def robot_and_features_covariance(self, indices: Indices) -> FloatArray:
        """The block of P (3 + 2k square) of the robot and the features at ``indices``."""
        idx = np.asarray(indices, dtype=int)
        rows = self.offset(0) + FEATURE_DIM * idx[:, None] + np.arange(FEATURE_DIM)
        return self.covariance_block(np.concatenate([np.arange(POSE_DIM), rows.ravel()]))

    # -- prediction -------------------------------------------------------------------------

    def predict(self, u: FloatArray, q: FloatArray) -> None:
        """x_r ← x_r ⊕ u;  P ← F P Fᵀ + G Q Gᵀ with F = blockdiag(J1⊕, I), G = [J2⊕; 0]
        (J1⊕ at the first estimates with ``first_estimates``: :func:`motion_jacobians`).

        Only the robot block and the robot–map cross blocks change: O(N), and of the cross
        blocks only the lower triangle's robot columns are written (the upper triangle's robot
        rows are mirrored when the whole P is asked for).
        """
        n = self._dim
        previous = self._linearization_pose if self.first_estimates else None
        new_pose, j1, j2 = motion_jacobians(self._x[:POSE_DIM], u, previous)
        self._x[:POSE_DIM] = new_pose
        self._linearization_pose = new_pose.copy()
        p_rr = self._P[:POSE_DIM, :POSE_DIM]
        p_rr = j1 @ p_rr @ j1.T + j2 @ q @ j2.T
        self._P[:POSE_DIM, :POSE_DIM] = 0.5 * (p_rr + p_rr.T)
        if n > POSE_DIM:
            # From the robot columns (contiguous in the Fortran buffer), not the strided rows.
            self._P[POSE_DIM:n, :POSE_DIM] = self._P[POSE_DIM:n, :POSE_DIM] @ j1.T
            self._robot_rows_stale = True

    # -- augmentation -----------------------------------------------------------------------

    def _reserve(self, dim: int) -> None:
        if dim > self._x.shape[0]:
            self._x, self._P = _grown(self._x, self._P, self._dim, max(dim, 2 * self._x.shape[0]))

    def augment(
        self,
        z: FloatArray,
        r: FloatArray,
        kind: FeatureKind,
        step: int = 0,
        extents: Sequence[FloatArray | None] | None = None,
        truth_ids: Sequence[int] | None = None,
        confirmed: bool = True,
    ) -> list[int]:
        """Add k features observed as z (k, 2) with covariances r (k, 2, 2), in one equation.

        x ← [x; g(x_r, z_1); …; g(x_r, z_k)]
        P ← [[P, P G_xᵀ], [G_x P, G_x P G_xᵀ + G_z R G_zᵀ]]
        with G_x = [G_r 0] (2k × N) stacked over the new features and G_z = blockdiag(G_z,i).
        The cross-covariance with the existing state is kept (it is not zero). O(k·N).
        Returns the new features' ids.
        """
        z = np.asarray(z, dtype=float).reshape(-1, FEATURE_DIM)
        k = z.shape[0]
        if k == 0:
            return []
        values, g_r, noise = _initial_estimates(kind, self._x[:POSE_DIM].copy(), z, r)
        if self.first_estimates:
            g_r = first_estimates_augmentation_jacobian(kind, self._linearization_pose, values)
        n = self._dim
        self._reserve(n + FEATURE_DIM * k)
        new = slice(n, n + FEATURE_DIM * k)
        # (2k, N): G_x P with G_x touching only x_r. P's robot rows, from its robot columns
        # (lower triangle) laid out as the rows are in the buffer (the same BLAS call, bits).
        cross = g_r @ np.asfortranarray(self._P[:n, :POSE_DIM].T)
        self._x[new] = values.ravel()
        self._P[new, :n] = cross
        self._P[:n, new] = cross.T
        p_new = cross[:, :POSE_DIM] @ g_r.T + noise
        self._P[new, new] = p_new = 0.5 * (p_new + p_new.T)
        traces = p_new.diagonal()[0::2] + p_new.diagonal()[1::2]  # each feature's two variances
        self._trace_bound = _appended(self._trace_bound, traces, k)
        self._anchors = _anchors_added(self, kind, k)
        self._dim = n + FEATURE_DIM * k
        first_new = self._kinds.shape[0]
        self._kinds = _appended(self._kinds, int(kind), k)
        if self._kind_indices is not None:  # a new dict: copies of the state share the old one
            added = np.arange(first_new, first_new + k, dtype=np.intp)
            old = self._kind_indices.get(kind, added[:0])
            self._kind_indices = {**self._kind_indices, kind: np.concatenate([old, added])}
        ids = []
        for i in range(k):
            fid = self._next_id
            self._next_id += 1
            self._index_of_id[fid] = len(self.features)
            self.features.append(
                FeatureInfo(
                    id=fid,
                    kind=kind,
                    created_step=step,
                    last_seen_step=step,
                    first_estimate=values[i].copy(),
                    extent=None if extents is None else extents[i],
                    truth_id=-1 if truth_ids is None else int(truth_ids[i]),
                    confirmed=confirmed,
                )
            )
            ids.append(fid)
        return ids

    # -- update -----------------------------------------------------------------------------

    def update(
        self,
        feature_indices: Indices,
        innovations: FloatArray,
        h_r: FloatArray,
        h_f: FloatArray,
        r: FloatArray,
    ) -> UpdateReport:
        """One batched EKF update with m observations of features ``feature_indices``.

        innovations (m, 2), h_r (m, 2, 3) = ∂h/∂x_r, h_f (m, 2, 2) = ∂h/∂f_j, r (m, 2, 2).
        The stacked H (2m × N) is never formed: each of its row blocks touches the robot and
        one feature, so P Hᵀ costs O(m·N). With S = L Lᵀ (Cholesky) and W = P Hᵀ L⁻ᵀ:
            x ← x + W L⁻¹ v,    P ← P − W Wᵀ    (= P − K S Kᵀ, a symmetric downdate), O(m·N²),
        the downdate by BLAS dsyrk on the lower triangle of P, in place.
        """
        idx = np.asarray(feature_indices, dtype=int)
        m = idx.shape[0]
        if m == 0:
            return UpdateReport(0.0, 0)
        k = FEATURE_DIM * m
        cols = _feature_rows(idx)  # (2m,)
        # P Hᵀ = P[:, robot] H_rᵀ + P[:, feature_i] H_f,iᵀ, block column by block column.
        hr = h_r.reshape(k, POSE_DIM)
        pht = self._P[: self._dim, :POSE_DIM] @ hr.T
        # The feature part as one (N × 2m)(2m × 2m) product with block-diagonal H_fᵀ: one
        # BLAS call instead of m tiny ones.
        pht += self._columns(cols) @ _block_diagonal(h_f.transpose(0, 2, 1))
        # S = H (P Hᵀ) + R (+ H_r Σ_e H_rᵀ), using only the robot rows and each feature's rows.
        noise = self.instant_pose_noise
        s = hr @ (pht[:POSE_DIM] if noise is None else pht[:POSE_DIM] + noise @ hr.T)
        s += np.matmul(h_f, pht[cols].reshape(m, FEATURE_DIM, k)).reshape(k, k)
        return _apply_update(self, pht, s + _block_diagonal(r), innovations)

    def _canonicalize(self) -> NDArray[np.intp] | None:
        """Wrap angles and bring features to their canonical form (ρ ≥ 0 for lines) in x;
        the rows whose sign flipped (for :func:`_negate_rows`), or None."""
        self._x[2] = wrap_scalar(float(self._x[2]))
        kinds = self._indices_by_kind() if self.features else None
        return None if kinds is None else _canonicalize_features(self._x, self._dim, kinds)

    def _indices_by_kind(self) -> dict[FeatureKind, NDArray[np.intp]]:
        """The feature indices of each kind present, kept until the feature list changes."""
        if self._kind_indices is None:
            self._kind_indices = {
                FeatureKind(k): np.flatnonzero(self._kinds == k) for k in np.unique(self._kinds)
            }
        return self._kind_indices

    # -- removal ----------------------------------------------------------------------------

    def remove(self, feature_indices: Indices) -> None:
        """Delete features' entries of x and rows and columns of P in place (:func:`_remove`)."""
        _remove(self, sorted(set(int(i) for i in feature_indices)))


def _remove(state: JointState, drop: list[int]) -> None:
    """``JointState.remove`` of the sorted feature indices ``drop``. No N×N temporary: the
    kept rows and columns slide up and left, run by run (the runs between deleted features),
    in bands small enough for numpy's overlap copy."""
    if not drop:
        return
    # Runs [a, b) of kept state rows and how far each moves up.
    runs: list[tuple[int, int, int]] = []
    start, shift = state.offset(0), 0
    for j in [*drop, state.n_features]:
        if state.offset(j) > start and shift:
            runs.append((start, state.offset(j), shift))
        start, shift = state.offset(j + 1), shift + FEATURE_DIM
    new_dim = state._dim - FEATURE_DIM * len(drop)
    _compact(state._P, state._x, state._dim, new_dim, runs)
    state._dim = new_dim
    keep_features = np.setdiff1d(np.arange(state.n_features), drop).tolist()
    state.features = [state.features[i] for i in keep_features]
    state._kinds = state._kinds[keep_features]
    state._trace_bound = state._trace_bound[keep_features]
    state._anchors = state._anchors[keep_features]
    state._kind_indices = None
    state._index_of_id = {f.id: i for i, f in enumerate(state.features)}


# -- the first-estimates Jacobians (docs/theory.md §12) -----------------------------------------


def motion_jacobians(
    pose: FloatArray, u: FloatArray, previous_prior: FloatArray | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """x̂_{k+1|k} = x̂_{k|k} ⊕ u with F = J1⊕ and G = J2⊕ (at x̂_{k|k}); with
    ``previous_prior`` (x̂_{k|k−1}), F's position column is taken at the first estimates of
    the two poses (Huang et al. 2010): (−(ŷ_{k+1|k} − ŷ_{k|k−1}), x̂_{k+1|k} − x̂_{k|k−1}) in
    place of the difference from the updated pose, so that F carries the unobservable
    directions of step k (built at x̂_{k|k−1}) into those of step k + 1."""
    new_pose, j1, j2 = compound(pose, u)
    if previous_prior is not None:
        # The standard column less (x̂_{k|k} − x̂_{k|k−1}): the same bits when no update moved
        # the pose (a prediction alone, the motion input's dead reckoning).
        j1[0, 2] -= pose[1] - previous_prior[1]
        j1[1, 2] += pose[0] - previous_prior[0]
    return new_pose, j1, j2


def first_estimates_augmentation_jacobian(
    kind: FeatureKind, linearization_pose: FloatArray, values: FloatArray
) -> FloatArray:
    """G_r (2k × 3) of new features at their first estimates ``values`` (k, 2) with the robot
    at ``linearization_pose``: from h(x_r, g(x_r, z)) = z, G_r = −H_f⁻¹ H_r with H at that
    point, so that G_r maps the robot's part of the unobservable directions onto the new
    features' (the same as ∂g/∂x_r with the robot's position there; theory §12)."""
    _, h_r, h_f = model_for(kind).predict(linearization_pose, values)
    return np.asarray(-np.linalg.solve(h_f, h_r), dtype=float).reshape(-1, POSE_DIM)


# -- the consider update: refine one feature, leave the rest of the state alone ----------------


def consider_update(
    state: JointState,
    feature_index: int,
    innovation: FloatArray,
    h_r: FloatArray,
    h_f: FloatArray,
    r: FloatArray,
) -> float:
    """Schmidt–Kalman update of one feature from one observation of it: only that feature's
    rows of x and P change; the robot and the other features are *consider* states (their gain
    is zero). A tentative landmark is refined by its sightings without moving the robot.

    With M = H P (2 × N), S = M Hᵀ + R and K_f = M[:, f]ᵀ S⁻¹: x_f += K_f v and
    P[f, :] −= K_f M (P[:, f] mirrored), so P_ff becomes P_ff − M_fᵀ S⁻¹ M_f. O(N²) for the
    whole P (it is mirrored once). Returns the observation's squared Mahalanobis distance.
    """
    p = state.P  # mirrors the upper triangle once
    c = POSE_DIM + FEATURE_DIM * int(feature_index) + np.arange(FEATURE_DIM)
    m = h_r @ p[:POSE_DIM] + h_f @ p[c]
    s = m[:, :POSE_DIM] @ h_r.T + m[:, c] @ h_f.T + r
    s = 0.5 * (s + s.T)
    s_inv = np.linalg.inv(s)
    gain = m[:, c].T @ s_inv
    v = np.asarray(innovation, dtype=float)
    state._x[c] += gain @ v
    row = p[c] - gain @ m
    row[:, c] = 0.5 * (row[:, c] + row[:, c].T)
    p[c, :] = row
    p[:, c] = row.T
    state._upper_stale = False
    return float(v @ s_inv @ v)


def constrain_features(
    state: JointState,
    pairs: tuple[Indices, ...],
    innovations: FloatArray,
    jacobians: FloatArray,
    r: FloatArray,
) -> UpdateReport:
    """One batched EKF update of ``state`` with m measurements that each relate two (or more)
    features, not the robot (duplicate fusion, slam/fuse.py; a split point,
    slam/point_association.py): ``pairs`` the features' indices (m each, one tuple entry per
    feature of a measurement), ``jacobians`` (len(pairs), m, 2, 2) ∂h/∂ of each, innovations
    (m, 2), noise r (m, 2, 2). O(m·N²) like ``JointState.update``. (This and the helpers below
    are functions beside the class that owns x and P only to keep the class short.)"""
    cols = [_feature_rows(np.asarray(f, dtype=int)) for f in pairs]
    h = [_block_diagonal(np.asarray(j, dtype=float)) for j in jacobians]
    pht = state._columns(cols[0]) @ h[0].T  # (N, 2m)
    for c, hj in zip(cols[1:], h[1:], strict=True):
        pht = pht + state._columns(c) @ hj.T
    s = h[0] @ pht[cols[0]]
    for c, hj in zip(cols[1:], h[1:], strict=True):
        s = s + hj @ pht[c]
    return _apply_update(state, pht, s + _block_diagonal(np.asarray(r)), innovations)


def feature_trace_bounds(state: JointState, indices: Indices) -> FloatArray:
    """Upper bounds (k,) on tr P_ff of features ``indices``: each is the trace at augment;
    updates (P − W Wᵀ, consider and fusion updates) only lower a feature's variances and
    predict leaves them, so no block of P need be read for it."""
    return state._trace_bound[np.asarray(indices, dtype=int)]


def feature_cross_covariances(state: JointState, first: Indices, second: Indices) -> FloatArray:
    """Cross covariances (k, 2, 2) P[f_first(k), f_second(k)] of pairs of features."""
    a = _feature_rows(np.asarray(first, dtype=int)).reshape(-1, FEATURE_DIM)
    b = _feature_rows(np.asarray(second, dtype=int)).reshape(-1, FEATURE_DIM)
    return state._lower_take(a[:, :, None], b[:, None, :])


def _apply_update(
    state: JointState, pht: FloatArray, s: FloatArray, innov: FloatArray
) -> UpdateReport:
    """The update's common end: the downdate (in the anchored line chart with
    ``anchored_lines``) and the canonical form (``JointState.update``).

    The canonical form of x is taken between x's update and P's downdate (it reads only x):
    its few numpy calls then run before dsyrk has streamed P through the caches, not after.
    The sign flips it implies are applied to P after the downdate, as before. The anchored
    chart's correction reads each line's φ before and after the update, so there the
    canonical form (which may turn φ by π) waits for it."""
    n = state._dim
    lines = state.indices_of_kind(FeatureKind.LINE) if state.anchored_lines else None
    phi_before = None if lines is None else state._x[_feature_rows(lines)[1::2]].copy()
    w, nis = _kalman_gain(state._x, n, pht, s, innov)
    flipped = state._canonicalize() if phi_before is None else None
    _downdate(state._P, n, w)
    state._upper_stale = n > POSE_DIM
    if lines is not None and phi_before is not None:
        anchor_correction(state, lines, phi_before)
        flipped = state._canonicalize()
    if flipped is not None:
        _negate_rows(state._P, n, flipped)
    return UpdateReport(nis, int(s.shape[0]))


_COMPONENTS = np.arange(FEATURE_DIM)
_NO_INDICES = np.zeros(0, dtype=np.intp)


def _anchors_added(state: JointState, kind: FeatureKind, k: int) -> FloatArray:
    """The anchors with k new features' (the robot's position, or (0, 0): ``line_anchors``)."""
    anchored = state.anchored_lines and kind == FeatureKind.LINE
    return _appended(state._anchors, state._x[:2] if anchored else 0.0, k)


def _appended(a: NDArray[Any], new: ArrayLike, k: int) -> NDArray[Any]:
    """A new array: ``a`` followed by k rows ``new`` (broadcast). Fewer calls than np.tile,
    np.full and np.concatenate make, which matters with caches cold after the downdate."""
    out = np.empty((a.shape[0] + k, *a.shape[1:]), dtype=a.dtype)
    out[: a.shape[0]] = a
    out[a.shape[0] :] = new
    return out


def line_anchors(state: JointState, indices: Indices) -> FloatArray:
    """Anchors (k, 2) of features ``indices``: with ``anchored_lines`` (``ekf.line_anchors``),
    each line's is the robot's position when it entered the state; (0, 0) (the world origin)
    otherwise. The array is never changed in place, so copies of the state share it."""
    return state._anchors[np.asarray(indices, dtype=int)]


def anchor_correction(state: JointState, lines: NDArray[np.intp], phi_before: FloatArray) -> None:
    """Turn the update just made in the global line chart into the update of the anchored chart.

    A line is stored as its global (ρ, φ), but the filter's chart is (ρ_a, φ) with ρ_a = ρ −
    a·n(φ), a the line's anchor (a point near where it was first seen; Castellanos' SPmodel,
    anchored maps): the lever arm of an observation's Jacobian wrt φ is then the robot's
    distance from the anchor, not from the world origin, and the filter does not depend on
    where the origin lies. Both charts give the same gain and innovation (the chain rule, at
    the same point), so the anchored EKF's update is the global one followed by the map from
    the chart at φ⁻ to the chart at φ⁺: ρ⁺ += a·(n(φ⁺) − n(φ⁻)) − (a·t(φ⁻))(φ⁺ − φ⁻) (the
    second-order term the global chart leaves out) and P ← M P Mᵀ, M = I except M[ρ_j, φ_j] =
    a·(t(φ⁺) − t(φ⁻)) (t = dn/dφ: the covariance's pivot on the line stays near the anchor
    instead of sliding by ρ·Δφ). O(N) per line whose φ moved, plus one mirror of P."""
    rows = _feature_rows(lines)
    rho_rows, phi_rows = rows[0::2], rows[1::2]
    anchors = state._anchors[lines]
    phi = state._x[phi_rows]
    n_before = np.column_stack([np.cos(phi_before), np.sin(phi_before)])
    t_before = np.column_stack([-n_before[:, 1], n_before[:, 0]])
    n_after = np.column_stack([np.cos(phi), np.sin(phi)])
    t_after = np.column_stack([-n_after[:, 1], n_after[:, 0]])
    state._x[rho_rows] += np.einsum("ij,ij->i", anchors, n_after - n_before) - np.einsum(
        "ij,ij->i", anchors, t_before
    ) * (phi - phi_before)
    shear = np.einsum("ij,ij->i", anchors, t_after - t_before)
    moved = np.flatnonzero(shear != 0.0)
    if moved.size == 0:
        return
    p = state.P  # mirrored once: the row and column operations below keep it whole
    c, rho_rows, phi_rows = shear[moved], rho_rows[moved], phi_rows[moved]
    p[rho_rows, :] += c[:, None] * p[phi_rows, :]
    p[:, rho_rows] += p[:, phi_rows] * c[None, :]
    traces = p[rho_rows, rho_rows] + p[phi_rows, phi_rows]
    lines_moved = lines[moved]
    state._trace_bound[lines_moved] = np.maximum(state._trace_bound[lines_moved], traces)


def _feature_rows(idx: NDArray[np.integer]) -> NDArray[np.integer]:
    """State rows (2m,) of features ``idx``."""
    return (FEATURE_DIM * idx[:, None] + (POSE_DIM + _COMPONENTS)).ravel()


def _kalman_gain(
    x: FloatArray, n: int, pht: FloatArray, s: FloatArray, innov: FloatArray
) -> tuple[FloatArray, float]:
    """x ← x + W L⁻¹ v for S = L Lᵀ and W = P Hᵀ L⁻ᵀ. Returns W (for :func:`_downdate`) and
    the NIS vᵀ S⁻¹ v."""
    l_inv = _inverse_cholesky(s)
    w = (l_inv @ pht.T).T  # (N, 2m) = P Hᵀ L⁻ᵀ (Fortran-ordered)
    white = l_inv @ np.ravel(innov)
    x[:n] += w @ white
    return w, float(white @ white)


def _downdate(p_buf: FloatArray, n: int, w: FloatArray) -> None:
    """P ← P − W Wᵀ (lower triangle, dsyrk); the robot block is kept whole."""
    # dsyrk is faster on W with each state row's 2m entries contiguous (one small copy).
    syrk_lower_inplace(p_buf, n, np.ascontiguousarray(w), -1.0)
    # Keep the robot block whole (predict reads it so).
    p = p_buf[:n, :n]
    p[:POSE_DIM, :POSE_DIM] = p[_ROBOT_LOWER]


@contextmanager
def pose_variance_added(state: JointState, extra: Sequence[float]) -> Iterator[None]:
    """Within the block, the robot's variances (P's diagonal x, y, θ) raised by ``extra``
    (what-if gating without a copy of the state); restored exactly on leaving it."""
    diag = np.arange(POSE_DIM)
    kept = state._P[diag, diag].copy()
    state._P[diag, diag] = kept + np.asarray(extra, dtype=float)
    try:
        yield
    finally:
        state._P[diag, diag] = kept


# -- the covariance buffer's lower-triangle storage ---------------------------------------------


def _robot_feature_blocks(p: FloatArray, n: int, idx: NDArray[np.integer]) -> FloatArray:
    """Joint covariances (k, 5, 5) of the robot and features ``idx`` from p's lower triangle,
    in one ``take`` from the Fortran-ordered buffer: entry (a, b) of feature j's block is
    p[max, min] of the state rows (0, 1, 2, f, f + 1), f = 3 + 2j, whose flat offset is
    C[a, b] + f·M[a, b] (M: 0 robot–robot, 1 robot–feature, cap + 1 feature–feature)."""
    offsets, steps = _block_offsets(p.shape[0])
    first = POSE_DIM + FEATURE_DIM * idx
    flat = np.ravel(p, order="F")  # a view of the Fortran-ordered buffer
    return np.take(flat, offsets + first[:, None, None] * steps)


@lru_cache(maxsize=8)
def _block_offsets(cap: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """C and M of :func:`_robot_feature_blocks` for a buffer of ``cap`` rows (read-only)."""
    rows = np.arange(POSE_DIM + FEATURE_DIM)
    is_feature = (rows >= POSE_DIM).astype(np.intp)
    base = rows - POSE_DIM * is_feature  # the state row, less f for the feature's rows
    hi, lo = np.maximum.outer(rows, rows), np.minimum.outer(rows, rows)
    offsets = (base[lo] * cap + base[hi]).astype(np.intp)
    steps = (is_feature[hi] + is_feature[lo] * cap).astype(np.intp)
    offsets.setflags(write=False)
    steps.setflags(write=False)
    return offsets, steps


def _canonicalize_features(
    x: FloatArray, n: int, kind_indices: dict[FeatureKind, NDArray[np.intp]]
) -> NDArray[np.intp] | None:
    """Bring the features of x[:n] to their canonical form; return the state rows of every
    component whose sign flipped (P's rows and columns to negate), or None.

    An update moves every feature (through the correlations), so any of them may leave its
    canonical form: each kind's model puts them back in place in one vectorized pass (lines:
    one wrap of every φ unless some ρ < 0), with the bits of ``canonical``."""
    values = x[POSE_DIM:n].reshape(-1, FEATURE_DIM)
    flipped: list[NDArray[np.intp]] = []
    for kind, of_kind in kind_indices.items():
        model = model_for(kind)
        if of_kind.shape[0] == values.shape[0]:  # one kind only: in place, no gather
            negate = model.canonicalize(values)
        else:
            subset = values[of_kind]
            negate = model.canonicalize(subset)
            values[of_kind] = subset
        if negate is not None and negate.any():
            flipped.append((POSE_DIM + FEATURE_DIM * of_kind[:, None] + _COMPONENTS)[negate])
    return np.concatenate(flipped) if flipped else None


def _negate_rows(p: FloatArray, n: int, rows: NDArray[np.intp]) -> None:
    """Negate P's rows and columns ``rows`` (a component's sign flipped): exact, and the same
    however the rows are grouped (an entry of two flipped rows is negated twice)."""
    p[rows, :n] *= -1.0
    p[:n, rows] *= -1.0


def _mirror_lower(p: FloatArray, n: int, block: int = 256) -> None:
    """Copy the lower triangle of p[:n, :n] onto its upper one, a band of columns at a time."""
    for j0 in range(0, n, block):
        j1 = min(n, j0 + block)
        p[:j0, j0:j1] = p[j0:j1, :j0].T
        diag = p[j0:j1, j0:j1]
        upper = np.triu_indices(j1 - j0, 1)
        diag[upper] = diag.T[upper]


def _columns_from_lower(p: FloatArray, n: int, cols: NDArray[np.integer]) -> FloatArray:
    """Whole symmetric columns of p[:n, :n] (N, len(cols), C-ordered) read from its lower
    triangle: column c below the diagonal, and above it row c (three numpy calls, not two
    per column)."""
    out = np.ascontiguousarray(p[:n, cols])
    np.copyto(out, p[cols, :n].T, where=np.arange(n)[:, None] < cols)
    return out


def _compact(
    p: FloatArray, x: FloatArray, n: int, new_dim: int, runs: list[tuple[int, int, int]]
) -> None:
    """Slide each run [a, b) of rows and columns (and entries of x) up and left by its shift,
    in bands small enough for numpy's overlap copy (no N×N temporary)."""
    band = 64
    for a, b, sh in runs:
        for c0 in range(a, b, band):
            c1 = min(b, c0 + band)
            x[c0 - sh : c1 - sh] = x[c0:c1]
            p[:n, c0 - sh : c1 - sh] = p[:n, c0:c1]
    for a, b, sh in runs:
        for r0 in range(a, b, band):
            r1 = min(b, r0 + band)
            p[r0 - sh : r1 - sh, :new_dim] = p[r0:r1, :new_dim]


def _block_diagonal(blocks: FloatArray) -> FloatArray:
    """The block-diagonal matrix (2m × 2m) of m 2×2 blocks."""
    m = blocks.shape[0]
    out = np.zeros((FEATURE_DIM * m, FEATURE_DIM * m))
    diagonal = np.arange(m)
    out.reshape(m, FEATURE_DIM, m, FEATURE_DIM)[diagonal, :, diagonal, :] = blocks
    return out


def _inverse_cholesky(s: FloatArray) -> FloatArray:
    """L⁻¹ for S = L Lᵀ (S symmetrized first). S is only 2m × 2m: inverting L once is cheaper
    than a triangular solve per column of P Hᵀ."""
    # LAPACK directly: scipy's cho_factor wrapper costs more than this 2m × 2m factorization.
    chol, info = dpotrf(0.5 * (s + s.T), lower=1, clean=0, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"S is not positive definite (dpotrf info {info})")
    l_inv, info = dtrtri(chol, lower=1, overwrite_c=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dtrtri failed (info {info})")
    out = np.ascontiguousarray(l_inv)  # C-ordered, as np.tril would return it
    out[_strict_upper(out.shape[0])] = 0.0
    return out


@lru_cache(maxsize=64)
def _strict_upper(k: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Indices of the strict upper triangle of a k × k matrix."""
    return np.triu_indices(k, 1)


def _grown(x: FloatArray, p: FloatArray, dim: int, cap: int) -> tuple[FloatArray, FloatArray]:
    """x and P's buffer with room for ``cap`` entries, the first ``dim`` kept."""
    x_new, p_new = np.zeros(cap), np.zeros((cap, cap), order="F")
    x_new[:dim] = x[:dim]
    p_new[:dim, :dim] = p[:dim, :dim]
    return x_new, p_new


def _initial_estimates(
    kind: FeatureKind, pose: FloatArray, z: FloatArray, r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """New features g(x_r, z_i) (k, 2), G_r stacked (2k, 3), blockdiag(G_z,i R_i G_z,iᵀ)."""
    k = z.shape[0]
    model = model_for(kind)
    values = np.empty((k, FEATURE_DIM))
    g_r = np.empty((k * FEATURE_DIM, POSE_DIM))
    noise = np.zeros((k * FEATURE_DIM, k * FEATURE_DIM))
    for i in range(k):
        f, gr, gz = model.initialize(pose, z[i])
        rows = slice(FEATURE_DIM * i, FEATURE_DIM * (i + 1))
        values[i] = f
        g_r[rows] = gr
        noise[rows, rows] = gz @ r[i] @ gz.T
    return values, g_r, noise
