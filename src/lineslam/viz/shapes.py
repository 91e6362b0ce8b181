"""What to draw, as plain arrays: segments, bands, ellipses, links (no matplotlib, no rerun).

The frame renderer (matplotlib) and the Rerun logger draw the same things; computing them here
once keeps the two pictures identical and lets the Rerun recording skip matplotlib entirely.
Every function is vectorised over features, because a state-augmentation run holds thousands.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import transform_points

if TYPE_CHECKING:
    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.records import ScanRecord

# 95% of a 2-D Gaussian lies inside √χ²₂(0.95) = 2.4477 standard ellipses.
CHI2_2_95_SQRT = 2.447746830680816

_CIRCLE_CACHE: dict[int, FloatArray] = {}


def _unit_circle(n: int) -> FloatArray:
    if n not in _CIRCLE_CACHE:
        a = np.linspace(0.0, 2.0 * np.pi, n + 1)
        _CIRCLE_CACHE[n] = np.column_stack((np.cos(a), np.sin(a)))
    return _CIRCLE_CACHE[n]


def ellipse_polyline(
    mean: FloatArray, cov: FloatArray, scale: float = CHI2_2_95_SQRT, n: int = 48
) -> FloatArray:
    """Closed polyline (n + 1, 2) of the ``scale``-σ ellipse of a 2×2 covariance (95% default)."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    radii = scale * np.sqrt(np.clip(vals, 0.0, None))
    return np.asarray(mean[:2] + (_unit_circle(n) * radii) @ vecs.T)


def ellipse_polylines(
    means: FloatArray, covs: FloatArray, scale: float = CHI2_2_95_SQRT, n: int = 24
) -> FloatArray:
    """Many ellipses at once: (k, n + 1, 2) for means (k, 2) and covariances (k, 2, 2)."""
    if len(means) == 0:
        return np.zeros((0, n + 1, 2))
    vals, vecs = np.linalg.eigh(0.5 * (covs + np.swapaxes(covs, 1, 2)))
    radii = scale * np.sqrt(np.clip(vals, 0.0, None))  # (k, 2)
    unit = _unit_circle(n)  # (n + 1, 2)
    scaled = unit[None, :, :] * radii[:, None, :]  # (k, n + 1, 2)
    return np.asarray(np.einsum("kpj,kij->kpi", scaled, vecs) + means[:, None, :2])


def line_segment_for_drawing(
    line: FloatArray, extent: FloatArray | None, half: float = 1.0
) -> FloatArray:
    """Endpoints to draw a line: its observed extent, else a short piece around the foot point."""
    if extent is not None and np.all(np.isfinite(extent)):
        return extent
    return line_segments(np.asarray(line, dtype=float)[None], np.full((1, 2, 2), np.nan), half)[0]


def line_segments(values: FloatArray, extents: FloatArray, half: float = 1.0) -> FloatArray:
    """(k, 2, 2) segments of lines (ρ, φ): the observed extent, or ±``half`` around the foot."""
    values = np.asarray(values, dtype=float).reshape(-1, 2)
    out = np.array(extents, dtype=float).reshape(-1, 2, 2)
    missing = ~np.all(np.isfinite(out), axis=(1, 2))
    if missing.any():
        rho, phi = values[missing, 0], values[missing, 1]
        n = np.column_stack((np.cos(phi), np.sin(phi)))
        d = np.column_stack((-np.sin(phi), np.cos(phi)))
        foot = rho[:, None] * n
        out[missing] = np.stack((foot - half * d, foot + half * d), axis=1)
    return out


def band_segments(segments: FloatArray, values: FloatArray, covariances: FloatArray) -> FloatArray:
    """The ±2σ(ρ) band of each line: (2k, 2, 2) segments offset along the line's normal."""
    if len(segments) == 0:
        return np.zeros((0, 2, 2))
    phi = values[:, 1]
    n = np.column_stack((np.cos(phi), np.sin(phi)))
    off = 2.0 * np.sqrt(np.clip(covariances[:, 0, 0], 0.0, None))
    shift = (off[:, None] * n)[:, None, :]
    return np.concatenate((segments + shift, segments - shift))


