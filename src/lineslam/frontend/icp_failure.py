"""Gross-failure detection and recovery for the scan matcher: more seeds, a robust score, and a
covariance that widens where a match is weakly supported.

ICP converges to the minimum of the basin its seed lies in. Where the scan and its local map
offer two basins a few degrees apart (a turn into a half-seen room, an outdoor scene of a few
façades), the odometry seed can lie in the wrong one: on the Freiburg campus at step 207 the
odometry-seeded match turns 4.6° too far, at 0.43 of the points within 5 cm of a wall, while
the same cost seeded 10° or 20° to the other side converges to the right increment at 0.57.
The converged cost cannot choose between such results (its weights and correspondences differ
between them); the share of scan points that lie on a reference wall at a fixed distance can:
a wrong rotation leaves the far points off their walls (Fischler & Bolles' consensus, used by
Olson's correlative matcher and most ICP failure checks).

- :func:`inlier_share` — that score: the share of scan points within ``inlier_distance_m``
  (point-to-line, the matcher's own residual) of their nearest reference point.
- :func:`match_with_reseeds` — ICP from the odometry seed and, when that match looks weak (its
  score below ``reseed_below_share``, or its heading far from the seed), from the extra seeds
  (the seed turned by ± ``reseed_deg``, and the last increment as a constant-velocity seed);
  the best-scoring ok result wins, the odometry-seeded one keeps ties within
  ``score_margin`` (the odometry seed is the prior's centre, so it stays the default).
- :func:`support_inflation` — the covariance factor (``low_overlap`` / overlap)^2 for a match
  whose overlap is below ``low_overlap``: measured against the scan-checked references, matches
  at overlap under 0.5 have about twice the median increment NEES and three times the share
  beyond the 99.9% bound of the rest (s3/turns/bins-base.md).

Off by default (the simulator's and MRCLAM's motion inputs are not laser ICP); laser logs get
it from sources/recommended.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from functools import cache

import numpy as np
from pydantic import Field

import lineslam.frontend.icp as icp_module
from lineslam.arrays import FloatArray
from lineslam.frontend.icp import IcpParams, IcpResult, ReferenceScan
from lineslam.geometry import transform_points, wrap_angle
from lineslam.settings import Settings


class IcpRecoveryParams(Settings):
    """Extra seeds, the robust score that chooses between them, and the low-support inflation."""

    reseed_deg: tuple[float, ...] = Field(
        (), description="heading offsets (deg) of the extra seeds, e.g. (-10, 10); (): off"
    )
    constant_velocity_seed: bool = Field(
        False, description="also seed with the last matched increment"
    )
    reseed_below_share: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="try the extra seeds only when the odometry-seeded match has fewer of its "
        "points on a wall than this (1: always)",
    )
    reseed_turned_deg: float = Field(
        0.0,
        ge=0.0,
        description="… or when it turned this much away from its seed (0: no such trigger)",
    )
    reseed_turned_below_share: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="… the turn trigger fires only for a match with fewer of its points on a "
        "wall than this (1: any): a match that lies on its walls is in the right basin even "
        "when it turned far from a poor odometry seed",
    )
    inlier_distance_m: float = Field(
        0.05, gt=0.0, description="a scan point within this of a reference wall is an inlier"
    )
    score_margin: float = Field(
        0.02,
        ge=0.0,
        le=1.0,
        description="another seed's match must score this much higher to replace the odometry's",
    )
    min_winner_share: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="another seed's match replaces the odometry's only with at least this "
        "share of its points on a wall: below, the scene is too poorly seen to tell basins apart",
    )
    other_basin_deg: float = Field(
        0.0,
        ge=0.0,
        description="a match whose heading lies within this of the odometry-seeded one is the "
        "same basin (the difference is convergence noise, not a gross failure) and does not "
        "replace it (0: any may)",
    )
    low_overlap: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="a match whose overlap is below this gets its covariance × "
        "(low_overlap / overlap)²  (0: off)",
    )

    @property
    def reseeding(self) -> bool:
        return bool(self.reseed_deg) or self.constant_velocity_seed


def inlier_share(
    reference: ReferenceScan, points: FloatArray, delta: FloatArray, distance: float
) -> float:
    """The share of ``points`` (new scan, its frame) that, moved by ``delta``, lie within
    ``distance`` of the wall through their nearest reference point (point-to-line, with the
    reference normals: what the matcher itself minimizes). 0 for an empty scan or reference."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(reference) == 0 or pts.shape[0] == 0:
        return 0.0
    moved = transform_points(np.asarray(delta, dtype=float), pts)
    lifted = np.zeros((moved.shape[0], 3))
    lifted[:, :2] = moved
    # A point farther than twice the distance from its nearest reference point is an outlier
    # whatever the normal says (the end of a wall, a corner).
    idx, near = reference.tree.nearest(lifted, 2.0 * distance)
    lines = reference.lines.take(idx, axis=0, mode="clip")
    residual = np.abs(lines[:, 0] * moved[:, 0] + lines[:, 1] * moved[:, 1] - lines[:, 2])
    return float(np.mean(near & (residual < distance)))


