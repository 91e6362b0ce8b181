"""Line extraction from one 2D laser scan: clusters → split-and-merge → weighted (ρ, φ) fits.

The steps, in the order :func:`extract_lines` runs them:

1. :func:`scan_points` drops invalid readings and places the beam end points in the robot base
   frame (``scan.laser_pose`` applied).
2. ``_clusters`` cuts the point sequence at range jumps and at gaps of missing beams. The allowed
   jump grows with range (an adaptive breakpoint detector, Borges & Aldon 2004): consecutive
   points on a wall seen at grazing angle λ are ``r·sin Δ / sin(λ − Δ)`` apart, so a fixed
   threshold would shred far walls or glue near objects. In a full 360° scan whose first and
   last clusters touch, the two are joined across the wrap-around.
3. ``_split`` cuts a segment while a point lies farther than ``split_distance_m`` from the
   segment's total-least-squares line, at the point farthest from the chord (iterative
   end-point fit finds corners; the fitted line, not the chord through two noisy end points,
   decides whether to cut). The breakpoint joins neither piece. Pieces with fewer than
   ``min_points`` points are dropped.
4. Every segment gets a weighted least-squares fit in (ρ, φ) with its 2×2 covariance (see
   :func:`fit_line` for the model; all segments are fitted at once from per-segment moment
   sums, which is what makes ~5,000 scans/s possible in numpy).
5. ``_merge`` joins adjacent segments of one cluster whose lines agree by a χ²(2) test on the
   difference of their (ρ, φ) — split-and-merge over-splits walls at spikes and mixed pixels,
   and merging is cheap because the moment sums of a merged segment are the sums of its parts.
6. Segments shorter than ``min_length_m`` are dropped; end points are the projections of the
   first and last points onto the fitted line; with simulator labels, each segment gets the
   majority label of its beams.

Many scans at once: :func:`lineslam.frontend.line_batch.extract_lines_batch` gives the same
lines for a chunk of scans in a few numpy calls per split level (offline runs use it); this
module's code is its reference.

Frames. Everything is computed in the robot base frame: the beam end points are transformed
first and each line is fitted there. Perpendicular distances are invariant under a rigid
transform and the per-beam weights only need the beam direction (bearing + laser θ), so the
base-frame fit *is* the laser-frame fit carried through ``geometry.transform_line``: line_base
= tfPolarLine(laser_pose, line_laser) and cov_base = F2 cov_laser F2ᵀ, exactly (the tests check
this). Fitting in the base frame saves the per-line transform, which matters at 200 µs a scan.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from itertools import repeat
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field
from scipy.special import chdtri

from lineslam.arrays import FloatArray, IntArray
from lineslam.records import LineObservations, ScanRecord
from lineslam.settings import Settings

BoolArray = NDArray[np.bool_]

#: Floor of cos²(incidence) in the per-beam variance. At grazing incidence the range noise moves
#: a point almost along the wall, so the model would trust it without bound; real beams get a
#: wide footprint there instead. The floor caps a beam's weight at that of an 84° incidence.
COS2_INCIDENCE_FLOOR = 0.01

_FULL_TURN = 2.0 * math.pi
_FLOAT64 = np.dtype(np.float64)
# Module-level names for the math functions of the per-segment code (no attribute lookup).
_atan2, _cos, _sin, _hypot = math.atan2, math.cos, math.sin, math.hypot


class LineExtractionParams(Settings):
    """Parameters of :func:`extract_lines`; the defaults suit indoor lidars (SICK, Hokuyo).

    Frozen and strict (unknown keys are errors) so a typo in a YAML config fails loudly instead
    of silently running with a default.
    """

    range_sigma_m: float = Field(
        0.02, gt=0.0, description="standard deviation of one range reading (m)"
    )
    bearing_sigma_deg: float = Field(
        0.1, ge=0.0, description="standard deviation of one beam's bearing (degrees)"
    )
    max_valid_range_m: float | None = Field(
        None,
        gt=0.0,
        description="readings at or beyond this are 'no return' (old CARMEN logs use 81.83)",
    )
    cluster_jump_m: float = Field(
        0.2, gt=0.0, description="smallest point-to-point distance that splits clusters (m)"
    )
    cluster_grazing_deg: float = Field(
        10.0,
        gt=0.0,
        lt=90.0,
        description="walls seen at a grazing angle below this are cut into clusters; "
        "makes the jump threshold grow with range",
    )
    max_gap_beams: int = Field(
        3, ge=0, description="more missing beams than this between two points split clusters"
    )
    split_distance_m: float = Field(
        0.08, gt=0.0, description="split a segment where a point is farther than this from it"
    )
    min_points: int = Field(6, ge=2, description="fewest points of a reported line")
    min_length_m: float = Field(0.3, ge=0.0, description="shortest reported segment (m)")
    merge_confidence: float = Field(
        0.99,
        gt=0.0,
        lt=1.0,
        description="χ²(2) confidence of the test that merges adjacent collinear segments",
    )
    max_segments: int = Field(
        200, ge=1, description="splitting stops once a scan has this many segments"
    )
    end_trim_sigmas: float | None = Field(
        None,
        gt=0.0,
        description="drop a line's end beam whose residual to the line fitted without its end "
        "beams exceeds this many σ, σ the scan's own residual scale (None: off)",
    )
    end_trim_beams: int = Field(
        2, ge=1, description="most beams the end trim drops at each end of a line"
    )

    @property
    def merge_chi2(self) -> float:
        """The χ²(2) quantile at ``merge_confidence``: −2 ln(1 − p), exact for 2 dof."""
        return -2.0 * math.log1p(-self.merge_confidence)

    @property
    def bearing_sigma_rad(self) -> float:
        return math.radians(self.bearing_sigma_deg)


# ---------------------------------------------------------------------------------------------
# Valid points
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Points:
    """The valid beams of a scan, in scan order, with their end points in the base frame.

    The per-beam values are the rows of one (5, m) array, so that reordering them is one
    operation and the (x, y) rows are one (2, m) view.
    """

    beams: IntArray  # (m,) beam index into scan.ranges
    rows: FloatArray  # (5, m): x, y, range, and the beam direction's (cos, sin) in the base frame

    @property
    def x(self) -> FloatArray:
        return self.rows[0]

    @property
    def y(self) -> FloatArray:
        return self.rows[1]

    @property
    def xy(self) -> FloatArray:
        return self.rows[0:2]

    @property
    def ranges(self) -> FloatArray:
        return self.rows[2]

    @property
    def directions(self) -> FloatArray:
        """(2, m): unit vectors along the beams."""
        return self.rows[3:5]

    def rotate(self, shift: int) -> _Points:
        """The points from index ``shift`` on, then those before it."""
        return _Points(
            np.concatenate((self.beams[shift:], self.beams[:shift])),
            np.concatenate((self.rows[:, shift:], self.rows[:, :shift]), axis=1),
        )


@lru_cache(maxsize=16)
def _beam_directions(n: int, angle_min: float, increment: float, laser_theta: float) -> FloatArray:
    """Every beam's direction in the base frame as (cos, sin), shape (2, n).

    They depend on the scan geometry only, which a log keeps from scan to scan: computed once,
    a scan's are a gather instead of two transcendental passes (and the incidence angles of
    the weights are products with them instead of a third).
    """
    angles = np.multiply(np.arange(n), increment, dtype=np.float64)
    angles += angle_min + laser_theta
    table = np.stack((np.cos(angles), np.sin(angles)))
    table.flags.writeable = False
    return table


def _valid_points(scan: ScanRecord, params: LineExtractionParams) -> _Points:
    """The valid readings as base-frame points; see :func:`scan_points`."""
    ranges = scan.ranges
    # `is` on the dtype: comparing with the type np.float64 converts it first. Another float64
    # dtype object only takes the (no-copy) asarray path.
    if not (type(ranges) is np.ndarray and ranges.dtype is _FLOAT64 and ranges.ndim == 1):
        ranges = np.asarray(ranges, dtype=np.float64).reshape(-1)
    cap = float(scan.range_max)
    if params.max_valid_range_m is not None:
        cap = min(cap, params.max_valid_range_m)
    # NaN fails both comparisons and −inf fails the first, so only +inf needs its own test,
    # and only when the cap is not finite.
    valid = ranges > scan.range_min
    valid &= ranges < cap
    if not math.isfinite(cap):
        valid &= np.isfinite(ranges)
    beams = valid.nonzero()[0]
    laser = np.asarray(scan.laser_pose, dtype=np.float64)
    n, m = ranges.shape[0], beams.shape[0]
    table = _beam_directions(n, scan.angle_min, scan.angle_increment, laser.item(2))
    rows = np.empty((5, m))
    if m == n:  # every reading valid: copies instead of gathers
        rows[3:5] = table
        rows[2] = ranges
    else:
        # The methods, not np.take: the module function's dispatch costs as much as the gather.
        table.take(beams, axis=1, out=rows[3:5])
        ranges.take(beams, out=rows[2])
    xy = rows[0:2]
    np.multiply(rows[3:5], rows[2], out=xy)
    xy += laser[0:2, None]
    return _Points(beams, rows)


def scan_points(scan: ScanRecord, params: LineExtractionParams) -> tuple[FloatArray, IntArray]:
    """The valid beam end points (n, 2) in the robot base frame and their beam indices (n,).

    A reading is invalid when it is NaN, ±inf, ≤ range_min, ≥ range_max or ≥
    ``params.max_valid_range_m``. Points keep scan order.
    """
    pts = _valid_points(scan, params)
    return np.ascontiguousarray(pts.xy.T), pts.beams


# ---------------------------------------------------------------------------------------------
# Clusters
# ---------------------------------------------------------------------------------------------


class _Cluster(NamedTuple):  # a tuple: built a few times a scan, where a dataclass costs 0.5 µs
    start: int
    end: int  # exclusive
    ring: bool  # the cluster closes on itself around the robot (a full scan of one room)


#: ``_Cluster`` from one tuple, without the keyword-capable ``__new__``.
_new_cluster: Callable[[tuple[int, int, bool]], _Cluster] = functools.partial(
    tuple.__new__, _Cluster
)


def _is_full_turn(n: int, increment: float) -> bool:
    """A scan whose beams cover the whole circle (the last beam may repeat the first)."""
    step = abs(increment)
    return n > 2 and abs(n * step - _FULL_TURN) <= 1.5 * step


def _jump_ratio(delta: float, grazing: float) -> float:
    """sin Δ / sin(λ − Δ): distance between neighbours on a wall at grazing angle λ, per metre.

    Δ is the angle between the two beams; past λ the ratio is capped (any jump is allowed and
    only ``max_gap_beams`` separates the points).
    """
    return math.sin(delta) / math.sin(max(grazing - delta, 1e-3))


@lru_cache(maxsize=64)
def _jump_table(step: float, grazing: float, max_step: int) -> FloatArray:
    """:func:`_jump_ratio` for beam steps 0..max_step; it depends on the scan geometry only."""
    table = np.array([_jump_ratio(step * i, grazing) for i in range(max_step + 1)])
    table.flags.writeable = False
    return table


def _clusters(
    pts: _Points, scan: ScanRecord, params: LineExtractionParams
) -> tuple[_Points, list[_Cluster]]:
    """Cut the points at range jumps and gaps; join the ends of a full 360° scan.

    Two neighbouring points stay in one cluster when at most ``max_gap_beams`` beams between
    them are missing and their distance is at most max(cluster_jump_m, r·sin Δ / sin(λ − Δ) +
    3σ_r), r the nearer range, Δ the angle between the beams, λ = ``cluster_grazing_deg``.
    Returns the points (rotated when the wrap-around was joined, so that every cluster is a
    contiguous slice) and the clusters.
    """
    m = pts.rows.shape[1]
    step = abs(scan.angle_increment)
    grazing = math.radians(params.cluster_grazing_deg)
    noise = 3.0 * params.range_sigma_m
    jump = params.cluster_jump_m
    max_step = params.max_gap_beams + 1

    rows, beams = pts.rows, pts.beams
    r = rows[2]
    step_xy = rows[0:2, 1:] - rows[0:2, :-1]  # np.diff without its per-call overhead
    step_xy *= step_xy
    allowed = np.minimum(r[:-1], r[1:])
    table = _jump_table(step, grazing, max_step)
    # Beam indices increase by at least one per point, so some beam between two points is
    # missing exactly when they span more than m − 1 beams: no pass over the gaps needed then.
    missing = beams.item(m - 1) - beams.item(0) > m - 1
    if missing:  # missing beams widen the angle between neighbours
        gaps = beams[1:] - beams[:-1]
        allowed *= table[np.minimum(gaps, max_step)]
    else:
        allowed *= table.item(1)
    allowed += noise
    np.maximum(allowed, jump, out=allowed)
    allowed *= allowed
    far = step_xy[0]
    far += step_xy[1]  # as .sum(axis=0) adds
    # starts[i] is True where a cluster starts: point 0, and i + 1 for a cut after point i.
    starts_at = np.empty(m, dtype=bool)
    starts_at[0] = True
    cut = np.greater(far, allowed, out=starts_at[1:])
    if missing:
        cut |= gaps > max_step
    starts: list[int] = starts_at.nonzero()[0].tolist()

    joined = False
    n = scan.ranges.shape[0]
    if _is_full_turn(n, scan.angle_increment):
        # Beam steps from the last valid beam forward to the first, minus the overlap when the
        # last beam repeats the first direction.
        overlap = (n * step - _FULL_TURN) / step
        steps = max(0, round(n - int(pts.beams[-1]) + int(pts.beams[0]) - overlap))
        if steps <= max_step:
            d2 = (pts.x[0] - pts.x[-1]) ** 2 + (pts.y[0] - pts.y[-1]) ** 2
            near = min(r.item(0), r.item(m - 1))
            ok = max(jump, near * _jump_ratio(step * steps, grazing) + noise)
            joined = bool(d2 <= ok * ok)

    if not joined:
        ends = [*starts[1:], m]
        return pts, list(map(_new_cluster, zip(starts, ends, repeat(False))))
    if len(starts) == 1:
        # One closed contour around the robot. Start it at the point farthest from the first
        # point: the farthest point of a polygon from any point is a vertex, so the artificial
        # cut at the start falls on a corner, never across a wall.
        d2_all = (pts.x - pts.x[0]) ** 2 + (pts.y - pts.y[0]) ** 2
        shift = int(np.argmax(d2_all))
        return pts.rotate(shift), [_Cluster(0, m, True)]
    # Rotate so the last cluster runs straight on into the first one.
    shift = starts[-1]
    new_starts = [0, *(s + m - shift for s in starts[1:-1])]
    ends = [*new_starts[1:], m]
    return pts.rotate(shift), list(map(_new_cluster, zip(new_starts, ends, repeat(False))))


# ---------------------------------------------------------------------------------------------
# Split (iterative end-point fit)
# ---------------------------------------------------------------------------------------------


def _prefix_sums(x: FloatArray, y: FloatArray) -> NDArray[np.complex128]:
    """Running sums of z = x + iy, z² = (x² − y²) + 2ixy and |z|² with a leading zero, shape
    (3, m + 1), complex (numpy adds a complex row as fast as a real one).

    The sums over any index range [s, e) are one column difference away, so the split loop
    gets each segment's total-least-squares line, and its sum of squared distances, in O(1).
    """
    f = np.zeros((3, x.shape[0] + 1), dtype=np.complex128)
    z = f[0, 1:]
    z.real = x
    z.imag = y
    np.multiply(z, z, out=f[1, 1:])
    np.multiply(z, z.conj(), out=f[2, 1:])  # x² + y², imaginary part exactly 0
    return np.add.accumulate(f, axis=1, out=f)  # cumsum's additions, with less dispatch


def _tls(prefix: NDArray[np.complex128], s: int, e: int) -> tuple[float, float]:
    """Unweighted total-least-squares line (ρ, φ) of points [s, e), ρ possibly negative.

    With the centred second moment C = Σz² − (Σz)²/n = (S_xx − S_yy) + 2i S_xy, the normal is
    φ = ½ arg(−C): the direction of least spread.
    """
    z1, z2, _ = (prefix[:, e] - prefix[:, s]).tolist()
    mean = z1 / (e - s)
    c = z1 * mean - z2
    phi = 0.5 * math.atan2(c.imag, c.real)
    return mean.real * math.cos(phi) + mean.imag * math.sin(phi), phi


def _split(
    xy: FloatArray, clusters: list[_Cluster], params: LineExtractionParams
) -> tuple[list[int], list[int], list[int], list[float]]:
    """Cut clusters into segments whose points all lie within ``split_distance_m`` of a line.

    Whether to cut is decided on the segment's total-least-squares line: a chord through two
    noisy end points would see √2 σ of noise near the ends and cut walls there by chance,
    leaving short pieces biased by the very point that caused the cut. *Where* to cut is the
    point farthest from the chord (iterative end-point fit), which lands on the corner of an
    L-shape where the fitted line would sit between the two walls.

    Returns the segments' starts, (exclusive) ends, cluster indices and total-least-squares
    normals (the first guess of φ for the weights), in scan order. Pieces with fewer than
    ``min_points`` points are dropped as soon as they appear: no line can come of them.
    Splitting stops once ``max_segments`` segments exist; the rest are kept unsplit.
    """
    threshold, min_points, budget = params.split_distance_m, params.min_points, params.max_segments
    x, y = xy[0], xy[1]
    m = x.shape[0]
    # Python numbers from .item(): a visit's arithmetic is on a few scalars, where numpy's
    # indexing and scalar types cost more than the arithmetic itself.
    at, x_at, y_at = _prefix_sums(x, y).item, x.item, y.item
    normal = np.empty(2)
    # Rounding of the running sums, far above their error (≈ 1e-16 of the total) and far
    # below the threshold's square.
    guard = 1e-12 * at(2, m).real
    threshold2 = threshold * threshold
    within = threshold2 - guard
    # (start, end, cluster, ring); the stack top is the next segment in scan order.
    stack = [(s, e, i, ring) for i, (s, e, ring) in enumerate(clusters) if e - s >= min_points]
    stack.reverse()
    starts: list[int] = []
    ends: list[int] = []
    owner: list[int] = []
    normals: list[float] = []
    # Every visit either ends a segment (at most m/2: each holds ≥ 2 points) or consumes its
    # breakpoint, which no later segment holds (at most m): 2m visits always suffice.
    for _ in range(2 * m + 1):
        if not stack:
            break
        s, e, cid, ring = stack.pop()
        k = -1
        if ring:
            # A closed contour is no line; cut it at the point farthest from its start.
            far = (x[s:e] - x[s]) ** 2 + (y[s:e] - y[s]) ** 2
            k = int(far.argmax())
            phi = 0.0
        else:
            z1, z2, z3 = at(0, e) - at(0, s), at(1, e) - at(1, s), at(2, e) - at(2, s)  # _tls
            mean = z1 / (e - s)
            c = z1 * mean - z2
            phi = 0.5 * _atan2(c.imag, c.real)
            # The sum of squared distances to the line (the scatter's smaller eigenvalue)
            # bounds the largest one both ways: most visits need no pass over their points.
            residual = 0.5 * (z3.real - (z1 * mean.conjugate()).real - abs(c))
            if residual <= within:
                cut = False
            elif residual > (e - s) * threshold2 + guard:
                cut = True
            else:
                cos, sin = _cos(phi), _sin(phi)
                rho = mean.real * cos + mean.imag * sin
                normal[0], normal[1] = cos, sin
                d = normal @ xy[:, s:e]
                cut = d.item(d.argmax()) - rho > threshold or rho - d.item(d.argmin()) > threshold
            if cut:
                x0, y0 = x_at(s), y_at(s)
                vx, vy = x_at(e - 1) - x0, y_at(e - 1) - y0
                # |chord| × signed distance to the chord, + c0. Element-wise, not one product:
                # readings in mirror image tie exactly here, and a product's rounding (FMA)
                # would break the tie the other way (seen on the Infinite Corridor).
                cross = x[s:e] * vy
                cross -= y[s:e] * vx
                c0 = x0 * vy - y0 * vx
                kmax, kmin = int(cross.argmax()), int(cross.argmin())
                k = kmax if cross.item(kmax) - c0 >= c0 - cross.item(kmin) else kmin
        if 0 < k < e - s - 1 and len(starts) + len(stack) + 2 <= budget:
            # The breakpoint itself joins neither piece: when noise caused the cut it is the
            # outlier, and as an end point it would tilt the piece it joined (and fail the
            # merge test). At a true corner it is the one reading that mixes both walls.
            j = s + k
            if e - j - 1 >= min_points:
                stack.append((j + 1, e, cid, False))
            if j - s >= min_points:
                stack.append((s, j, cid, False))
        else:
            starts.append(s)
            ends.append(e)
            owner.append(cid)
            normals.append(phi)
    if stack:  # unreachable by the bound above; kept so an edit cannot lose segments
        raise AssertionError("split loop bound exceeded")
    return starts, ends, owner, normals


# ---------------------------------------------------------------------------------------------
# Weighted least-squares fit from moment sums
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Segments:
    """Contiguous, disjoint, ordered index ranges [start, end) over the points.

    ``bounds`` interleaves starts and ends (s0, e0, s1, e1, ...), the form ``np.add.reduceat``
    sums ranges with; ``runs`` are the lengths of the 2k + 1 alternating gap/segment runs, the
    form ``np.repeat`` spreads one value per segment over its points with.
    """

    starts: list[int] | IntArray
    ends: list[int] | IntArray
    bounds: list[int] | IntArray
    runs: list[int] | IntArray

    @staticmethod
    def of(starts: list[int], ends: list[int], m: int) -> _Segments:
        # Plain lists: a scan has a handful of segments, and numpy takes lists as indices.
        bounds = [0] * (2 * len(starts))
        bounds[0::2] = starts
        bounds[1::2] = ends
        runs = list(map(operator.sub, [*bounds, m], [0, *bounds]))  # b − a of each run
        return _Segments(starts, ends, bounds, runs)

    def spread(self, values: FloatArray | IntArray, fill: float = 0.0) -> FloatArray:
        """One value per segment repeated over its points; points between segments get fill."""
        out = np.full(len(self.runs), fill)
        out[1::2] = values
        return out.repeat(self.runs)


def _moments(
    pts: _Points,
    segments: _Segments,
    phi: FloatArray,
    range_var: FloatArray | float,
    bearing_term: FloatArray | None,
) -> FloatArray:
    """Weighted moment sums (Σw, Σwx, Σwy, Σwx², Σwxy, Σwy²) per segment, shape (6, k).

    ``phi`` (one per segment) is the line normal at which the weights w_i = 1 / var d_i are
    evaluated (see :func:`fit_line`): var d_i = σ_r² cos² α_i + r_i² σ_θ² sin² α_i, α_i the
    incidence angle of beam i on that line. ``bearing_term`` is r_i² σ_θ² (None when σ_θ = 0).
    """
    rows = pts.rows
    m = rows.shape[1]
    # cos α_i = (cos θ_i, sin θ_i) · (cos φ, sin φ), θ_i the beam direction.
    normals = np.zeros((2, len(segments.runs)))
    np.cos(phi, out=normals[0, 1::2])
    np.sin(phi, out=normals[1, 1::2])
    spread = normals.repeat(segments.runs, axis=1)
    spread *= rows[3:5]
    c2 = spread[0]
    c2 += spread[1]  # the same sum as .sum(axis=0), without a reduction
    c2 *= c2
    # reduceat sums its last range up to the end of the array: a final bound at m is dropped.
    bounds = segments.bounds
    if bounds[-1] == m:
        bounds = bounds[:-1]
    f = np.empty((6, m))
    w = f[0]
    np.maximum(c2, COS2_INCIDENCE_FLOOR, out=w)
    w *= range_var
    if bearing_term is not None:
        np.subtract(1.0, c2, out=c2)
        c2 *= bearing_term
        w += c2
    np.divide(1.0, w, out=w)
    xy = rows[0:2]
    np.multiply(w, xy, out=f[1:3])  # w x, w y
    np.multiply(f[1], xy, out=f[3:5])  # w x², w x y
    np.multiply(f[2], xy[1], out=f[5])  # w y²
    # reduceat also sums the gaps between segments (odd slots); they are dropped.
    return np.add.reduceat(f, bounds, axis=1)[:, ::2]


class _Line(NamedTuple):
    """A line fitted from moment sums (see :func:`fit_line`)."""

    rho: float
    phi: float
    var_rho: float
    cov_rho_phi: float
    var_phi: float
    ok: bool  # False for a degenerate segment (all points coincide)
    cos: float  # cos φ, sin φ: reused for the end points
    sin: float


#: ``_Line`` from one tuple, without the keyword-capable ``__new__`` (fits are many).
_new_line: Callable[[tuple[float, float, float, float, float, bool, float, float]], _Line] = (
    functools.partial(tuple.__new__, _Line)
)


def _fit_sums(sums: list[float]) -> _Line:
    """Weighted LSQ line and its covariance from one segment's moment sums (Σw, Σwx, Σwy, Σwx²,
    Σwxy, Σwy²); see :func:`fit_line`. A scan has a handful of segments, so plain floats beat
    numpy's per-call cost here.

    S_aa = Σ w (a − ā)² is the larger eigenvalue of the weighted scatter matrix.
    """
    w, sx, sy, sxx_0, sxy_0, syy_0 = sums
    mx, my = sx / w, sy / w
    sxx = sxx_0 - sx * mx
    syy = syy_0 - sy * my
    dyx = syy - sxx
    sxy2 = -2.0 * (sxy_0 - sx * my)
    phi = 0.5 * _atan2(sxy2, dyx)
    c, s = _cos(phi), _sin(phi)
    rho = mx * c + my * s
    if rho < 0.0:
        rho, phi, c, s = -rho, _wrap(phi + math.pi), -c, -s
    a_bar = my * c - mx * s  # the centroid's coordinate along t = (−sin φ, cos φ)
    saa = 0.5 * (_hypot(dyx, sxy2) + sxx + syy)
    # A spread along the line below 1e-9 of the points' mean square distance from the origin
    # is rounding noise of the moment sums: the points coincide and there is no line.
    ok = saa > 1e-9 * (sxx_0 + syy_0)
    var_phi = 1.0 / (1e-300 if 1e-300 > saa else saa)  # max(saa, 1e-300), NaN kept
    cross = a_bar * var_phi
    return _new_line((rho, phi, a_bar * cross + 1.0 / w, cross, var_phi, ok, c, s))


def _wrap(angle: float) -> float:
    """:func:`lineslam.geometry.wrap_angle` of one float."""
    return math.pi - (math.pi - angle) % _FULL_TURN


def fit_line(
    ranges: ArrayLike,
    bearings: ArrayLike,
    range_sigma: ArrayLike,
    bearing_sigma: float,
) -> tuple[FloatArray, FloatArray]:
    """Weighted least-squares line (ρ, φ) through range/bearing readings, with its covariance.

    ``ranges`` (m) and ``bearings`` (rad) are polar readings about the origin; ``range_sigma``
    (m, scalar or one per beam) and ``bearing_sigma`` (rad) their noise.

    The model (after Pfister, Roumeliotis & Burdick, ICRA 2003). The point of beam i is
    p_i = r_i (cos θ_i, sin θ_i) and its signed distance to the line is
    d_i = p_i·n(φ) − ρ with n(φ) = (cos φ, sin φ). To first order in the reading noise,
    var d_i = σ_r² cos² α_i + r_i² σ_θ² sin² α_i with α_i = θ_i − φ the incidence angle: range
    noise acts along the beam, bearing noise across it, and only their components along n
    move the point off the line. The fit minimizes Σ w_i d_i² with w_i = 1 / var d_i; for fixed
    weights the minimizer is closed-form: the weighted centroid p̄ and scatter S give
    φ = ½ atan2(−2 S_xy, S_yy − S_xx) and ρ = p̄·n(φ) (flipped to ρ ≥ 0).

    The covariance is the Gauss–Markov one, (Σ w_i g_i g_iᵀ)⁻¹ with g_i = ∂d_i/∂(ρ, φ) =
    (−1, a_i), where a_i = p_i·t(φ) is the point's coordinate along the line, t = (−sin φ,
    cos φ). With W = Σw, ā the weighted mean of a and S_aa = Σ w (a − ā)² the inverse is
    var φ = 1/S_aa, cov(ρ, φ) = ā/S_aa, var ρ = 1/W + ā²/S_aa: the ρ uncertainty grows with
    the distance of the segment's centre from the foot of the normal, and ρ and φ correlate.

    The weights depend on φ. They are evaluated at the unweighted total-least-squares normal
    and the weighted fit is solved once: the two normals differ by far less than either's
    error, so iterating (as Pfister et al. do) changes φ by a second-order amount.
    :func:`extract_lines` fits every segment the same way.

    Raises ValueError on fewer than two readings, mismatched shapes, non-finite or
    non-positive input, or coincident points.
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    b = np.asarray(bearings, dtype=np.float64).reshape(-1)
    if r.shape != b.shape:
        raise ValueError(f"ranges {r.shape} and bearings {b.shape} differ in shape")
    if r.shape[0] < 2:
        raise ValueError(f"a line needs at least two readings, got {r.shape[0]}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(b)) and np.all(r > 0.0)):
        raise ValueError("ranges must be finite and positive, bearings finite")
    sigma = np.broadcast_to(np.asarray(range_sigma, dtype=np.float64), r.shape)
    if not (np.all(np.isfinite(sigma)) and np.all(sigma > 0.0)):
        raise ValueError("range_sigma must be finite and positive")
    if not (math.isfinite(bearing_sigma) and bearing_sigma >= 0.0):
        raise ValueError("bearing_sigma must be finite and non-negative")
    m = r.shape[0]
    cos, sin = np.cos(b), np.sin(b)
    pts = _Points(np.arange(m), np.stack((r * cos, r * sin, r, cos, sin)))
    phi = _tls(_prefix_sums(pts.x, pts.y), 0, m)[1]
    bearing_term = (bearing_sigma * bearing_sigma) * r * r if bearing_sigma > 0.0 else None
    mom = _moments(pts, _Segments.of([0], [m], m), np.array([phi]), sigma * sigma, bearing_term)
    fit = _fit_sums(mom[:, 0].tolist())
    cov = np.array([[fit.var_rho, fit.cov_rho_phi], [fit.cov_rho_phi, fit.var_phi]])
    if not (fit.ok and np.all(np.isfinite(cov))):
        raise ValueError("the readings do not span a line (all points coincide)")
    return np.array([fit.rho, fit.phi]), cov


# ---------------------------------------------------------------------------------------------
# Merge
# ---------------------------------------------------------------------------------------------


def _pair_chi2(line1: _Line, line2: _Line) -> float:
    """χ²(2) statistic of the difference of two independent estimates of (ρ, φ).

    Adjacent segments share no point, so the difference has covariance C1 + C2. The first line
    is re-expressed in the second's convention when their normals point apart ((ρ, φ) ≡
    (−ρ, φ + π), which matters for lines passing near the origin), with the sign of its ρ row
    flipped in C1.
    """
    rho1, phi1, var_rho1, cov1, var_phi1, _, _, _ = line1
    rho2, phi2, var_rho2, cov2, var_phi2, _, _, _ = line2
    e_phi = (phi1 - phi2 + math.pi) % _FULL_TURN - math.pi
    sign = 1.0
    if abs(e_phi) > 0.5 * math.pi:
        sign = -1.0
        e_phi = (e_phi + _FULL_TURN) % _FULL_TURN - math.pi
    e_rho = sign * rho1 - rho2
    a = var_rho1 + var_rho2
    b = sign * cov1 + cov2
    d = var_phi1 + var_phi2
    return (d * e_rho * e_rho - 2.0 * b * e_rho * e_phi + a * e_phi * e_phi) / (a * d - b * b)


def _sum_rows(rows: list[list[float]]) -> list[float]:
    """Element-wise sum of moment rows, left to right (as ``np.add.reduceat`` adds them)."""
    total = list(rows[0])
    for row in rows[1:]:
        total = [a + b for a, b in zip(total, row, strict=True)]
    return total


def _merge(
    moments: list[list[float]], owner: list[int], params: LineExtractionParams
) -> tuple[list[int], list[_Line]]:
    """Merge runs of adjacent segments of one cluster that pass the χ²(2) collinearity test.

    ``moments`` are the segments' moment sums (one row of six per segment); the moments of a
    merged group are their sums. Each round merges every passing pair whose χ² is a local
    minimum among its neighbours (so no segment takes part in two merges at once and the most
    collinear pairs go first), refits, and tests again: at most k − 1 rounds.

    Returns the index of each group's first segment and the groups' fits.
    """
    fits = [_fit_sums(row) for row in moments]
    first = list(range(len(owner)))
    groups = list(owner)
    threshold = params.merge_chi2
    for _ in range(len(owner) - 1):
        n = len(first)
        candidates = [i for i in range(n - 1) if groups[i] == groups[i + 1]]
        if not candidates:
            break
        chi2 = [math.inf] * (n + 1)  # chi2[i + 1] tests groups i and i + 1; padded both ends
        for i in candidates:
            chi2[i + 1] = _pair_chi2(fits[i], fits[i + 1])
        chosen = {
            i + 1
            for i in candidates
            if chi2[i + 1] < threshold and chi2[i + 1] < chi2[i] and chi2[i + 1] <= chi2[i + 2]
        }
        if not chosen:
            break
        heads = [i for i in range(n) if i not in chosen]
        bounds = [*heads[1:], n]
        moments = [_sum_rows(moments[h:t]) for h, t in zip(heads, bounds, strict=True)]
        first = [first[i] for i in heads]
        groups = [groups[i] for i in heads]
        fits = [_fit_sums(row) for row in moments]
    return first, fits


# ---------------------------------------------------------------------------------------------
# End trim
# ---------------------------------------------------------------------------------------------


def _scatter_lines(sums: FloatArray) -> tuple[FloatArray, ...]:
    """The weighted lines of (6, g) moment sums as arrays, ρ unflipped: cos φ, sin φ, ρ, the
    centroid's coordinate ā along the line, S_aa, Σw, and the weighted residual sum of squares
    Σ w d² (the scatter's smaller eigenvalue).
    """
    w, sx, sy, sxx_0, sxy_0, syy_0 = sums
    mx, my = sx / w, sy / w
    sxx = sxx_0 - sx * mx
    syy = syy_0 - sy * my
    dyx = syy - sxx
    sxy2 = -2.0 * (sxy_0 - sx * my)
    phi = 0.5 * np.arctan2(sxy2, dyx)
    c, s = np.cos(phi), np.sin(phi)
    root = np.hypot(dyx, sxy2)
    rss = np.maximum(0.5 * (sxx + syy - root), 0.0)
    return c, s, mx * c + my * s, my * c - mx * s, 0.5 * (root + sxx + syy), w, rss


def _beam_terms(
    pts: _Points, idx: IntArray, c: FloatArray, s: FloatArray, params: LineExtractionParams
) -> FloatArray:
    """The moment terms w (1, x, y, x², xy, y²) of beams ``idx`` (6, g), weighted as
    :func:`_moments` weights them on the line of normal (c, s).
    """
    rows = pts.rows
    x, y, r = rows[0, idx], rows[1, idx], rows[2, idx]
    cos_incidence = rows[3, idx] * c + rows[4, idx] * s
    c2 = cos_incidence * cos_incidence
    var = np.maximum(c2, COS2_INCIDENCE_FLOOR) * params.range_sigma_m**2
    var += (1.0 - c2) * params.bearing_sigma_rad**2 * r * r
    w = 1.0 / var
    return np.stack((w, w * x, w * y, w * x * x, w * x * y, w * y * y))


def _end_outliers(
    pts: _Points,
    sums: FloatArray,
    n_points: IntArray,
    ends: tuple[IntArray, IntArray],
    phi: FloatArray,
    row: IntArray,
    params: LineExtractionParams,
) -> tuple[BoolArray, BoolArray, list[FloatArray]]:
    """Which groups' first and last beams lie off the line fitted through the group's other
    beams by more than ``end_trim_sigmas`` σ, and the two ends' moment terms.

    σ² is the beam's own variance plus the inner line's at that point, both scaled by the
    residual variance factor Σ w d² / dof pooled over the inner lines of each scan (``row``):
    the configured range σ of real logs also covers the walls' unevenness between sightings,
    so the scan's own scatter measures the beams' noise instead, without a setting per sensor.
    """
    c, s = np.cos(phi), np.sin(phi)
    terms = [_beam_terms(pts, e, c, s, params) for e in ends]
    inner = sums - terms[0] - terms[1]
    c_i, s_i, rho_i, a_bar, saa, w_sum, rss = _scatter_lines(inner)
    dof = (n_points - 4).astype(np.float64)
    fitted = (dof > 0) & (saa > 0.0)
    rows = int(row.max()) + 1
    pooled_rss = np.bincount(row[fitted], rss[fitted], minlength=rows)
    pooled_dof = np.bincount(row[fitted], dof[fitted], minlength=rows)
    factor = (pooled_rss / np.maximum(pooled_dof, 1.0))[row]
    limit2 = params.end_trim_sigmas**2 if params.end_trim_sigmas is not None else math.inf
    out = []
    for e, t in zip(ends, terms, strict=True):
        x, y = pts.rows[0, e], pts.rows[1, e]
        d = x * c_i + y * s_i - rho_i
        along = y * c_i - x * s_i - a_bar
        with np.errstate(divide="ignore", invalid="ignore"):
            var = 1.0 / t[0] + 1.0 / w_sum + along * along / saa
            out.append(fitted & (factor > 0.0) & (d * d > limit2 * factor * var))
    return out[0], out[1], terms


def _pull(sums: FloatArray, without: FloatArray) -> FloatArray:
    """(g, 2): how far the beams whose moment terms are ``without`` pull each line in (ρ, φ),
    in the convention the line is reported in (ρ ≥ 0): the line of ``sums`` minus the line of
    ``sums − without``.
    """
    c, s, rho = _scatter_lines(sums)[:3]
    c_i, s_i, rho_i = _scatter_lines(sums - without)[:3]
    turn = c * c_i + s * s_i < 0.0  # the other normal of the same line
    rho_i = np.where(turn, -rho_i, rho_i)
    c_i, s_i = np.where(turn, -c_i, c_i), np.where(turn, -s_i, s_i)
    d_phi = np.arctan2(s * c_i - c * s_i, c * c_i + s * s_i)
    return np.stack((np.where(rho < 0.0, -1.0, 1.0) * (rho - rho_i), d_phi), axis=1)


def trim_line_ends(
    pts: _Points,
    starts: IntArray,
    ends: IntArray,
    first: IntArray,
    phi: FloatArray,
    row: IntArray,
    params: LineExtractionParams,
) -> tuple[IntArray, IntArray, FloatArray, BoolArray]:
    """The segments' bounds with the outlying end beams of each group of segments dropped
    (``end_trim_sigmas``; up to ``end_trim_beams`` rounds, one beam per end and round), and
    (g, 2) the pull on (ρ, φ) of the outlying end beams that could not be dropped (0 for the
    other groups): the caller adds its outer product to the line's covariance, and which
    groups are no line even without that beam (χ²(n − 2) of their scatter past 99.9% in the
    configured σ: the caller drops them).

    At a corner the split keeps the neighbouring wall's beams within ``split_distance_m`` of a
    segment's line at its end, where their lever arm on φ is largest; whether a beam belongs is
    decided against the line through the other beams, in the scan's own noise, not a fixed
    distance. ``first``: each group's first segment; ``phi``: each group's normal (for the
    weights); ``row``: each group's scan (the noise is pooled per scan). No group is cut below
    ``min_points`` beams, nor a segment below two: a short segment whose end is another
    wall's beam keeps it, with a covariance that covers what the beam may have done to it.
    """
    starts, ends = starts.copy(), ends.copy()
    count, m = starts.shape[0], pts.rows.shape[1]
    pull = np.zeros((first.shape[0], 2))
    lost = np.zeros(first.shape[0], dtype=bool)
    last = np.append(first[1:] - 1, count - 1)
    sizes = np.diff(first, append=count)
    single = sizes == 1
    range_var = params.range_sigma_m**2
    bearing_var = params.bearing_sigma_rad**2
    ranges = pts.rows[2]
    bearing_term = bearing_var * ranges * ranges if bearing_var > 0.0 else None
    bounds = np.empty(2 * count, dtype=np.int64)
    for _ in range(params.end_trim_beams):
        bounds[0::2], bounds[1::2] = starts, ends
        runs = np.diff(bounds, prepend=0, append=m)
        segments = _Segments(starts, ends, bounds, runs)
        moments = _moments(pts, segments, phi.repeat(sizes), range_var, bearing_term)
        sums = np.add.reduceat(moments, first, axis=1)
        n_points = np.add.reduceat(ends - starts, first)
        cut_first, cut_last, terms = _end_outliers(
            pts, sums, n_points, (starts[first], ends[last] - 1), phi, row, params
        )
        both = cut_first & cut_last
        room = n_points - cut_first - cut_last >= params.min_points
        room &= ends[first] - starts[first] - cut_first - (both & single) >= 2
        room &= ends[last] - starts[last] - cut_last - (both & single) >= 2
        stuck = np.flatnonzero((cut_first | cut_last) & ~room)
        if stuck.shape[0]:
            without = terms[0][:, stuck] * cut_first[stuck] + terms[1][:, stuck] * cut_last[stuck]
            pull[stuck] = _pull(sums[:, stuck], without)
            # Still no line without the outlier, even in the configured σ (which covers the
            # walls' unevenness; a piece straddling a corner): not reported.
            rss = _scatter_lines(sums[:, stuck] - without)[6]
            dof = n_points[stuck] - cut_first[stuck] - cut_last[stuck] - 2
            lost[stuck] = rss > chdtri(np.maximum(dof, 1), 0.001)
        cut_first &= room
        cut_last &= room
        if not (cut_first.any() or cut_last.any()):
            break
        starts[first[cut_first]] += 1
        ends[last[cut_last]] -= 1
    return starts, ends, pull, lost


# ---------------------------------------------------------------------------------------------
# The whole front end
# ---------------------------------------------------------------------------------------------


def _empty(stamp: float, labelled: bool) -> LineObservations:
    return LineObservations(
        stamp=stamp,
        lines=np.zeros((0, 2)),
        covariances=np.zeros((0, 2, 2)),
        endpoints=np.zeros((0, 2, 2)),
        truth_ids=np.zeros(0, dtype=np.int64) if labelled else None,
    )


def _majority_labels(labels: IntArray, group: IntArray, n_groups: int) -> IntArray:
    """The most frequent label per group (ties go to the smallest label, so −1 wins its ties).

    ``group`` is n_groups for points outside every group.
    """
    values, inverse = np.unique(labels, return_inverse=True)
    n_values = values.shape[0]
    counts = np.bincount(
        group * n_values + inverse.reshape(-1), minlength=(n_groups + 1) * n_values
    )
    return values[counts.reshape(n_groups + 1, n_values)[:n_groups].argmax(axis=1)]


def extract_lines(scan: ScanRecord, params: LineExtractionParams) -> LineObservations:
    """Line segments of one scan, in the robot base frame, with (ρ, φ) covariances.

    Returns lines (k, 2), covariances (k, 2, 2) and endpoints (k, 2, 2) in scan order; k may be
    0 (a scan without valid readings is not an error). With ``scan.beam_labels`` (simulator),
    ``truth_ids`` holds each segment's majority beam label, else None.
    """
    labelled = scan.beam_labels is not None
    if scan.beam_labels is not None and scan.beam_labels.shape != scan.ranges.shape:
        raise ValueError(
            f"beam_labels {scan.beam_labels.shape} and ranges {scan.ranges.shape} differ in shape"
        )
    pts = _valid_points(scan, params)
    if pts.beams.shape[0] < params.min_points:
        return _empty(scan.stamp, labelled)
    pts, clusters = _clusters(pts, scan, params)
    m = pts.beams.shape[0]
    seg_start, seg_end, seg_owner, seg_normal = _split(pts.xy, clusters, params)
    if not seg_start:
        return _empty(scan.stamp, labelled)
    segments = _Segments.of(seg_start, seg_end, m)
    k = len(seg_start)
    range_var = params.range_sigma_m**2
    bearing_var = params.bearing_sigma_rad**2
    ranges = pts.rows[2]
    bearing_term = None
    if bearing_var > 0.0:
        bearing_term = ranges * bearing_var  # (σθ² r) r, in place
        bearing_term *= ranges

    # Fit every segment with weights at its total-least-squares normal (as fit_line does) and
    # merge. A merged group's parts were weighted at their own normals, so when any merge
    # happened every group is refitted with weights at its fitted normal.
    moments = _moments(pts, segments, np.array(seg_normal), range_var, bearing_term)
    first, fits = _merge(moments.T.tolist(), seg_owner, params)
    n_groups = len(first)
    if n_groups == k:  # nothing merged: every group is one segment
        last = first
    else:
        last = [*(f - 1 for f in first[1:]), k - 1]  # each group's last segment
        phi = np.array([fit.phi for fit in fits]).repeat(np.subtract(last, first) + 1)
        rows = _moments(pts, segments, phi, range_var, bearing_term).T.tolist()
        fits = [_fit_sums(_sum_rows(rows[f : t + 1])) for f, t in zip(first, last, strict=True)]
    if params.end_trim_sigmas is not None:
        segments, fits = _trimmed(pts, segments, first, last, fits, params)
    return _observations(scan, pts, segments, first, last, fits, params)


def _trimmed(
    pts: _Points,
    segments: _Segments,
    first: list[int],
    last: list[int],
    fits: list[_Line],
    params: LineExtractionParams,
) -> tuple[_Segments, list[_Line]]:
    """:func:`trim_line_ends` on one scan's groups, and the groups refitted."""
    phi = np.array([fit.phi for fit in fits])
    starts, ends, pull, lost = trim_line_ends(
        pts,
        np.asarray(segments.starts, dtype=np.int64),
        np.asarray(segments.ends, dtype=np.int64),
        np.asarray(first, dtype=np.int64),
        phi,
        np.zeros(len(first), dtype=np.int64),
        params,
    )
    segments = _Segments.of(starts.tolist(), ends.tolist(), pts.rows.shape[1])
    ranges = pts.rows[2]
    bearing_var = params.bearing_sigma_rad**2
    bearing_term = bearing_var * ranges * ranges if bearing_var > 0.0 else None
    spread = phi.repeat(np.subtract(last, first) + 1)
    rows = _moments(pts, segments, spread, params.range_sigma_m**2, bearing_term).T.tolist()
    fits = [_fit_sums(_sum_rows(rows[f : t + 1])) for f, t in zip(first, last, strict=True)]
    for g in np.flatnonzero(pull.any(axis=1) | lost).tolist():
        d_rho, d_phi = pull[g].tolist()
        fit = fits[g]
        fits[g] = fit._replace(
            var_rho=fit.var_rho + d_rho * d_rho,
            cov_rho_phi=fit.cov_rho_phi + d_rho * d_phi,
            var_phi=fit.var_phi + d_phi * d_phi,
            ok=fit.ok and not lost[g],
        )
    return segments, fits


def _observations(
    scan: ScanRecord,
    pts: _Points,
    segments: _Segments,
    first: list[int],
    last: list[int],
    fits: list[_Line],
    params: LineExtractionParams,
) -> LineObservations:
    """The groups' lines, covariances and end points (the projections of the first point of a
    group's first segment and the last point of its last segment onto its line), without the
    groups shorter than ``min_length_m`` or degenerate; their majority labels when labelled.
    """
    n_groups = len(first)
    min_length = params.min_length_m
    x_at, y_at = pts.rows[0].item, pts.rows[1].item
    seg_starts, seg_ends = segments.starts, segments.ends
    # Flat rows, reshaped once: numpy builds arrays from nested sequences slowly.
    lines: list[float] = []
    covs: list[float] = []
    endpoints: list[float] = []
    keep: list[int] = []
    for g, (rho, phi, var_rho, cov, var_phi, ok, c, s) in enumerate(fits):  # one unpacking
        i0, i1 = seg_starts[first[g]], seg_ends[last[g]] - 1
        x0, y0, x1, y1 = x_at(i0), y_at(i0), x_at(i1), y_at(i1)
        off0 = x0 * c + y0 * s - rho
        off1 = x1 * c + y1 * s - rho
        x0, y0, x1, y1 = x0 - off0 * c, y0 - off0 * s, x1 - off1 * c, y1 - off1 * s
        # Every segment holds at least min_points points (_split drops smaller pieces), so
        # only the length and degenerate fits remain to filter.
        if not (ok and _hypot(x1 - x0, y1 - y0) >= min_length):
            continue
        keep.append(g)
        lines += (rho, phi)
        covs += (var_rho, cov, cov, var_phi)
        endpoints += (x0, y0, x1, y1)
    if not keep:
        return _empty(scan.stamp, scan.beam_labels is not None)
    truth_ids: IntArray | None = None
    if scan.beam_labels is not None:
        labels = np.asarray(scan.beam_labels, dtype=np.int64).reshape(-1)[pts.beams]
        sizes = np.subtract(last, first) + 1
        group_of_point = segments.spread(np.arange(n_groups).repeat(sizes), fill=n_groups)
        truth_ids = _majority_labels(labels, group_of_point.astype(np.int64), n_groups)[keep]
    k = len(keep)
    # One array for the three, each a contiguous slice of it.
    values = np.array(lines + covs + endpoints)
    return LineObservations(
        scan.stamp,
        values[: 2 * k].reshape(k, 2),
        values[2 * k : 6 * k].reshape(k, 2, 2),
        values[6 * k :].reshape(k, 2, 2),
        truth_ids,
    )
