"""A second opinion on the scan matcher's heading: the wheel odometry and the scans' own lines.

A local-map ICP fails now and then in one step by a gross heading error (Freiburg 079 step
1312–1313: the match stays put while the robot turns 10°, then turns 21° at once; its σθ says
1–3°). A filter that trusts that σθ cannot pair the walls it knows on the next scan (their φ
innovations are 3–4σ), and the anchored line chart loses Freiburg 079's loop there (issue 11).

The check, for a used match whose heading increment θ_icp differs from the odometry's θ_odo
by more than ``disagreement_sigma`` σ of the two together:

- the scan's lines vote: the heading increment that turns the previous scan's long segments
  onto this scan's (:func:`line_turn`: the length-weighted mode of φ_prev − φ_cur, folded mod π,
  searched around both increments), independent of ICP's point correspondences;
- when the lines side with the odometry (nearer it than half the gap, and more than
  ``lines_agree_deg`` from ICP), the match's heading is in doubt: its Q is widened by the
  disagreement (θθ += (θ_icp − θ_odo)², ``action`` "widen") so the filter's walls decide, or
  its heading replaced by the odometry's with the odometry's σθ (``action`` "odometry").

Measured against the references (/work/coord/s7/heading): where the lines are silent or side
with ICP, the disagreement is the odometry's (Intel's wheel odometry is up to 10° off) or the
reference's own (CSAIL steps 41, 42, 396: ICP and the lines agree, the scan lies on its local
map at 0.34–0.58 of its points at ICP's heading against 0.04–0.13 at the reference's).
Everything here depends on the records alone, so the motion input may still be computed ahead.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from lineslam.arrays import FloatArray
from lineslam.geometry import wrap_scalar
from lineslam.records import LineObservations
from lineslam.settings import Settings


class HeadingCheckParams(Settings):
    """When to doubt a match's heading, and what to do then (off unless configured)."""

    disagreement_sigma: float = Field(
        0.0,
        ge=0.0,
        description="check a match whose heading differs from the odometry's by more than this "
        "many σ of the two increments' σθ together (0: off)",
    )
    lines_agree_deg: float = Field(
        2.0, gt=0.0, description="the lines confirm the match within this (deg)"
    )
    line_min_length_m: float = Field(
        1.0, gt=0.0, description="only segments at least this long vote (m)"
    )
    line_window_deg: float = Field(
        15.0, gt=0.0, description="the vote searches this far beyond both increments (deg)"
    )
    line_kernel_deg: float = Field(
        0.5, gt=0.0, description="the vote's kernel width (deg): the lines' φ noise"
    )
    when_lines_silent: bool = Field(
        False,
        description="also doubt the match when the lines cast no vote (no long segments in "
        "both scans): the odometry's disagreement alone decides",
    )
    action: str = Field(
        "widen",
        pattern="^(widen|odometry)$",
        description="'widen': Q's θθ += the disagreement²; 'odometry': the odometry's heading "
        "and σθ",
    )

    @property
    def enabled(self) -> bool:
        return self.disagreement_sigma > 0.0


def _long_directions(lines: LineObservations, min_length: float) -> tuple[FloatArray, FloatArray]:
    """φ and length of the segments at least ``min_length`` long."""
    if len(lines) == 0:
        return np.zeros(0), np.zeros(0)
    ends = np.asarray(lines.endpoints, dtype=float)
    length = np.hypot(ends[:, 1, 0] - ends[:, 0, 0], ends[:, 1, 1] - ends[:, 0, 1])
    keep = length >= min_length
    return np.asarray(lines.lines, dtype=float)[keep, 1], length[keep]


def line_turn(
    previous: LineObservations,
    current: LineObservations,
    around: tuple[float, float],
    params: HeadingCheckParams,
) -> float | None:
    """The heading increment (rad) that turns ``previous``'s long segments onto ``current``'s:
    a wall at normal angle φ in the previous frame is at φ − Δθ in this one (mod π: ρ ≥ 0 may
    flip it). Every pair votes with the shorter segment's length; the mode of a kernel density
    over [min(around) − window, max(around) + window], refined by the weighted mean of the
    votes within twice the kernel of it. None without two long segments or a vote in the window.
    """
    phi_a, len_a = _long_directions(previous, params.line_min_length_m)
    phi_b, len_b = _long_directions(current, params.line_min_length_m)
    if phi_a.size == 0 or phi_b.size == 0:
        return None
    low, high = min(around), max(around)
    centre = 0.5 * (low + high)
    half = 0.5 * (high - low) + math.radians(params.line_window_deg)
    # Each pair's turn, folded mod π to the nearest of the centre.
    turn = phi_a[:, None] - phi_b[None, :]
    offset = (turn - centre + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    weight = np.minimum(len_a[:, None], len_b[None, :])
    inside = np.abs(offset) <= half
    if not inside.any():
        return None
    offset, weight = offset[inside], weight[inside]
    kernel = math.radians(params.line_kernel_deg)
    grid = np.arange(-half, half + 0.25 * kernel, 0.25 * kernel)
    density = (weight * np.exp(-0.5 * ((grid[:, None] - offset) / kernel) ** 2)).sum(axis=1)
    mode = float(grid[int(np.argmax(density))])
    near = np.abs(offset - mode) <= 2.0 * kernel
    return wrap_scalar(centre + float(np.average(offset[near], weights=weight[near])))


def doubts_heading(
    u: FloatArray,
    q: FloatArray,
    u_odom: FloatArray,
    q_odom: FloatArray,
    lines_turn: float | None,
    params: HeadingCheckParams,
) -> bool:
    """The match (u, q) turns unlike the odometry by more than ``disagreement_sigma`` and the
    lines' turn sides with the odometry (see the module doc)."""
    if not needs_lines(u, q, u_odom, q_odom, params):
        return False
    gap = wrap_scalar(float(u[2]) - float(u_odom[2]))
    if lines_turn is None:
        return params.when_lines_silent
    from_icp = abs(wrap_scalar(lines_turn - float(u[2])))
    from_odometry = abs(wrap_scalar(lines_turn - float(u_odom[2])))
    return from_icp > math.radians(params.lines_agree_deg) and from_odometry < 0.5 * abs(gap)


def needs_lines(
    u: FloatArray, q: FloatArray, u_odom: FloatArray, q_odom: FloatArray, params: HeadingCheckParams
) -> bool:
    """The disagreement alone would be doubted: worth extracting the lines for the vote."""
    gap = wrap_scalar(float(u[2]) - float(u_odom[2]))
    sigma = math.sqrt(float(q[2, 2]) + float(q_odom[2, 2]))
    return params.enabled and abs(gap) > params.disagreement_sigma * sigma


def doubted_increment(
    u: FloatArray,
    q: FloatArray,
    u_odom: FloatArray,
    q_odom: FloatArray,
    params: HeadingCheckParams,
) -> tuple[FloatArray, FloatArray]:
    """(u, Q) for a match whose heading is doubted: Q widened by the heading disagreement, or
    the odometry's heading with its σθ (the heading's cross terms then dropped)."""
    gap = wrap_scalar(float(u[2]) - float(u_odom[2]))
    u_out = np.array(u, dtype=float)
    q_out = np.array(q, dtype=float)
    if params.action == "widen":
        q_out[2, 2] += gap * gap
        return u_out, q_out
    u_out[2] = float(u_odom[2])
    q_out[2, :] = 0.0
    q_out[:, 2] = 0.0
    q_out[2, 2] = float(q_odom[2, 2])
    return u_out, q_out
