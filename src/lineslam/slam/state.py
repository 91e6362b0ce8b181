"""THE joint state of EKF-SLAM: robot pose and every map feature, with one covariance P.

This module is the single owner of x and P. Every operation that changes them — prediction,
augmentation, update, removal — lives here, together with the bookkeeping of which rows belong
to which feature (open_vins' StateHelper idea). Layout of x (N = 3 + 2n):

    x = [x_r (3) | f_0 (2) | f_1 (2) | ... | f_{n−1} (2)]

Costs: predict O(N) (only the robot rows and columns change), augment O(k·N) for k new
features (P is kept in a buffer with spare capacity, so growing does not copy N² entries),
update O(m·N²) for m observations, never building a dense N×N Jacobian.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, solve_triangular

from lineslam.arrays import FloatArray
from lineslam.features import FEATURE_DIM, FeatureKind, model_for
from lineslam.geometry import compound, wrap_angle

POSE_DIM = 3

Indices = Sequence[int] | NDArray[np.integer]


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


class JointState:
    """Robot pose and features with their joint covariance, and the operations on them."""

    def __init__(
        self,
        pose: Sequence[float] | FloatArray,
        covariance: FloatArray | None = None,
        capacity: int = 32,
    ) -> None:
        cap = POSE_DIM + FEATURE_DIM * max(capacity, 1)
        self._x = np.zeros(cap)
        self._P = np.zeros((cap, cap))
        self._dim = POSE_DIM
        self._x[:POSE_DIM] = np.asarray(pose, dtype=float)
        if covariance is not None:
            self._P[:POSE_DIM, :POSE_DIM] = covariance
        self.features: list[FeatureInfo] = []
        self._kinds = np.zeros(0, dtype=int)  # kind of each feature, for vectorized passes
        self._index_of_id: dict[int, int] = {}
        self._next_id = 0

    def copy(self) -> JointState:
        """An independent copy (used by benchmarks, Monte Carlo and JCBB-style look-ahead)."""
        import copy as _copy

        out = _copy.copy(self)
        out._x = self._x.copy()
        out._P = self._P.copy()
        out.features = [_copy.copy(f) for f in self.features]
        out._kinds = self._kinds.copy()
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
        """The covariance (a view: do not keep it across augment or remove)."""
        return self._P[: self._dim, : self._dim]

    @property
    def pose(self) -> FloatArray:
        return self._x[:POSE_DIM].copy()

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
        return self._P[rows[:, :, None], rows[:, None, :]]

    def robot_feature_covariances(self, indices: Indices) -> FloatArray:
        """Cross covariances (k, 3, 2) between the robot pose and features."""
        idx = np.asarray(indices, dtype=int)
        cols = self.offset(0) + FEATURE_DIM * idx[:, None] + np.arange(FEATURE_DIM)  # (k, 2)
        return np.moveaxis(self._P[:POSE_DIM][:, cols], 1, 0)

    def indices_of_kind(self, kind: FeatureKind, confirmed: bool | None = None) -> NDArray[np.intp]:
        """Indices of the features of one kind (only confirmed or tentative ones if asked)."""
        idx = np.flatnonzero(self._kinds == int(kind))
        if confirmed is None:
            return idx
        return idx[[self.features[int(i)].confirmed == confirmed for i in idx]].astype(np.intp)

    def index_of(self, feature_id: int) -> int:
        return self._index_of_id[feature_id]

    def robot_and_features_covariance(self, indices: Indices) -> FloatArray:
        """The block of P (3 + 2k square) of the robot and the features at ``indices``."""
        idx = np.asarray(indices, dtype=int)
        rows = np.concatenate(
            [
                np.arange(POSE_DIM),
                (self.offset(0) + FEATURE_DIM * idx[:, None] + np.arange(2)).ravel(),
            ]
        ).astype(int)
        return self._P[np.ix_(rows, rows)]

    # -- prediction -------------------------------------------------------------------------

    def predict(self, u: FloatArray, q: FloatArray) -> None:
        """x_r ← x_r ⊕ u;  P ← F P Fᵀ + G Q Gᵀ with F = blockdiag(J1⊕, I), G = [J2⊕; 0].

        Only the robot block and the robot–map cross blocks change: O(N).
        """
        n = self._dim
        new_pose, j1, j2 = compound(self._x[:POSE_DIM], u)
        self._x[:POSE_DIM] = new_pose
        p_rr = self._P[:POSE_DIM, :POSE_DIM]
        p_rr = j1 @ p_rr @ j1.T + j2 @ q @ j2.T
        self._P[:POSE_DIM, :POSE_DIM] = 0.5 * (p_rr + p_rr.T)
        if n > POSE_DIM:
            cross = j1 @ self._P[:POSE_DIM, POSE_DIM:n]
            self._P[:POSE_DIM, POSE_DIM:n] = cross
            self._P[POSE_DIM:n, :POSE_DIM] = cross.T

    # -- augmentation -----------------------------------------------------------------------

    def _reserve(self, dim: int) -> None:
        cap = self._x.shape[0]
        if dim <= cap:
            return
        new_cap = max(dim, 2 * cap)
        x = np.zeros(new_cap)
        p = np.zeros((new_cap, new_cap))
        x[: self._dim] = self.x
        p[: self._dim, : self._dim] = self.P
        self._x, self._P = x, p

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
        model = model_for(kind)
        pose = self._x[:POSE_DIM].copy()
        values = np.empty((k, FEATURE_DIM))
        g_r = np.empty((k * FEATURE_DIM, POSE_DIM))
        noise = np.zeros((k * FEATURE_DIM, k * FEATURE_DIM))
        for i in range(k):
            f, gr, gz = model.initialize(pose, z[i])
            rows = slice(FEATURE_DIM * i, FEATURE_DIM * (i + 1))
            values[i] = f
            g_r[rows] = gr
            noise[rows, rows] = gz @ r[i] @ gz.T
        n = self._dim
        self._reserve(n + FEATURE_DIM * k)
        new = slice(n, n + FEATURE_DIM * k)
        cross = g_r @ self._P[:POSE_DIM, :n]  # (2k, N): G_x P with G_x touching only x_r
        self._x[new] = values.ravel()
        self._P[new, :n] = cross
        self._P[:n, new] = cross.T
        p_new = cross[:, :POSE_DIM] @ g_r.T + noise
        self._P[new, new] = 0.5 * (p_new + p_new.T)
        self._dim = n + FEATURE_DIM * k
        self._kinds = np.concatenate([self._kinds, np.full(k, int(kind))])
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
            x ← x + W L⁻¹ v,    P ← P − W Wᵀ    (= P − K S Kᵀ, a symmetric downdate), O(m·N²).
        """
        idx = np.asarray(feature_indices, dtype=int)
        m = idx.shape[0]
        if m == 0:
            return UpdateReport(0.0, 0)
        n = self._dim
        p = self._P[:n, :n]
        k = FEATURE_DIM * m
        cols = (POSE_DIM + FEATURE_DIM * idx[:, None] + np.arange(FEATURE_DIM)).ravel()  # (2m,)
        # P Hᵀ = P[:, robot] H_rᵀ + P[:, feature_i] H_f,iᵀ, block column by block column.
        pht = p[:, :POSE_DIM] @ h_r.reshape(k, POSE_DIM).T
        p_f = np.ascontiguousarray(p[:, cols]).reshape(n, m, FEATURE_DIM).transpose(1, 0, 2)
        pht += np.matmul(p_f, h_f.transpose(0, 2, 1)).transpose(1, 0, 2).reshape(n, k)
        # S = H (P Hᵀ) + R, again using only the robot rows and each feature's rows.
        s = h_r.reshape(k, POSE_DIM) @ pht[:POSE_DIM]
        s += np.matmul(h_f, pht[cols].reshape(m, FEATURE_DIM, k)).reshape(k, k)
        for i in range(m):
            b = slice(FEATURE_DIM * i, FEATURE_DIM * (i + 1))
            s[b, b] += r[i]
        s = 0.5 * (s + s.T)
        chol, _ = cho_factor(s, lower=True, check_finite=False)
        # L⁻¹ is only 2m × 2m: inverting it once is cheaper than a triangular solve per column.
        l_inv = solve_triangular(np.tril(chol), np.eye(k), lower=True, check_finite=False)
        w = pht @ l_inv.T  # (N, 2m) = P Hᵀ L⁻ᵀ
        white = l_inv @ np.ravel(innovations)
        self._x[:n] += w @ white
        # w @ w.T is computed by BLAS syrk, so it is exactly symmetric and P stays so.
        p -= w @ w.T
        self._canonicalize()
        return UpdateReport(float(white @ white), k)

    def _canonicalize(self) -> None:
        """Wrap angles and bring features to their canonical form (ρ ≥ 0 for lines)."""
        self._x[2] = wrap_angle(self._x[2])
        if not self.features:
            return
        n = self._dim
        values = self._x[POSE_DIM:n].reshape(-1, FEATURE_DIM)
        for kind in set(self._kinds.tolist()):
            mask = self._kinds == kind
            canon, negate = model_for(FeatureKind(kind)).canonical(values[mask])
            values[mask] = canon
            if negate.any():
                # A sign flip of one component negates its row and column of P.
                rows = (POSE_DIM + FEATURE_DIM * np.flatnonzero(mask)[:, None] + np.arange(2))[
                    negate
                ]
                self._P[rows, :n] *= -1.0
                self._P[:n, rows] *= -1.0

    # -- removal ----------------------------------------------------------------------------

    def remove(self, feature_indices: Indices) -> None:
        """Delete features: their entries of x and their rows and columns of P."""
        drop = set(int(i) for i in feature_indices)
        if not drop:
            return
        keep_features = [i for i in range(self.n_features) if i not in drop]
        rows = np.concatenate(
            [np.arange(POSE_DIM)] + [self.offset(i) + np.arange(FEATURE_DIM) for i in keep_features]
        ).astype(int)
        x = self._x[rows].copy()
        p = self._P[np.ix_(rows, rows)]
        self._dim = rows.shape[0]
        self._x[: self._dim] = x
        self._P[: self._dim, : self._dim] = p
        self.features = [self.features[i] for i in keep_features]
        self._kinds = self._kinds[keep_features]
        self._index_of_id = {f.id: i for i, f in enumerate(self.features)}
