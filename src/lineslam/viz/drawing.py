"""Matplotlib primitives shared by the map plot, the live view and the videos."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Ellipse

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.viz.shapes import CHI2_2_95_SQRT, line_segment_for_drawing

__all__ = [
    "CHI2_2_95_SQRT",
    "covariance_ellipse",
    "draw_line_map",
    "draw_robot",
    "draw_truth_map",
    "line_segment_for_drawing",
]


def covariance_ellipse(
    mean: FloatArray, cov: FloatArray, scale: float = CHI2_2_95_SQRT, **kwargs: object
) -> Ellipse:
    """The ellipse of a 2×2 covariance (95% by default)."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.clip(vals, 0.0, None)
    angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))
    width, height = 2 * scale * np.sqrt(vals[1]), 2 * scale * np.sqrt(vals[0])
    return Ellipse(tuple(mean), width, height, angle=angle, **kwargs)


def draw_line_map(
    ax: Axes,
    kinds: np.ndarray,
    values: FloatArray,
    covariances: FloatArray,
    extents: FloatArray,
    color: str = "tab:blue",
    uncertainty: bool = True,
) -> None:
    """Line features as segments over their observed extent, with a ±2σ(ρ) band around each,
    and point features as dots with 95% ellipses."""
    for kind, value, cov, ext in zip(kinds, values, covariances, extents, strict=True):
        if kind == FeatureKind.LINE:
            seg = line_segment_for_drawing(value, ext)
            ax.plot(seg[:, 0], seg[:, 1], "-", color=color, lw=2.0, solid_capstyle="butt")
            if uncertainty:
                n = np.array([np.cos(value[1]), np.sin(value[1])])
                off = 2.0 * np.sqrt(max(cov[0, 0], 0.0))
                for sgn in (-1.0, 1.0):
                    band = seg + sgn * off * n
                    ax.plot(band[:, 0], band[:, 1], "-", color=color, lw=0.6, alpha=0.5)
        else:
            ax.plot(value[0], value[1], "o", color=color, ms=4)
            if uncertainty:
                ax.add_patch(covariance_ellipse(value, cov, fill=False, color=color, lw=0.8))


def draw_truth_map(ax: Axes, segments: FloatArray, points: FloatArray) -> None:
    for seg in segments:
        ax.plot(seg[:, 0], seg[:, 1], "-", color="0.6", lw=4.0, alpha=0.5, zorder=0)
    if points.size:
        ax.plot(points[:, 0], points[:, 1], "x", color="0.3", ms=6, zorder=0)


def draw_robot(
    ax: Axes, pose: FloatArray, cov: FloatArray, color: str = "tab:red", size: float = 0.3
) -> None:
    """The robot as an arrow with its 95% position ellipse."""
    x, y, t = pose
    ax.add_patch(covariance_ellipse(pose[:2], cov[:2, :2], fill=False, color=color, lw=1.2))
    ax.arrow(
        x,
        y,
        size * np.cos(t),
        size * np.sin(t),
        width=size * 0.12,
        color=color,
        length_includes_head=True,
    )
