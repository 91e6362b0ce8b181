"""Scan-matching odometry: point-to-line ICP between consecutive scans, with a covariance.

Given a reference scan (points q_k with normals n_k, base frame of the earlier pose) and a new
scan (points p_i, base frame of the later pose), find the increment u = (t_x, t_y, θ) — the
later pose in the earlier pose's frame, the same convention as odometry increments — that
minimizes the point-to-line cost

    E(u) = Σ_i ρ(e_i),   e_i = n_k(i) · (R(θ) p_i + t − q_k(i)),

where k(i) is the nearest reference point of the moved p_i (small_gicp's k-d tree when installed,
else scipy's cKDTree; :class:`NearestIndex`) and ρ a Huber loss.
Each iteration is one Gauss–Newton step on the 3 parameters: ∂e_i/∂(t_x, t_y, θ) =
(n_x, n_y, n · R'(θ) p_i), all correspondences at once in numpy. The correspondence distance
gate shrinks geometrically from ``initial_max_distance_m`` to ``max_distance_m``, which lets a
poor seed converge and then keeps outliers (dynamic objects, new parts of the room) out.

Covariance. Near the optimum the cost is ≈ ½ Δᵀ H Δ with H = Jᵀ W J, so for independent
residuals of variance σ², cov(u) ≈ σ² H⁻¹, σ² = Σ w_i e_i² / (n − 3) (the residual variance;
Λ_icp = H / σ² is the information the scans give).
This is known to be optimistic — neighbouring beams' errors are correlated and the
correspondences are themselves estimated (Censi 2007) — hence ``covariance_scale`` and the
per-axis floors (which may grow with the step: ``xy_per_m``, ``theta_per_*``).

Calibrated against the development buildings' references (lineslam.calibration,
benchmarks/motion_calibration.py, leave-one-building-out over dead-reckoning windows of 1–64
steps, the reference's own pose jitter fitted alongside): the error does not shrink like 1/n
with the n correspondences (correlated beams), so ``correspondence_exponent = 1`` with
``covariance_scale`` ≈ 39 and no floor fits best (held-out log-likelihood; the LOO scales are
31–42). Gross mismatches (a wrong local minimum, 10–20° off, ≈ 1% of steps) are not Gaussian;
``disagreement_confidence`` inflates the covariance of a match that disagrees with the odometry
beyond a χ² quantile.

Odometry prior. Given the odometry's covariance Q, the seed also enters the cost as a weak
prior N(seed, k·Q): along a featureless corridor the increment then follows the odometry
instead of sliding, while heading and lateral offset still come from the scans. On the Intel
log this is what brings the relation error of the motion input from 0.48 m to 0.18 m.

Poor matches (too few correspondences, small overlap, large residuals, a degenerate H such as
a featureless corridor when there is no prior, or a result far from the seed) are flagged
``ok = False`` with a reason; the pipeline then falls back to wheel odometry for that step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.linalg.lapack import dgesv as _dgesv
from scipy.spatial import cKDTree

from lineslam.arrays import FloatArray, IntArray
from lineslam.geometry import wrap_angle
from lineslam.settings import Settings

#: The correspondence count at which ``correspondence_exponent`` leaves the covariance as is.
REFERENCE_CORRESPONDENCES = 200.0


class IcpParams(Settings):
    """Parameters of :func:`icp`; the defaults suit indoor lidars at ≈ 0.1–1 m between scans."""

    max_iterations: int = Field(40, ge=1, description="Gauss–Newton iterations at most")
    initial_max_distance_m: float = Field(
        1.0, gt=0.0, description="correspondence gate of the first iteration (m)"
    )
    max_distance_m: float = Field(
        0.2, gt=0.0, description="correspondence gate the schedule shrinks to (m)"
    )
    gate_decay: float = Field(0.7, gt=0.0, le=1.0, description="gate factor per iteration")
    huber_m: float = Field(0.05, gt=0.0, description="Huber loss threshold on residuals (m)")
    normal_neighbours: int = Field(7, ge=3, description="reference points used to fit each normal")
    normal_radius_m: float = Field(
        0.6, gt=0.0, description="neighbours farther than this do not count for a normal"
    )
    max_normal_spread: float = Field(
        0.3,
        gt=0.0,
        le=1.0,
        description="drop normals whose neighbourhood is this round (√(λmin/λmax))",
    )
    voxel_m: float = Field(
        0.0, ge=0.0, description="keep one new-scan point per voxel of this size (0: all)"
    )
    tolerance: float = Field(1e-6, gt=0.0, description="stop when the step is this small")
    min_correspondences: int = Field(25, ge=3, description="fewer: a poor match")
    min_overlap: float = Field(
        0.2, ge=0.0, le=1.0, description="fewer of the new points matched: a poor match"
    )
    max_rms_m: float = Field(0.08, gt=0.0, description="larger inlier RMS: a poor match")
    min_information_ratio: float = Field(
        1e-3,
        gt=0.0,
        description="smallest/largest eigenvalue of H (θ scaled by 1 m) below this: degenerate",
    )
    max_deviation_m: float = Field(
        1.0, gt=0.0, description="farther from the seed than this: a poor match (m)"
    )
    odometry_gate: float = Field(
        0.0,
        ge=0.0,
        description="a match farther from the odometry increment than this Mahalanobis "
        "distance² (over both covariances) is poor: a wrong match in a repetitive place "
        "(0: no check)",
    )
    odometry_outlier_ratio: float = Field(
        0.0,
        ge=0.0,
        description="a match whose heading differs from the odometry's by more than this many "
        "times the median of the recent differences (each over the odometry's σθ) is poor: a "
        "wrong match in a repetitive place, judged on the log's own odometry (0: no check)",
    )
    local_map_m: float = Field(
        0.0,
        ge=0.0,
        description="match against the scans along this much of the last path, placed at "
        "their matched poses (lineslam.frontend.local_map); 0: the previous scan only",
    )
    local_map_scans: int = Field(20, ge=1, description="at most this many scans in the map")
    local_map_voxel_m: float = Field(
        0.05, ge=0.0, description="the local map keeps one point per voxel of this size (m)"
    )
    max_deviation_deg: float = Field(
        25.0, gt=0.0, description="farther from the seed's heading than this: a poor match"
    )
    prior_scale: float = Field(
        4.0,
        gt=0.0,
        description="with a seed covariance Q, the prior is N(seed, prior_scale·Q): a weak "
        "prior only steers directions the scans leave unconstrained",
    )
    covariance_scale: float = Field(
        4.0, gt=0.0, description="multiplies the reported covariance (σ² H⁻¹ is optimistic)"
    )
    correspondence_exponent: float = Field(
        0.0,
        ge=0.0,
        le=2.0,
        description="the covariance is also multiplied by (n / 200)^this, n the correspondences: "
        "1 undoes the 1/n of H⁻¹ (neighbouring beams' errors are correlated, so more points "
        "do not make a match proportionally better; 0: off)",
    )
    min_sigma_xy_m: float = Field(0.005, ge=0.0, description="floor of the x, y σ (m)")
    min_sigma_theta_deg: float = Field(0.1, ge=0.0, description="floor of the θ σ")
    xy_per_m: float = Field(
        0.0, ge=0.0, description="the x, y σ floor grows by this per metre of the increment"
    )
    theta_per_rad_deg: float = Field(
        0.0, ge=0.0, description="the θ σ floor grows by this (deg) per radian turned"
    )
    theta_per_m_deg: float = Field(
        0.0, ge=0.0, description="the θ σ floor grows by this (deg) per metre of the increment"
    )
    disagreement_confidence: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="with a seed covariance Q: when the match and the seed disagree beyond this "
        "χ²(3) quantile (D² = dᵀ(C + Q)⁻¹d), C is scaled by D²/3 so it covers the disagreement "
        "(0: off)",
    )


@cache
def _small_gicp() -> Any:
    """small_gicp (a core dependency), or None in an environment installed without it."""
    try:
        import small_gicp
    except ImportError:
        return None
    return small_gicp


class NearestIndex:
    """Exact nearest-neighbour queries over 2D points.

    small_gicp's k-d tree (points as z = 0 in 3D, one thread) answers a scan's queries about
    3× faster than scipy's cKDTree at scan sizes (≈ 15 µs vs 45 µs for 180 points; its per-call
    overhead is smaller), and a tree costs 5 µs to build instead of 19 µs. Both searches are
    exact and both compute d² = Δx² + Δy², so neighbours and distances are the same;
    ``use_small_gicp=False`` (or small_gicp missing) selects cKDTree.
    """

    def __init__(self, points: FloatArray, use_small_gicp: bool = True) -> None:
        self.size = int(points.shape[0])
        lib = _small_gicp() if use_small_gicp else None
        self._sg: Any = None
        self._ck: cKDTree | None = None
        if lib is not None and self.size > 0:
            self._sg = lib.KdTree(_lift(points), num_threads=1)
        else:
            self._ck = cKDTree(points if self.size else np.zeros((1, 2)))

    def nearest(self, queries: FloatArray, gate: float) -> tuple[IntArray, NDArray[np.bool_]]:
        """Index of each query's nearest point, and whether it is closer than ``gate``.

        ``queries`` are (n, 3) with z = 0 (see :func:`_lift`), the form the ICP loop keeps.
        """
        if self._sg is not None:
            idx, d2 = self._sg.batch_knn_search(queries, 1, num_threads=1)
            return idx.reshape(-1), d2.reshape(-1) < gate * gate
        assert self._ck is not None
        dist, idx = self._ck.query(queries[:, :2], k=1, distance_upper_bound=gate)
        return idx, np.isfinite(dist)

    def k_nearest(self, queries: FloatArray, k: int) -> tuple[FloatArray, IntArray]:
        """Distances (n, k) and indices (n, k) of each query's k nearest points, nearest first."""
        if self._sg is not None:
            idx, d2 = self._sg.batch_knn_search(_lift(queries), k, num_threads=1)
            return np.sqrt(d2), np.asarray(idx, dtype=np.intp)
        assert self._ck is not None
        dist, idx = self._ck.query(queries, k=k)
        return dist.reshape(-1, k), idx.reshape(-1, k)


