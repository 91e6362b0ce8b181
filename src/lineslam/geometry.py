"""Pose compounding and polar-line transforms, each returning its Jacobians. Pure functions.

Conventions: a pose is (x, y, θ); ``a ⊕ b`` places pose b, given in frame a, in a's parent frame.
A line (ρ, φ) is the set of points p with p·(cos φ, sin φ) = ρ, with ρ ≥ 0 and φ ∈ (−π, π].
When a transform makes ρ negative (the frame origin crossed the line) the line is re-expressed as
(−ρ, φ + π); the Jacobian's ρ row changes sign with it, so value and Jacobian stay consistent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from lineslam.arrays import FloatArray

_TWO_PI = 2.0 * math.pi
#: From this many angles on, ``wrap_angle`` takes its fast path. It makes six numpy calls to
#: np.mod's three: with cold caches (a filter step after a pass over a large P) each call
#: costs ~10 µs, so below a few thousand angles np.mod is cheaper (measured: 1.3–1.8× slower
#: at 400–2,400 angles, 0.9× at 6,000; with warm caches 4–7× faster from ~100 angles on).
_WRAP_FAST_SIZE = 4096
#: From this many angles on, ``wrap_angle`` first checks whether every angle is in range
#: already (an update's φ of every map line, say): then np.mod is the identity and its
#: ≈ 20 ns an angle are saved for two reductions.
_WRAP_RANGE_SIZE = 512


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles into (−π, π]: π − ((π − a) mod 2π).

    np.mod costs about 10 ns an angle (fmod). Where every |π − a| < 2π, fmod(y, 2π) is y
    itself, and np.mod moves a negative one up by one 2π (one rounded addition), so adding 2π
    where y < 0 gives the same bits; otherwise np.mod does it (and NaN and ±inf go there).
    """
    a = np.asarray(angle, dtype=float)
    y = np.pi - a  # a new array: the rest works in it
    if y.size < _WRAP_RANGE_SIZE:
        return np.pi - np.mod(y, _TWO_PI)
    low, high = y.min(), y.max()
    if 0.0 <= low and high < _TWO_PI:  # every a already in (−π, π]: fmod(y, 2π) is y itself
        return np.subtract(np.pi, y, out=y)
    if y.size < _WRAP_FAST_SIZE or not -_TWO_PI < low <= high < _TWO_PI:
        return np.pi - np.mod(y, _TWO_PI)
    np.add(y, _TWO_PI, out=y, where=y < 0.0)
    return np.subtract(np.pi, y, out=y)


def wrap_scalar(angle: float) -> float:
    """:func:`wrap_angle` of one angle, in plain floats (bit for bit the same value: Python's
    float ``%`` and ``np.mod`` both take fmod and then move the result to the divisor's sign)."""
    return math.pi - (math.pi - angle) % _TWO_PI