def _weak(
    result: IcpResult, seed: FloatArray, share: Callable[[], float], p: IcpRecoveryParams
) -> bool:
    """The odometry-seeded match may sit in a wrong basin: worth trying other seeds.
    ``share`` computes the match's :func:`inlier_share`, only when a trigger needs it."""
    if not result.ok:
        return True
    if p.reseed_below_share > 0.0 and share() < p.reseed_below_share:
        return True
    turned = _heading_gap(result.delta, seed)
    if p.reseed_turned_deg <= 0.0 or turned < math.radians(p.reseed_turned_deg):
        return False
    return p.reseed_turned_below_share >= 1.0 or share() < p.reseed_turned_below_share


def _other_basin(result: IcpResult, first: IcpResult, p: IcpRecoveryParams) -> bool:
    if p.other_basin_deg <= 0.0 or not first.ok:
        return True
    return _heading_gap(result.delta, first.delta) >= math.radians(p.other_basin_deg)


def _heading_gap(a: FloatArray, b: FloatArray) -> float:
    """|θ_a − θ_b| wrapped (rad) between two increments."""
    return abs(float(wrap_angle(float(a[2]) - float(b[2]))))


def extra_seeds(
    seed: FloatArray, last_increment: FloatArray | None, p: IcpRecoveryParams
) -> list[FloatArray]:
    """The seed turned by each of ``reseed_deg``, and the constant-velocity seed."""
    out = []
    for offset in p.reseed_deg:
        s = np.array(seed, dtype=float)
        s[2] = float(wrap_angle(s[2] + math.radians(offset)))
        out.append(s)
    if p.constant_velocity_seed and last_increment is not None:
        out.append(np.array(last_increment, dtype=float))
    return out


def match_with_reseeds(
    reference: ReferenceScan,
    points: FloatArray,
    seed: FloatArray,
    params: IcpParams,
    recovery: IcpRecoveryParams,
    seed_covariance: FloatArray | None = None,
    last_increment: FloatArray | None = None,
) -> tuple[IcpResult, int]:
    """ICP from ``seed`` and, when that match is weak, from :func:`extra_seeds`; the ok result
    with the best :func:`inlier_share` (the first seed's unless beaten by ``score_margin``).
    Every run uses the same prior (``seed_covariance`` about ``seed``): only the start differs.
    Returns the result and the index of the winning seed (0: the given seed; 1…: the extras,
    in :func:`extra_seeds`' order)."""
    # Through the module, so that recorders patching lineslam.frontend.icp.icp see every run.
    first = icp_module.icp(reference, points, seed, params, seed_covariance)
    if not recovery.reseeding:
        return first, 0
    d = recovery.inlier_distance_m

    @cache  # computed once, and only if a trigger or the comparison needs it
    def first_share() -> float:
        return inlier_share(reference, points, first.delta, d) if first.ok else -1.0

    if not _weak(first, seed, first_share, recovery):
        return first, 0
    best_share = first_share()
    best, best_index = first, 0
    threshold = max(best_share + recovery.score_margin, recovery.min_winner_share)
    for k, start in enumerate(extra_seeds(seed, last_increment, recovery), start=1):
        result = icp_module.icp(reference, points, start, params, seed_covariance)
        if not result.ok or not _other_basin(result, first, recovery):
            continue
        share = inlier_share(reference, points, result.delta, d)
        if share > threshold:
            best, best_index, threshold = result, k, share
    return best, best_index


def support_inflation(result: IcpResult, recovery: IcpRecoveryParams) -> IcpResult:
    """``result`` with its covariance × (low_overlap / overlap)² when its overlap is low."""
    if not result.ok or recovery.low_overlap <= 0.0 or result.overlap >= recovery.low_overlap:
        return result
    factor = (recovery.low_overlap / max(result.overlap, 1e-3)) ** 2
    return replace(result, covariance=result.covariance * factor)