def tentative_segments(tentative: FloatArray, pose: FloatArray, half: float = 1.0) -> FloatArray:
    """Tentative lines (no extent yet) as ±``half`` pieces around the point nearest the robot."""
    lines = np.asarray(tentative, dtype=float).reshape(-1, 2)
    if len(lines) == 0:
        return np.zeros((0, 2, 2))
    rho, phi = lines[:, 0], lines[:, 1]
    n = np.column_stack((np.cos(phi), np.sin(phi)))
    d = np.column_stack((-np.sin(phi), np.cos(phi)))
    t = d @ np.asarray(pose[:2], dtype=float)
    centre = rho[:, None] * n + t[:, None] * d
    return np.stack((centre - half * d, centre + half * d), axis=1)


def world_segments(pose: FloatArray, endpoints: FloatArray) -> FloatArray:
    """Segments (k, 2, 2) given in the robot frame at ``pose``, in the world frame."""
    ends = np.asarray(endpoints, dtype=float).reshape(-1, 2)
    return transform_points(pose, ends).reshape(-1, 2, 2)


def closest_on_segments(points: FloatArray, segments: FloatArray) -> FloatArray:
    """For each point i, the closest point on segment i (both (k, 2) / (k, 2, 2))."""
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", points - a, ab) / np.where(den > 0, den, 1.0)
    return np.asarray(a + np.clip(t, 0.0, 1.0)[:, None] * ab)


def feature_segments(kinds: FloatArray, values: FloatArray, extents: FloatArray) -> FloatArray:
    """Drawn segment of every feature (points get a zero-length segment at the point)."""
    out = np.zeros((len(kinds), 2, 2))
    lines = kinds == FeatureKind.LINE
    if lines.any():
        out[lines] = line_segments(values[lines], extents[lines])
    pts = ~lines
    if pts.any():
        out[pts] = values[pts][:, None, :]
    return out


def association_links(
    obs_world: FloatArray,
    associations: np.ndarray,
    ids: np.ndarray,
    drawn: FloatArray,
) -> tuple[FloatArray, np.ndarray]:
    """Links (m, 2, 2) from each matched line observation's midpoint to the middle of its
    feature's drawn segment, and the matched observation indices (m,).

    The middle of the whole feature (not the nearest point, which the observation usually
    covers) makes visible *which* feature took the observation, e.g. one of two collinear ones.
    """
    if len(associations) == 0 or len(obs_world) == 0 or len(ids) == 0:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=int)
    position = {int(fid): i for i, fid in enumerate(ids)}
    obs_i, feat_i = [], []
    for oi, fid in associations:
        j = position.get(int(fid))
        if j is not None and 0 <= int(oi) < len(obs_world):
            obs_i.append(int(oi))
            feat_i.append(j)
    if not obs_i:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=int)
    o = np.array(obs_i)
    mids = obs_world[o].mean(axis=1)
    targets = drawn[np.array(feat_i)].mean(axis=1)
    return np.stack((mids, targets), axis=1), o


def robot_triangle(pose: FloatArray, size: float) -> FloatArray:
    """A closed triangle (4, 2) pointing along the robot's heading, ``size`` long."""
    shape = np.array([[1.0, 0.0], [-0.6, 0.5], [-0.6, -0.5], [1.0, 0.0]]) * size
    return transform_points(pose, shape)


def decimate(path: FloatArray, max_points: int) -> FloatArray:
    """At most ``max_points`` rows of a path, evenly spaced, always keeping the last one."""
    n = len(path)
    if n <= max_points:
        return path
    keep = np.unique(np.linspace(0, n - 1, max_points).astype(int))
    return path[keep]


def position_sigma(covariance: FloatArray) -> float:
    """√ of the largest eigenvalue of the position block: the 1σ length of the pose ellipse."""
    p = covariance[:2, :2]
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (p + p.T))[-1], 0.0)))


def scan_in_world(
    scan: ScanRecord | None, pose: FloatArray, params: LineExtractionParams | None = None
) -> FloatArray:
    """The scan's valid points (k, 2) placed in the world at ``pose`` (none without a scan)."""
    if scan is None:
        return np.zeros((0, 2))
    from lineslam.frontend.line_extraction import LineExtractionParams, scan_points

    pts, _ = scan_points(scan, params if params is not None else LineExtractionParams())
    return transform_points(pose, pts) if len(pts) else np.zeros((0, 2))