def _lift(points: FloatArray) -> FloatArray:
    """(n, 2) points as (n, 3) with z = 0, the form small_gicp takes."""
    out = np.zeros((points.shape[0], 3))
    out[:, :2] = points
    return out


@dataclass(frozen=True)
class ReferenceScan:
    """A scan prepared as an ICP target: points with fitted normals and a k-d tree."""

    points: FloatArray  # (k, 2) base frame, only those with a good normal
    normals: FloatArray  # (k, 2) unit
    tree: NearestIndex
    #: (k, 3) rows (n_x, n_y, n·q): a point's residual is (n_x, n_y)·p − n·q, one gather.
    lines: FloatArray

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class IcpResult:
    """One scan match: the increment, its covariance, and how trustworthy it is."""

    delta: FloatArray  # (3,) later pose in the earlier pose's frame
    covariance: FloatArray  # (3, 3)
    ok: bool
    reason: str  # "" when ok
    iterations: int
    correspondences: int
    overlap: float
    rms_m: float


def prepare_reference(
    points: FloatArray, params: IcpParams, use_small_gicp: bool = True
) -> ReferenceScan:
    """Fit a normal to each point's neighbourhood (closed-form 2×2 PCA, all points at once).

    A point keeps its normal only when enough neighbours lie within ``normal_radius_m`` and the
    neighbourhood is elongated (a wall, not a corner or clutter): point-to-line residuals with
    a wrong normal would pull the match sideways. ``use_small_gicp``: see :class:`NearestIndex`.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    k = min(params.normal_neighbours, pts.shape[0])
    if k < 3:
        empty = np.zeros((0, 2))
        return ReferenceScan(empty, empty, NearestIndex(empty, use_small_gicp), np.zeros((0, 3)))
    dist, idx = NearestIndex(pts, use_small_gicp).k_nearest(pts, k)
    w = (dist <= params.normal_radius_m).astype(float)  # (n, k)
    count = _row_sums(w)
    # Neighbours as complex offsets from their query point (the sums stay small and exact
    # enough in one pass): with W = Σw, the centred scatter gives
    # C = Σ w z² − (Σ w z)² / W = (S_xx − S_yy) + 2i S_xy and S_xx + S_yy = Σ w |z|² − |Σ w z|² / W.
    z = pts[:, 0] + 1j * pts[:, 1]
    local = z[idx]
    local -= z[:, None]
    weighted = local * w
    s1 = _row_sums(weighted)
    mean = s1 / np.maximum(count, 1.0)
    c = _row_sums(weighted * local)
    c -= s1 * mean
    trace = _row_sums(weighted.real * local.real + weighted.imag * local.imag)
    trace -= (s1 * mean.conj()).real
    # Eigenvalues of [[S_xx, S_xy], [S_xy, S_yy]]: (trace ± |C|) / 2. The line direction is at
    # angle α = ½ arg C; the normal is perpendicular to it.
    root = np.abs(c)
    lam_max = trace + root  # both eigenvalues ×2: only their ratio matters below
    lam_min = np.maximum(trace - root, 0.0)
    alpha = 0.5 * np.angle(c)
    normals = np.column_stack([-np.sin(alpha), np.cos(alpha)])
    # √(λmin / λmax) ≤ max_normal_spread, without the division.
    good = (count >= 3) & (lam_max > 0.0) & (lam_min <= params.max_normal_spread**2 * lam_max)
    # compress: the rows pts[good] selects, without boolean indexing's per-row copies.
    ref_pts = np.compress(good, pts, axis=0)
    ref_normals = np.compress(good, normals, axis=0)
    lines = np.empty((ref_pts.shape[0], 3))
    lines[:, :2] = ref_normals
    lines[:, 2] = np.einsum("ij,ij->i", ref_normals, ref_pts)
    return ReferenceScan(ref_pts, ref_normals, NearestIndex(ref_pts, use_small_gicp), lines)


def _row_sums(values: NDArray[Any]) -> NDArray[Any]:
    """``values.sum(axis=1)`` of an (n, k) array, bit for bit, by columns: numpy reduces each
    short row on its own (a slow inner loop per row), here the same additions run down the
    columns. The order is numpy's pairwise summation for short rows: sequential for fewer
    than 8 reals; for 4–7 complex values the first four in two pairs, then the rest in turn.
    Other shapes go to numpy."""
    k = values.shape[1]
    if values.dtype == np.float64 and 1 <= k < 8:
        total = values[:, 0].copy()
        for j in range(1, k):
            total += values[:, j]
        return total
    if values.dtype == np.complex128 and 4 <= k < 8:
        total = values[:, 0] + values[:, 1]
        total += values[:, 2] + values[:, 3]
        for j in range(4, k):
            total += values[:, j]
        return total
    return np.asarray(values.sum(axis=1))


_NAN = float("nan")
_TWO_PI = 2.0 * math.pi


def _wrap(angle: float) -> float:
    """:func:`lineslam.geometry.wrap_angle` of one float (the same formula, Python's % is the
    same floored modulo as np.mod)."""
    return math.pi - (math.pi - angle) % _TWO_PI


def floor_covariance(u: FloatArray, params: IcpParams) -> FloatArray:
    """The floor added to the scaled Hessian covariance of increment ``u``: σ_xy = min_sigma_xy_m
    + xy_per_m·d, σ_θ = min_sigma_theta_deg + theta_per_rad_deg·|Δθ| + theta_per_m_deg·d (d the
    distance of the increment). The growth terms are the calibrated model's (lineslam.calibration):
    matching errors grow with the step, which the Hessian of one match does not show."""
    d = float(np.hypot(u[0], u[1]))
    s_xy = params.min_sigma_xy_m + params.xy_per_m * d
    s_th = math.radians(
        params.min_sigma_theta_deg
        + params.theta_per_rad_deg * abs(float(wrap_angle(u[2])))
        + params.theta_per_m_deg * d
    )
    return np.diag([s_xy**2, s_xy**2, s_th**2])


def _voxel_subsample(points: FloatArray, voxel: float) -> FloatArray:
    if voxel <= 0.0 or points.shape[0] == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _poor(delta: FloatArray, reason: str, it: int, n: int, overlap: float, rms: float) -> IcpResult:
    return IcpResult(delta, np.full((3, 3), np.nan), False, reason, it, n, overlap, rms)


def icp(
    reference: ReferenceScan,
    points: FloatArray,
    seed: FloatArray | None,
    params: IcpParams,
    seed_covariance: FloatArray | None = None,
) -> IcpResult:
    """Point-to-line ICP of ``points`` (new scan, its base frame) onto ``reference``.

    ``seed`` is the initial increment (wheel odometry; zeros when None). With
    ``seed_covariance`` Q the seed is also a prior: each Gauss–Newton step minimizes
    Σ w_i e_i² / σ² + (u − seed)ᵀ (k Q)⁻¹ (u − seed), k = ``prior_scale``, so directions the
    scans do not constrain (along a featureless corridor) follow the odometry instead of
    sliding, while the constrained ones (heading, lateral offset) come from the scans; the
    covariance is then ``covariance_scale`` · (Λ_icp + (k Q)⁻¹)⁻¹. Bounded by
    ``max_iterations``; never raises for poor data, it returns ``ok = False`` with a reason.
    """
    u = np.zeros(3) if seed is None else np.array(seed, dtype=float).reshape(3)
    u0 = u.copy()
    prior = (
        None
        if seed_covariance is None
        else np.linalg.inv(params.prior_scale * np.asarray(seed_covariance, dtype=float))
    )
    src = _voxel_subsample(np.asarray(points, dtype=float).reshape(-1, 2), params.voxel_m)
    n_src = src.shape[0]
    if len(reference) < params.min_correspondences or n_src < params.min_correspondences:
        return _poor(u, "too few points", 0, 0, 0.0, float("nan"))
    gate = max(params.initial_max_distance_m, params.max_distance_m)
    # Homogeneous source points (x, y, 1): one 3×5 product moves them into the lifted (x, y, 0)
    # form the tree takes (columns 0–2) and gives R'(θ)p for the θ column of the Jacobian
    # (columns 3–4); each column is the same sum as in two separate products.
    src_h = np.ones((n_src, 3))
    src_h[:, :2] = src
    x, y, theta = u.tolist()
    x0, y0, theta0 = x, y, theta
    prior_rows = None if prior is None else prior.tolist()
    it = 0
    e_all, match = np.zeros(0), np.zeros(0, dtype=bool)
    moments: list[list[float]] = []
    sigma2 = 1.0
    for it in range(1, params.max_iterations + 1):
        c, s = math.cos(theta), math.sin(theta)
        both = src_h @ np.array([[c, s, 0.0, -s, c], [-s, c, 0.0, -c, -s], [x, y, 0.0, 0.0, 0.0]])
        idx, match = reference.tree.nearest(both[:, :3], gate)
        n = int(np.count_nonzero(match))
        if n < params.min_correspondences:
            return _poor(np.array([x, y, theta]), "too few correspondences", it, n, n / n_src, _NAN)
        moments, e_all = _normal_moments(reference, both, idx, match, params.huber_m)
        sigma2 = max(moments[3][3] / max(n - 3, 1), 1e-8)
        # Λ_icp = Jᵀ W J / σ² and the gradient, element by element in floats (as numpy would).
        lhs = [[m / sigma2 for m in row[:3]] for row in moments[:3]]
        grad = [row[3] / sigma2 for row in moments[:3]]
        if prior is not None and prior_rows is not None:
            lhs = [
                [a + b for a, b in zip(r, q, strict=True)]
                for r, q in zip(lhs, prior_rows, strict=True)
            ]
            pull = (prior @ np.array([x - x0, y - y0, _wrap(theta - theta0)])).tolist()
            grad = [g + p for g, p in zip(grad, pull, strict=True)]
        solved = _solve3(lhs, grad)
        if solved is None:
            return _poor(
                np.array([x, y, theta]), "singular normal equations", it, n, n / n_src, _NAN
            )
        dx, dy, dt = solved
        x, y, theta = x - dx, y - dy, _wrap(theta - dt)
        small = max(abs(dx), abs(dy), abs(dt)) < params.tolerance
        if small and gate <= params.max_distance_m:
            break
        # Converged at a coarse gate: jump to the fine one; else shrink the gate.
        gate = (
            params.max_distance_m if small else max(params.max_distance_m, gate * params.gate_decay)
        )
    info = np.array([r[:3] for r in moments[:3]]) / sigma2
    return _judge(
        np.array([x, y, theta]), u0, e_all[match], n_src, info, prior, it, params, seed_covariance
    )


def _solve3(lhs: list[list[float]], rhs: list[float]) -> list[float] | None:
    """x with lhs · x = rhs (LAPACK's dgesv, as ``np.linalg.solve`` calls it, without its
    wrapper's per-call checks); None when lhs is singular."""
    _, _, solution, info = _dgesv(lhs, rhs)
    if info != 0:
        return None
    return list(solution.tolist())


def _normal_moments(
    reference: ReferenceScan,
    both: FloatArray,
    idx: IntArray,
    match: NDArray[np.bool_],
    huber_m: float,
) -> tuple[list[list[float]], FloatArray]:
    """Huber-weighted Σ w r rᵀ over the rows r = (∂e/∂t_x, ∂e/∂t_y, ∂e/∂θ, e) of one
    iteration (a 4×4 nested list: Jᵀ W J, Jᵀ W e and Σ w e²), and every point's residual e.

    ``both``: the moved points (x, y, 0) and R'(θ)p of each source point (n, 5).
    e = n·(R p + t − q) and ∂e/∂θ = n · R'(θ) p. Every point gets a row and unmatched ones
    weight 0: cheaper than selecting the matched ones (three boolean gathers), and zero
    terms leave the sums unchanged.
    """
    lines = reference.lines.take(idx, axis=0, mode="clip")  # cKDTree marks misses by k
    nx, ny = lines[:, 0], lines[:, 1]
    rows = np.empty((both.shape[0], 4))
    rows[:, :2] = lines[:, :2]
    d_theta = rows[:, 2]
    np.multiply(nx, both[:, 3], out=d_theta)
    d_theta += ny * both[:, 4]
    e_all = rows[:, 3]
    np.multiply(nx, both[:, 0], out=e_all)
    e_all += ny * both[:, 1]
    e_all -= lines[:, 2]
    # Huber weights: 1 inside the threshold, h / |e| outside (exactly 1.0 at |e| = h).
    wts = np.abs(e_all)
    np.maximum(wts, huber_m, out=wts)
    np.divide(huber_m, wts, out=wts)
    wts *= match
    return (rows.T @ (rows * wts[:, None])).tolist(), e_all


def _judge(
    u: FloatArray,
    u0: FloatArray,
    e: FloatArray,
    n_src: int,
    info: FloatArray,
    prior: NDArray[np.floating[Any]] | None,
    it: int,
    params: IcpParams,
    seed_covariance: FloatArray | None = None,
) -> IcpResult:
    """The converged match's quality checks and covariance (``e``: the matched residuals)."""
    n = int(e.shape[0])
    overlap = n / n_src
    rms = math.sqrt(float(np.mean(e * e))) if n else float("nan")
    if overlap < params.min_overlap:
        return _poor(u, "small overlap", it, n, overlap, rms)
    if rms > params.max_rms_m:
        return _poor(u, "large residuals", it, n, overlap, rms)
    if prior is None:
        eig = np.linalg.eigvalsh(info)
        if not eig[-1] > 0.0 or eig[0] / eig[-1] < params.min_information_ratio:
            return _poor(u, "degenerate geometry", it, n, overlap, rms)
    dev = u - u0
    if float(np.hypot(dev[0], dev[1])) > params.max_deviation_m or abs(
        float(wrap_angle(dev[2]))
    ) > math.radians(params.max_deviation_deg):
        return _poor(u, "far from the seed", it, n, overlap, rms)
    scale = params.covariance_scale
    if params.correspondence_exponent > 0.0:
        scale *= (n / REFERENCE_CORRESPONDENCES) ** params.correspondence_exponent
    cov = scale * np.linalg.inv(info if prior is None else info + prior)
    cov = 0.5 * (cov + cov.T) + floor_covariance(u, params)
    if seed_covariance is not None and params.disagreement_confidence > 0.0:
        cov = cov * disagreement_inflation(
            dev, cov, np.asarray(seed_covariance, dtype=float), params.disagreement_confidence
        )
    return IcpResult(u, cov, True, "", it, n, overlap, rms)


@lru_cache(maxsize=8)
def _chi2_3(confidence: float) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(confidence, 3))