def rotation(theta: float) -> FloatArray:
    """The 2×2 rotation matrix of angle θ."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------


def compound(a: ArrayLike, b: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """a ⊕ b with J1⊕ = ∂(a⊕b)/∂a and J2⊕ = ∂(a⊕b)/∂b (both 3×3)."""
    xa, ya, ta = np.asarray(a, dtype=float).tolist()
    xb, yb, tb = np.asarray(b, dtype=float).tolist()
    c, s = float(np.cos(ta)), float(np.sin(ta))
    result = np.array([xa + c * xb - s * yb, ya + s * xb + c * yb, wrap_scalar(ta + tb)])
    j1 = np.array([[1.0, 0.0, -s * xb - c * yb], [0.0, 1.0, c * xb - s * yb], [0.0, 0.0, 1.0]])
    j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return result, j1, j2


def compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """a ⊕ b, value only."""
    return compound(a, b)[0]


def inverse(a: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """⊖a with J⊖ = ∂(⊖a)/∂a (3×3)."""
    x, y, t = np.asarray(a, dtype=float).tolist()
    c, s = float(np.cos(t)), float(np.sin(t))
    result = np.array([-c * x - s * y, s * x - c * y, wrap_scalar(-t)])
    jac = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])
    return result, jac


def between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """⊖a ⊕ b: pose b expressed in frame a (e.g. the odometry increment from a to b)."""
    return compose(inverse(a)[0], b)


def transform_points(pose: ArrayLike, points: ArrayLike) -> FloatArray:
    """Points (n, 2) given in frame ``pose`` expressed in the parent frame."""
    x, y, t = np.asarray(pose, dtype=float)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return pts @ rotation(t).T + np.array([x, y])


# ---------------------------------------------------------------------------------------------
# Polar lines
# ---------------------------------------------------------------------------------------------


def normalize_line(line: ArrayLike) -> FloatArray:
    """Bring a line (ρ, φ) to ρ ≥ 0, φ ∈ (−π, π]."""
    rho, phi = np.asarray(line, dtype=float)
    if rho < 0.0:
        rho, phi = -rho, phi + np.pi
    return np.array([rho, wrap_scalar(float(phi))])


def transform_line(
    pose_ab: ArrayLike, line_b: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The lab's tfPolarLine: a line seen in frame B expressed in frame A, given ᴬx_B.

    Returns (line_a, F1, F2) with F1 = ∂line_a/∂ᴬx_B (2×3) and F2 = ∂line_a/∂line_b (2×2).
    φ_a = φ_b + θ and ρ_a = ρ_b + x cos φ_a + y sin φ_a; if ρ_a < 0 the line is flipped.
    """
    x, y, t = np.asarray(pose_ab, dtype=float)
    rho_b, phi_b = np.asarray(line_b, dtype=float)
    phi = phi_b + t
    c, s = np.cos(phi), np.sin(phi)
    lever = -x * s + y * c  # ∂ρ_a/∂φ_a
    rho = rho_b + x * c + y * s
    f1 = np.array([[c, s, lever], [0.0, 0.0, 1.0]])
    f2 = np.array([[1.0, lever], [0.0, 1.0]])
    if rho < 0.0:
        rho, phi = -rho, phi + np.pi
        f1[0] *= -1.0
        f2[0] *= -1.0
    return np.array([rho, wrap_scalar(float(phi))]), f1, f2


