"""Scan-to-map matching: each scan registered against a local map of the recent scans.

Scan-to-scan ICP accumulates the error of every match; registering each scan against a local
map built from the last scans placed at their estimated poses does not (the map holds many
views of each wall, so one poor scan does not move the next match), which is why KISS-ICP and
most lidar odometries work this way. The engine is small_gicp's VGICP (Koide et al. 2024): the
local map is a ``GaussianVoxelMap`` (one Gaussian per voxel, voxels untouched for
``horizon_scans`` insertions forgotten), each scan a point cloud with per-point covariances.

2D in a 3D library: a scan's points (x, y) are copied to z = ±``layer_offset_m``, so that each
point's neighbourhood has a finite spread in z; the result is projected on SE(2) (x, y and the
yaw of the rotation), and only the (x, y, yaw) block of small_gicp's Hessian is used.

Seed and prior: the match starts at the previous pose ⊕ the wheel-odometry increment. Along a
featureless corridor the scans do not fix the motion along the walls; there the Hessian has a
small eigenvalue and the match may slide. The increment is therefore fused with the odometry
increment in information form, u = Σ (Λ_match u_match + Q⁻¹ u_odom), Σ = (Λ_match + Q⁻¹)⁻¹:
the directions the scans fix come from the scans, the degenerate one from the odometry.

Covariance. Λ_match = H / ``hessian_scale`` plus a floor growing with the step (the Hessian of
a registration is optimistic: neighbouring beams' errors are correlated, correspondences are
estimated; Censi 2007). The scale and floor were calibrated on the development logs against
their references (sources/recommended.py lists the measurements).

The matcher keeps its own pose (its dead reckoning, in its own frame); the filter only uses its
increments. Poor matches (few inliers, far from the seed) are reported ``ok = False`` and the
caller falls back to the seed for that step (ICP's increment when seeded by ICP, else the
odometry's); such scans are not added to the map.

Seeds. VGICP's basin is about a voxel wide: from a wheel odometry that is 5–10° off per step
(Intel) it stays near the seed. ``seed = "icp"`` starts from scan-to-scan ICP instead, and
``"both"`` from both, keeping the match that covers more of the scan (or, with
``odometry_gate``, first the one the odometry agrees with). On Intel's 180-beam scans even a
well-seeded VGICP step is worse than ICP's (issue 11), so the laser default is ICP against a
local point map (lineslam.frontend.local_map) and this matcher an option.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from lineslam.errors import require
from lineslam.geometry import between, compose, wrap_angle
from lineslam.settings import Settings

FloatArray = NDArray[np.float64]


class ScanToMapParams(Settings):
    """Parameters of :class:`ScanToMapMatcher`; defaults chosen on the development buildings."""

    voxel_m: float = Field(0.3, gt=0.0, description="local map voxel size (m)")
    downsampling_m: float = Field(0.05, ge=0.0, description="scan voxel downsampling (m)")
    neighbours: int = Field(10, ge=3, description="neighbours for each point's covariance")
    horizon_scans: int = Field(
        100, ge=1, description="voxels not updated for this many inserted scans are forgotten"
    )
    layer_offset_m: float = Field(0.1, gt=0.0, description="the ±z copies of the 2D points (m)")
    max_correspondence_m: float = Field(1.0, gt=0.0, description="correspondence distance (m)")
    max_iterations: int = Field(30, ge=1)
    min_inliers: int = Field(40, ge=3, description="fewer matched points: a poor match")
    max_deviation_m: float = Field(1.0, gt=0.0, description="farther from the seed: poor (m)")
    max_deviation_deg: float = Field(25.0, gt=0.0, description="turned away from the seed: poor")
    hessian_scale: float = Field(
        1.0, gt=0.0, description="the covariance is hessian_scale · H⁻¹ + the floor below"
    )
    sigma_xy_m: float = Field(0.01, ge=0.0, description="σ floor per step (m)")
    sigma_theta_deg: float = Field(0.25, ge=0.0, description="σ floor per step (deg)")
    xy_per_m: float = Field(0.01, ge=0.0, description="σ floor growth per metre moved")
    theta_per_rad_deg: float = Field(0.5, ge=0.0, description="σ floor growth per radian turned")
    seed: Literal["odometry", "icp", "both"] = Field(
        "odometry",
        description="seed of the match: the odometry increment, lineslam's scan-to-scan ICP "
        "(itself seeded by the odometry) for logs with large motions between scans, or both "
        "(the better-fitting of the two matches is kept)",
    )
    fuse: Literal["odometry", "seed", "none"] = Field(
        "odometry",
        description="fuse the match with the odometry increment (degenerate directions follow "
        "it), with the seed's (ICP's when seeded by ICP), or with nothing",
    )
    odometry_gate: float = Field(
        0.0,
        ge=0.0,
        description="Mahalanobis distance² (match + odometry covariance) beyond which the "
        "odometry is an outlier: not fused, and with two seeds the match it agrees with is "
        "preferred (0: always fused)",
    )
    prefer_odometry_agreement: bool = Field(
        True,
        description="with two seeds, prefer the match the odometry agrees with (else the one "
        "matching more of the scan)",
    )
    max_seed_disagreement: float = Field(
        0.0,
        ge=0.0,
        description="the match farther from the seed than this Mahalanobis distance² (over "
        "the sum of both covariances) is poor and the seed is used (0: no check)",
    )


@dataclass(frozen=True)
class _Candidate:
    """One VGICP alignment: where it started, where it ended, its information, its fit."""

    u_start: FloatArray
    u_match: FloatArray
    info: FloatArray
    inliers: int
    error: float


@dataclass(frozen=True)
class MatchResult:
    """One scan registered: the increment since the previous scan, its covariance, quality."""

    delta: FloatArray  # (3,) this scan's pose in the previous one's frame
    covariance: FloatArray  # (3, 3)
    ok: bool
    reason: str  # "" when ok
    inliers: int


def _se2_matrix(pose: FloatArray) -> FloatArray:
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = pose[:2]
    return out


def _se2_of(matrix: FloatArray) -> FloatArray:
    return np.array([matrix[0, 3], matrix[1, 3], math.atan2(matrix[1, 0], matrix[0, 0])])


def _body_jacobian(u: FloatArray) -> FloatArray:
    """∂(u ⊕ δ)/∂δ at δ = 0: a body-frame perturbation in the coordinates (x, y, θ) of u."""
    c, s = math.cos(float(u[2])), math.sin(float(u[2]))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _small_gicp() -> Any:
    return require("small_gicp", "scan-to-map")


class ScanToMapMatcher:
    """Registers scans one after another against a local voxel map of the recent ones."""

    def __init__(self, params: ScanToMapParams | None = None) -> None:
        self.params = params or ScanToMapParams()
        self._lib = _small_gicp()
        self._map = self._lib.GaussianVoxelMap(self.params.voxel_m)
        self._map.set_lru(self.params.horizon_scans, 10)
        self.pose: FloatArray | None = None  # the matcher's own dead reckoning

    def _cloud(self, points: FloatArray) -> Any:
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        z = self.params.layer_offset_m
        layered = np.vstack(
            [
                np.column_stack([pts, np.full(len(pts), -z)]),
                np.column_stack([pts, np.full(len(pts), z)]),
            ]
        )
        cloud, _ = self._lib.preprocess_points(
            layered,
            downsampling_resolution=self.params.downsampling_m,
            num_neighbors=self.params.neighbours,
        )
        return cloud

    def start(self, points: FloatArray) -> None:
        """The first scan: it founds the map at the matcher's origin."""
        self.pose = np.zeros(3)
        if len(points) >= 3:
            self._map.insert(self._cloud(points), _se2_matrix(self.pose))

    def floor_covariance(self, u: FloatArray) -> FloatArray:
        """The per-step floor of the covariance, growing with distance and turn."""
        p = self.params
        d = float(np.hypot(u[0], u[1]))
        s_xy = p.sigma_xy_m + p.xy_per_m * d
        s_th = math.radians(p.sigma_theta_deg + p.theta_per_rad_deg * abs(float(u[2])))
        return np.diag([s_xy**2, s_xy**2, s_th**2])

    def match(
        self,
        points: FloatArray,
        u_odom: FloatArray,
        q_odom: FloatArray | None,
        u_seed: FloatArray | None = None,
        q_seed: FloatArray | None = None,
    ) -> MatchResult:
        """Register ``points`` (base frame) seeded by ``u_seed`` (default: the odometry
        increment ``u_odom``), fused with the seed when it has a covariance (``q_seed``, or
        ``q_odom`` for the odometry seed). A poor match falls back to the seed."""
        u_odom = np.asarray(u_odom, dtype=float)
        if u_seed is None:
            u_prior, q_prior = u_odom, q_odom
        else:
            u_prior, q_prior = np.asarray(u_seed, dtype=float), q_seed
        u_fuse, q_fuse = (u_odom, q_odom) if self.params.fuse == "odometry" else (u_prior, q_prior)
        if self.pose is None:
            self.start(points)
            return MatchResult(u_prior, np.full((3, 3), np.nan), False, "first", 0)
        p = self.params
        if len(points) < p.min_inliers or self._map.size() == 0:
            return self._fallback(u_prior, "too few points", 0)
        cloud = self._cloud(points)
        seeds = [u_prior]
        if p.seed == "both" and u_seed is not None:
            seeds.append(u_odom)
        best, odometry_agrees = self._best_alignment(cloud, seeds, u_odom, q_odom)
        inliers, u_match, info = best.inliers, best.u_match, best.info
        if inliers < 2 * p.min_inliers:  # every point counts twice (two layers)
            return self._fallback(u_prior, "too few inliers", inliers)
        dev = between(best.u_start, u_match)
        dev[2] = float(wrap_angle(dev[2]))
        if float(np.hypot(dev[0], dev[1])) > p.max_deviation_m or abs(dev[2]) > math.radians(
            p.max_deviation_deg
        ):
            return self._fallback(u_prior, "far from the seed", inliers)
        u, cov_delta = u_match, np.linalg.inv(info)
        if p.max_seed_disagreement > 0.0 and q_prior is not None:
            d, q_delta = self._seen_from(u_match, u_prior, q_prior)
            if float(d @ np.linalg.solve(q_delta + cov_delta, d)) > p.max_seed_disagreement:
                return self._fallback(u_prior, "disagrees with the seed", inliers)
        if p.fuse == "odometry" and p.odometry_gate > 0.0 and not odometry_agrees:
            q_fuse = None  # an odometry outlier (slip, a poor heading) is not fused
        if p.fuse != "none" and q_fuse is not None:
            d, q_delta = self._seen_from(u_match, u_fuse, q_fuse)
            q_inv = np.linalg.inv(q_delta)
            cov_delta = np.linalg.inv(info + q_inv)
            u = compose(u_match, cov_delta @ (q_inv @ d))
        j = _body_jacobian(u)
        cov = j @ cov_delta @ j.T
        cov = 0.5 * (cov + cov.T)
        self.pose = compose(self.pose, u)
        self._map.insert(cloud, _se2_matrix(self.pose))
        return MatchResult(u, cov, True, "", inliers)

    def _align(self, cloud: Any, u_start: FloatArray) -> _Candidate:
        """VGICP from the increment ``u_start``: the matched increment and its information."""
        assert self.pose is not None
        result = self._lib.align(
            self._map,
            cloud,
            _se2_matrix(compose(self.pose, u_start)),
            max_correspondence_distance=self.params.max_correspondence_m,
            max_iterations=self.params.max_iterations,
        )
        u_match = between(self.pose, _se2_of(np.asarray(result.T_target_source)))
        # H is over small_gicp's right perturbation (rx, ry, rz, tx, ty, tz) of the new pose;
        # a right perturbation of the new pose is one of the increment: same block.
        h = np.asarray(result.H, dtype=float)[np.ix_([3, 4, 2], [3, 4, 2])]
        info = self._information(h, u_match)  # over δ: u = u_match ⊕ δ
        return _Candidate(u_start, u_match, info, int(result.num_inliers), float(result.error))

    def _odometry_agrees(
        self, c: _Candidate, u_odom: FloatArray, q_odom: FloatArray | None
    ) -> bool:
        """The odometry increment inside the gate of the match (over the sum of both
        covariances): wheels slip and real odometry has heavy tails, so an odometry far
        outside is not fused, and a match far from it is suspect."""
        if q_odom is None:
            return False
        d, q_delta = self._seen_from(c.u_match, u_odom, q_odom)
        cov = q_delta + np.linalg.inv(c.info)
        return float(d @ np.linalg.solve(cov, d)) <= self.params.odometry_gate

    def _best_alignment(
        self, cloud: Any, seeds: list[FloatArray], u_odom: FloatArray, q_odom: FloatArray | None
    ) -> tuple[_Candidate, bool]:
        """VGICP from each seed; the match the odometry agrees with (the one matching more of
        the scan among several, or among none), and whether the odometry agrees with it."""
        ranked = []
        for u in seeds:
            c = self._align(cloud, u)
            agrees = self._odometry_agrees(c, u_odom, q_odom)
            first = agrees if self.params.prefer_odometry_agreement else True
            ranked.append(((first, c.inliers, -c.error), c, agrees))
        _, best, agrees = max(ranked, key=lambda item: item[0])
        return best, agrees

    @staticmethod
    def _seen_from(
        u_match: FloatArray, u_other: FloatArray, q_other: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Another increment seen from the match (δ with u_other = u_match ⊕ δ) and its
        covariance over δ: Q is over (x, y, θ) of u, over δ it is J⁻¹ Q J⁻ᵀ, J = diag(R, 1)."""
        j_inv = _body_jacobian(u_match).T
        d = between(u_match, u_other)
        d[2] = float(wrap_angle(d[2]))
        return d, j_inv @ np.asarray(q_other, dtype=float) @ j_inv.T

    def _information(self, h: FloatArray, u: FloatArray) -> FloatArray:
        """Λ = (hessian_scale · H⁻¹ + floor)⁻¹, robust to a singular H (degenerate scans)."""
        p = self.params
        floor = self.floor_covariance(u)
        h = 0.5 * (h + h.T)
        w, v = np.linalg.eigh(h)
        w = np.maximum(w, 1e-9)
        cov = p.hessian_scale * (v / w) @ v.T + floor
        return np.asarray(np.linalg.inv(cov))

    def _fallback(self, u_seed: FloatArray, reason: str, inliers: int) -> MatchResult:
        assert self.pose is not None
        self.pose = compose(self.pose, u_seed)
        return MatchResult(u_seed, np.full((3, 3), np.nan), False, reason, inliers)