def disagreement_inflation(
    difference: FloatArray, covariance: FloatArray, seed_covariance: FloatArray, confidence: float
) -> float:
    """The factor f ≥ 1 on a match's covariance C when it disagrees with its seed (odometry,
    covariance Q) by D² = dᵀ(C + Q)⁻¹d beyond the χ²(3) ``confidence`` quantile: the f with
    dᵀ(f C + Q)⁻¹d = 3, so the disagreement becomes an ordinary one. A gross mismatch (a wrong
    local minimum, 10–20° off on CSAIL) then comes with a covariance that lets the map correct
    it, instead of a few tenths of a degree; where it is the odometry that is off, the match
    keeps its estimate and only loses some weight. 1 when they agree."""
    from scipy.linalg import eigh
    from scipy.optimize import brentq

    d = np.asarray(difference, dtype=float).copy()
    d[2] = float(wrap_angle(d[2]))
    c = np.asarray(covariance, dtype=float)
    q = np.asarray(seed_covariance, dtype=float)
    if float(d @ np.linalg.solve(c + q, d)) <= _chi2_3(confidence):
        return 1.0
    # Generalized eigenbasis: Vᵀ Q V = I, Vᵀ C V = Λ, so dᵀ(fC + Q)⁻¹d = Σ z²/(fλ + 1).
    lam, v = eigh(c, q)
    z2 = (v.T @ d) ** 2
    lam = np.maximum(lam, 1e-300)

    def excess(f: float) -> float:
        return float(np.sum(z2 / (f * lam + 1.0))) - 3.0

    high = max(1.0, float(np.sum(z2 / lam)) / 3.0)  # excess(high) ≤ 0
    if excess(high) > 0.0 or excess(1.0) <= 0.0:
        return high
    return float(brentq(excess, 1.0, high, xtol=1e-9, rtol=1e-9))