def observe_line(
    pose: ArrayLike, line_world: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The measurement function h: a world line seen from the robot at ``pose``.

    Returns (z, H_r, H_f) with H_r = ∂z/∂pose (2×3) and H_f = ∂z/∂line_world (2×2).
    This is tfPolarLine(⊖pose, line) written out: φ_z = φ − θ, ρ_z = ρ − x cos φ − y sin φ.
    """
    x, y, t = np.asarray(pose, dtype=float)
    rho_w, phi_w = np.asarray(line_world, dtype=float)
    c, s = np.cos(phi_w), np.sin(phi_w)
    rho = rho_w - x * c - y * s
    h_r = np.array([[-c, -s, 0.0], [0.0, 0.0, -1.0]])
    h_f = np.array([[1.0, x * s - y * c], [0.0, 1.0]])
    phi = phi_w - t
    if rho < 0.0:
        rho, phi = -rho, phi + np.pi
        h_r[0] *= -1.0
        h_f[0] *= -1.0
    return np.array([rho, wrap_scalar(float(phi))]), h_r, h_f


def line_residual(z: ArrayLike, predicted: ArrayLike) -> tuple[FloatArray, float]:
    """Innovation z − h for lines, robust to the representation flip near ρ = 0.

    (ρ, φ) and (−ρ, φ + π) are the same line. The observation is expressed in the convention of
    the prediction (its normal within ±90°), so the innovation is small whenever the lines are
    close. Returns the innovation and the sign s (±1) applied to the observed ρ; the observation
    covariance must be transformed with D = diag(s, 1) accordingly (DRDᵀ).
    """
    rho_z, phi_z = np.asarray(z, dtype=float)
    rho_h, phi_h = np.asarray(predicted, dtype=float)
    dphi = wrap_scalar(float(phi_z - phi_h))
    if abs(dphi) > np.pi / 2:
        return np.array([-rho_z - rho_h, wrap_scalar(dphi - math.pi)]), -1.0
    return np.array([rho_z - rho_h, dphi]), 1.0


def line_from_points(p1: ArrayLike, p2: ArrayLike) -> FloatArray:
    """The line (ρ, φ) through two distinct points."""
    a = np.asarray(p1, dtype=float)
    b = np.asarray(p2, dtype=float)
    d = b - a
    length = float(np.hypot(d[0], d[1]))
    if length == 0.0:
        raise ValueError("a segment needs two distinct endpoints")
    normal = np.array([-d[1], d[0]]) / length
    return normalize_line([float(normal @ a), float(np.arctan2(normal[1], normal[0]))])


def point_line_distance(points: ArrayLike, line: ArrayLike) -> FloatArray:
    """Signed distance of points (n, 2) to a line: positive on the side away from the origin."""
    rho, phi = np.asarray(line, dtype=float)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return pts @ np.array([np.cos(phi), np.sin(phi)]) - rho


def project_onto_line(points: ArrayLike, line: ArrayLike) -> FloatArray:
    """Orthogonal projection of points (n, 2) onto a line."""
    rho, phi = np.asarray(line, dtype=float)
    n = np.array([np.cos(phi), np.sin(phi)])
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return pts - np.outer(pts @ n - rho, n)


def line_distance(segment: ArrayLike, line: ArrayLike) -> float:
    """How far a segment lies *across* a line: the mean absolute distance of its two endpoints.

    Zero when the segment lies on the line. The filter does not use it: across the line it
    gates with the χ² test on (ρ, φ) (slam/associate.py); along the line with
    :func:`segment_gaps`, the lab's lineDist. Used to test drawing.
    """
    d = point_line_distance(np.asarray(segment, dtype=float).reshape(2, 2), line)
    return float(np.mean(np.abs(d)))


def line_direction(line: ArrayLike) -> FloatArray:
    """Unit direction vector along the line (the normal rotated by +90°)."""
    phi = float(np.asarray(line, dtype=float)[1])
    return np.array([-np.sin(phi), np.cos(phi)])


_NO_SEGMENT = np.full((2, 2), np.nan)


def stacked_segments(segments: Sequence[ArrayLike | None]) -> FloatArray:
    """Segments (each 2 × 2 end points, or None) as one (n, 2, 2) array, NaN for None (one
    concatenation: cheaper than ``np.array`` of a list of small arrays)."""
    if len(segments) == 0:
        return np.zeros((0, 2, 2))
    parts = [_NO_SEGMENT if e is None else e for e in segments]
    return np.concatenate(parts, dtype=float).reshape(len(parts), 2, 2)


def segment_gaps(segments: FloatArray, lines: FloatArray, extents: FloatArray) -> FloatArray:
    """The lab's lineDist, as the extent gate uses it: the gap *along* each line between
    observed segments and each line's observed extent.

    ``segments`` (m, 2, 2) and ``extents`` (n, 2, 2) are world endpoints (an extent of NaNs:
    none known yet, gap 0); ``lines`` (n, 2) the lines (ρ, φ). Each segment and each extent
    is projected onto the line's direction; the gap is 0 when the two intervals overlap.
    Returns (m, n). Across the line, the χ² gate on (ρ, φ) judges the pair.
    """
    dx, dy = -np.sin(lines[:, 1]), np.cos(lines[:, 1])  # (n,) each: the lines' directions
    # Positions along each line of both ends: of the segments (m, n), of the extents (n,).
    t_obs0 = segments[:, 0, 0, None] * dx + segments[:, 0, 1, None] * dy
    t_obs1 = segments[:, 1, 0, None] * dx + segments[:, 1, 1, None] * dy
    lo_obs, hi_obs = np.minimum(t_obs0, t_obs1), np.maximum(t_obs0, t_obs1)
    t_f0 = extents[:, 0, 0] * dx + extents[:, 0, 1] * dy
    t_f1 = extents[:, 1, 0] * dx + extents[:, 1, 1] * dy
    known = np.isfinite(t_f0) & np.isfinite(t_f1)
    lo_f = np.where(known, np.minimum(t_f0, t_f1), -np.inf)
    hi_f = np.where(known, np.maximum(t_f0, t_f1), np.inf)
    return np.asarray(np.maximum(0.0, np.maximum(lo_obs - hi_f[None], lo_f[None] - hi_obs)))
