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
caller falls back to the odometry for that step; such scans are not added to the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from lineslam.errors import require
from lineslam.geometry import between, compose, wrap_angle

FloatArray = NDArray[np.float64]


class ScanToMapParams(BaseModel):
    """Parameters of :class:`ScanToMapMatcher`; defaults chosen on the development buildings."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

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
    seed: Literal["odometry", "icp"] = Field(
        "odometry",
        description="seed of the match: the odometry increment, or lineslam's scan-to-scan ICP "
        "(itself seeded by the odometry) for logs with large motions between scans",
    )
    fuse_odometry: bool = Field(
        True, description="fuse with the odometry increment (degenerate directions follow it)"
    )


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
    ) -> MatchResult:
        """Register ``points`` (base frame) seeded by ``u_seed`` (default: the odometry
        increment ``u_odom``), fused with the odometry increment when it has a covariance."""
        if self.pose is None:
            self.start(points)
            return MatchResult(
                np.asarray(u_odom, float), np.full((3, 3), np.nan), False, "first", 0
            )
        p = self.params
        u_odom = np.asarray(u_odom, dtype=float)
        seed = compose(self.pose, u_odom if u_seed is None else np.asarray(u_seed, dtype=float))
        if len(points) < p.min_inliers or self._map.size() == 0:
            return self._fallback(u_odom, "too few points", 0)
        cloud = self._cloud(points)
        result = self._lib.align(
            self._map,
            cloud,
            _se2_matrix(seed),
            max_correspondence_distance=p.max_correspondence_m,
            max_iterations=p.max_iterations,
        )
        inliers = int(result.num_inliers)
        if inliers < 2 * p.min_inliers:  # every point counts twice (two layers)
            return self._fallback(u_odom, "too few inliers", inliers)
        matched = _se2_of(np.asarray(result.T_target_source))
        u_match = between(self.pose, matched)
        dev = between(u_odom if u_seed is None else np.asarray(u_seed, dtype=float), u_match)
        if float(np.hypot(dev[0], dev[1])) > p.max_deviation_m or abs(
            float(wrap_angle(dev[2]))
        ) > math.radians(p.max_deviation_deg):
            return self._fallback(u_odom, "far from the seed", inliers)
        # H is over small_gicp's right perturbation (rx, ry, rz, tx, ty, tz) of the new pose;
        # a right perturbation of the new pose is one of the increment: same block.
        h = np.asarray(result.H, dtype=float)[np.ix_([3, 4, 2], [3, 4, 2])]
        info = self._information(h, u_match)  # over δ: u = u_match ⊕ δ
        u, cov_delta = u_match, np.linalg.inv(info)
        if p.fuse_odometry and q_odom is not None:
            # Q is over (x, y, θ) of u; over δ it is J⁻¹ Q J⁻ᵀ, J = diag(R(θ), 1).
            j_inv = _body_jacobian(u_match).T
            q_inv = np.linalg.inv(j_inv @ np.asarray(q_odom, dtype=float) @ j_inv.T)
            cov_delta = np.linalg.inv(info + q_inv)
            d = between(u_match, u_odom)  # the odometry increment seen from the match
            d[2] = float(wrap_angle(d[2]))
            u = compose(u_match, cov_delta @ (q_inv @ d))
        j = _body_jacobian(u)
        cov = j @ cov_delta @ j.T
        cov = 0.5 * (cov + cov.T)
        self.pose = compose(self.pose, u)
        self._map.insert(cloud, _se2_matrix(self.pose))
        return MatchResult(u, cov, True, "", inliers)

    def _information(self, h: FloatArray, u: FloatArray) -> FloatArray:
        """Λ = (hessian_scale · H⁻¹ + floor)⁻¹, robust to a singular H (degenerate scans)."""
        p = self.params
        floor = self.floor_covariance(u)
        h = 0.5 * (h + h.T)
        w, v = np.linalg.eigh(h)
        w = np.maximum(w, 1e-9)
        cov = p.hessian_scale * (v / w) @ v.T + floor
        return np.asarray(np.linalg.inv(cov))

    def _fallback(self, u_odom: FloatArray, reason: str, inliers: int) -> MatchResult:
        assert self.pose is not None
        self.pose = compose(self.pose, u_odom)
        return MatchResult(u_odom, np.full((3, 3), np.nan), False, reason, inliers)
