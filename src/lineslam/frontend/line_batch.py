"""Line extraction of many scans at once: the same lines as :func:`extract_lines`, scan for scan.

:func:`extract_lines` spends most of a scan's time in numpy's per-call overhead (about 240
small calls and a Python visit per segment). Offline, nothing forces one scan at a time: the
lines of a scan do not depend on the filter. :func:`extract_lines_batch` lays the valid points
of a chunk of scans out as the rows of one (scans, width) array and runs every stage over all
of them together:

- the cluster cuts are one elementwise pass over all neighbour pairs;
- split-and-merge runs breadth first: every pending segment of every scan is tested and cut
  in the same few calls (segment sums from per-scan prefix sums, segment-wise maxima by
  ``np.maximum.reduceat``, the first index of a maximum by ``np.minimum.reduceat`` over the
  positions that reach it), level by level;
- the weighted fits, the merge rounds' χ² tests and the end points are arrays over all
  segments of all scans.

Each number is computed by the same floating-point operations, in the same order, as the
scan-at-a-time code (the tests check equality segment for segment): ``math.atan2`` and
``math.hypot`` through lists where numpy's own versions round differently, sums of segment
moments left to right as ``_sum_rows`` adds them. One test differs in form: whether a point
lies farther than ``split_distance_m`` from a segment's line is computed elementwise here and
by a BLAS product there, so the two could disagree only for a point at that distance to within
an ulp. Scans that could reach ``max_segments`` (the budget depends on the order segments are
visited in) and full 360° scans whose ends join (a per-scan rotation) take the scan-at-a-time
split and clusters.
"""

from __future__ import annotations

import ctypes
import functools
import math
import platform
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lineslam.arrays import FloatArray, IntArray
from lineslam.frontend.line_extraction import (
    LineExtractionParams,
    _beam_directions,
    _Cluster,
    _clusters,
    _empty,
    _is_full_turn,
    _jump_table,
    _majority_labels,
    _moments,
    _Points,
    _Segments,
    _split,
    _valid_points,
    trim_line_ends,
)
from lineslam.records import LineObservations, ScanRecord

__all__ = ["batch_size", "extract_lines_batch", "retain_freed_memory"]

#: Points per batch: numpy's per-call cost is shared by the batch. Measured: 180 beams gain
#: up to 90 scans a batch, 682–1,080 beams up to 24–32 (≈ 26,000 points), then the arrays
#: outgrow the caches. Without retain_freed_memory every batch faults its pages in anew.
POINTS_PER_BATCH = 32768
#: Below this many scans per batch (scans of many beams) batching does not pay.
MIN_SCANS_PER_BATCH = 8
MAX_SCANS_PER_BATCH = 64

BoolArray = NDArray[np.bool_]

_PAD_BEAM = 1 << 40  # beam index of the padding: a gap wider than any scan's


class _Layout:
    """The valid points of the batch's non-empty scans as rows of (5, scans, width) arrays.

    Row b holds scan b's m_b points in its first m_b columns; the rest is zero (width exceeds
    every m_b by one, so a segment's exclusive end and a scan's stop position are always
    inside the row). Points are addressed by their flat index b·width + i.
    """

    def __init__(self, counts: IntArray) -> None:
        self.counts = counts
        self.width = int(counts.max()) + 1
        b = counts.shape[0]
        self.rows = np.zeros((5, b, self.width))
        self.beams = np.full((b, self.width), _PAD_BEAM, dtype=np.int64)
        self.flat = self.rows.reshape(5, b * self.width)
        self.row_start = np.arange(b, dtype=np.int64) * self.width

    @staticmethod
    def of_points(points: list[_Points]) -> _Layout:
        layout = _Layout(np.array([p.beams.shape[0] for p in points], dtype=np.int64))
        for i, p in enumerate(points):
            layout.set_row(i, p)
        return layout

    def set_row(self, r: int, pts: _Points) -> None:
        m = pts.beams.shape[0]
        self.rows[:, r, :m] = pts.rows
        self.beams[r, :m] = pts.beams

    def row(self, r: int) -> _Points:
        """Scan r's points (views into the layout)."""
        m = int(self.counts[r])
        return _Points(self.beams[r, :m], self.rows[:, r, :m])

    @property
    def size(self) -> int:
        return int(self.flat.shape[1])

    def points(self) -> _Points:
        """All rows as one flat point set (the padding included)."""
        return _Points(self.beams.reshape(-1), self.flat)

    def prefix(self) -> NDArray[np.complex128]:
        """Per-row running sums as :func:`_prefix_sums` forms them for one scan, flattened:
        column b·width + j holds the sums over row b's first j points.
        """
        b, w = self.counts.shape[0], self.width
        f = np.empty((3, b, w), dtype=np.complex128)
        f[:, :, 0] = 0.0
        z = f[0, :, 1:]
        z.real = self.rows[0, :, : w - 1]
        z.imag = self.rows[1, :, : w - 1]
        np.multiply(z, z, out=f[1, :, 1:])
        np.multiply(z, z.conj(), out=f[2, :, 1:])
        np.cumsum(f, axis=2, out=f)
        return f.reshape(3, b * w)


def _cluster_starts(
    layout: _Layout, scans: list[ScanRecord], params: LineExtractionParams
) -> BoolArray:
    """(scans, width): True where a cluster starts (the cuts of ``_clusters``, all rows at once)."""
    grazing = math.radians(params.cluster_grazing_deg)
    max_step = params.max_gap_beams + 1
    x, y, r = layout.rows[0], layout.rows[1], layout.rows[2]
    gaps = layout.beams[:, 1:] - layout.beams[:, :-1]
    sx = x[:, 1:] - x[:, :-1]
    sx *= sx
    sy = y[:, 1:] - y[:, :-1]
    sy *= sy
    allowed = np.minimum(r[:, :-1], r[:, 1:])
    steps = np.minimum(gaps, max_step)
    increments = [abs(s.angle_increment) for s in scans]
    if all(inc == increments[0] for inc in increments):
        allowed *= _jump_table(increments[0], grazing, max_step)[steps]
    else:
        tables = np.stack([_jump_table(inc, grazing, max_step) for inc in increments])
        allowed *= np.take_along_axis(tables, steps, axis=1)
    allowed += 3.0 * params.range_sigma_m
    np.maximum(allowed, params.cluster_jump_m, out=allowed)
    allowed *= allowed
    sx += sy
    starts = np.empty(layout.beams.shape, dtype=bool)
    starts[:, 0] = True
    np.greater(sx, allowed, out=starts[:, 1:])
    starts[:, 1:] |= gaps > max_step
    starts[:, 1:] &= np.arange(1, layout.width) < layout.counts[:, None]
    return starts


class _Clusters:
    """Clusters of the batch, in flat point indices, with the scan-at-a-time ones merged in."""

    def __init__(self, layout: _Layout, starts: BoolArray, rings: dict[int, bool]) -> None:
        marks = starts.copy()
        rows = np.arange(starts.shape[0])
        marks[rows, layout.counts] = True  # each row's stop
        pos = np.flatnonzero(marks)
        is_start = starts.reshape(-1)[pos]
        self.start = pos[is_start]
        self.end = pos[1:][is_start[:-1]]
        self.ring = np.zeros(self.start.shape[0], dtype=bool)
        for row, ring in rings.items():
            if ring:
                self.ring[np.searchsorted(self.start, layout.row_start[row])] = True


def _runs(bounds: IntArray, size: int) -> IntArray:
    """Lengths of the alternating gap/segment runs of interleaved bounds over ``size`` points."""
    edges = np.empty(bounds.shape[0] + 2, dtype=np.int64)
    edges[0] = 0
    edges[1:-1] = bounds
    edges[-1] = size
    return np.diff(edges)


def _interleave(starts: IntArray, ends: IntArray) -> IntArray:
    out = np.empty(2 * starts.shape[0], dtype=np.int64)
    out[0::2] = starts
    out[1::2] = ends
    return out


def _per_segment(
    values: Sequence[FloatArray] | FloatArray, runs: IntArray, fill: float
) -> FloatArray:
    """r rows of one value per segment, spread over the segments' points: (r, size); the
    points between segments get ``fill``.
    """
    table = np.empty((len(values), runs.shape[0]))
    table[:, 0::2] = fill
    for row, v in zip(table, values, strict=True):
        row[1::2] = v
    return table.repeat(runs, axis=1)


def _atan2(y: FloatArray, x: FloatArray) -> FloatArray:
    """``math.atan2`` elementwise (numpy's arctan2 rounds differently in the last bit)."""
    return np.array([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist(), strict=True)])


def _hypot(x: FloatArray, y: FloatArray) -> FloatArray:
    """``math.hypot`` elementwise (CPython's own algorithm, not libm's)."""
    return np.array([math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)])


# ---------------------------------------------------------------------------------------------
# Split, breadth first
# ---------------------------------------------------------------------------------------------


class _Pending:
    """Segments still to test: flat starts, (exclusive) ends and cluster ids, in flat order."""

    __slots__ = ("end", "owner", "start")

    def __init__(self, start: IntArray, end: IntArray, owner: IntArray) -> None:
        self.start, self.end, self.owner = start, end, owner


class _Found:
    """Final segments collected level by level (any order; sorted at the end)."""

    def __init__(self) -> None:
        self.parts: list[tuple[IntArray, IntArray, IntArray, FloatArray]] = []

    def add(self, start: IntArray, end: IntArray, owner: IntArray, phi: FloatArray) -> None:
        if start.shape[0]:
            self.parts.append((start, end, owner, phi))

    def sorted(self) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
        if not self.parts:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, empty, np.zeros(0)
        start, end, owner, phi = (np.concatenate(c) for c in zip(*self.parts, strict=True))
        order = np.argsort(start, kind="stable")
        return start[order], end[order], owner[order], phi[order]


def _children(seg: _Pending, cut_at: IntArray, min_points: int) -> tuple[_Pending, BoolArray]:
    """The pieces either side of each breakpoint (the breakpoint joins neither), in flat order,
    without those under ``min_points``; and which segments were split at all.
    """
    split = (cut_at > seg.start) & (cut_at < seg.end - 1)
    s, e, own, j = seg.start[split], seg.end[split], seg.owner[split], cut_at[split]
    starts = _interleave(s, j + 1)
    ends = _interleave(j, e)
    keep = ends - starts >= min_points
    return _Pending(starts[keep], ends[keep], own.repeat(2)[keep]), split


def _ring_cuts(x: FloatArray, y: FloatArray, seg: _Pending) -> IntArray:
    """A closed contour is no line: cut it at the point farthest from its start."""
    cut_at = np.zeros(seg.start.shape[0], dtype=np.int64)
    for i, (s, e) in enumerate(zip(seg.start.tolist(), seg.end.tolist(), strict=True)):
        far = (x[s:e] - x[s]) ** 2 + (y[s:e] - y[s]) ** 2
        cut_at[i] = s + int(far.argmax())
    return cut_at


def _tls_level(
    prefix: NDArray[np.complex128], seg: _Pending, guard: FloatArray, threshold2: float
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray, BoolArray]:
    """Every segment's total-least-squares line as ``_split`` computes it (mean, normal φ) and
    the two bounds of the residual test: (mean x, mean y, φ, surely within, surely cut).
    """
    d = prefix[:, seg.end] - prefix[:, seg.start]
    z1r, z1i, z2r, z2i, z3r = d[0].real, d[0].imag, d[1].real, d[1].imag, d[2].real
    n = (seg.end - seg.start).astype(np.float64)
    mr, mi = z1r / n, z1i / n
    cr = z1r * mr
    cr -= z1i * mi
    cr -= z2r
    ci = z1r * mi
    ci += z1i * mr
    ci -= z2i
    phi = 0.5 * _atan2(ci, cr)
    q = z1r * mr
    q += z1i * mi
    residual = z3r - q
    residual -= np.hypot(cr, ci)  # abs() of a Python complex is libm's hypot, as numpy's
    residual *= 0.5
    g = guard[seg.start]
    within = residual <= threshold2 - g
    cut = residual > n * threshold2 + g
    return mr, mi, phi, within, cut


def _far_from_line(
    xy: FloatArray, seg: _Pending, mr: FloatArray, mi: FloatArray, phi: FloatArray, limit: float
) -> BoolArray:
    """Whether some point of each segment lies farther than ``limit`` from its line."""
    cos, sin = np.cos(phi), np.sin(phi)
    rho = mr * cos
    rho += mi * sin
    bounds = _interleave(seg.start, seg.end)
    runs = _runs(bounds, xy.shape[1])
    normal = _per_segment((cos, sin), runs, 0.0)
    normal *= xy
    dist = normal[0]
    dist += normal[1]
    high = np.maximum.reduceat(dist, bounds)[::2]
    low = np.minimum.reduceat(dist, bounds)[::2]
    high -= rho
    np.subtract(rho, low, out=low)
    return (high > limit) | (low > limit)


def _chord_cuts(xy: FloatArray, seg: _Pending) -> IntArray:
    """The point of each segment farthest from the chord through its end points, as
    ``_split`` picks it (the first maximum of the signed distance or the first minimum, the
    farther one; ties to the maximum).
    """
    x, y = xy[0], xy[1]
    size = x.shape[0]
    x0, y0 = x[seg.start], y[seg.start]
    vx = x[seg.end - 1] - x0
    vy = y[seg.end - 1] - y0
    c0 = x0 * vy
    c0 -= y0 * vx
    bounds = _interleave(seg.start, seg.end)
    runs = _runs(bounds, size)
    chord = _per_segment((vy, vx), runs, 0.0)
    cross = np.empty((2, size))
    np.multiply(x, chord[0], out=cross[0])
    cross[0] -= y * chord[1]
    np.negative(cross[0], out=cross[1])  # the first minimum is the first maximum of −cross
    peak = np.maximum.reduceat(cross, bounds, axis=1)[:, ::2]
    at_peak = cross == _per_segment(peak, runs, math.nan)  # never true between segments
    # The first position at a peak from a segment's start on is inside it (its peak is).
    highest, lowest = np.flatnonzero(at_peak[0]), np.flatnonzero(at_peak[1])
    kmax = highest[np.searchsorted(highest, seg.start)]
    kmin = lowest[np.searchsorted(lowest, seg.start)]
    # cross[kmax] − c0 ≥ c0 − cross[kmin], with cross[kmin] = −peak[1]
    above = peak[0] - c0
    below = c0 + peak[1]
    return np.where(above >= below, kmax, kmin)


def _split_batch(
    layout: _Layout, pending: _Pending, ring: BoolArray, params: LineExtractionParams
) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
    """``_split`` of every pending segment of every scan, one level of the recursion at a
    time. Returns the final segments' flat starts, ends, cluster ids and normals, in flat order.
    """
    threshold = params.split_distance_m
    threshold2 = threshold * threshold
    xy = layout.flat[0:2]
    prefix = layout.prefix()
    # _split's guard, per scan, spread over the scan's flat indices
    totals = prefix[2, layout.row_start + layout.counts].real
    guard = np.repeat(1e-12 * totals, layout.width)
    found = _Found()
    if ring.any():
        rings = _Pending(pending.start[ring], pending.end[ring], pending.owner[ring])
        children, split = _children(rings, _ring_cuts(xy[0], xy[1], rings), params.min_points)
        keep = ~split
        found.add(rings.start[keep], rings.end[keep], rings.owner[keep], np.zeros(keep.sum()))
        rest = ~ring
        pending = _Pending(
            *(
                np.concatenate((a[rest], b))
                for a, b in (
                    (pending.start, children.start),
                    (pending.end, children.end),
                    (pending.owner, children.owner),
                )
            )
        )
        order = np.argsort(pending.start, kind="stable")
        pending = _Pending(pending.start[order], pending.end[order], pending.owner[order])
    # Each level consumes a breakpoint per split segment: m levels always suffice.
    for _ in range(layout.width + 1):
        if not pending.start.shape[0]:
            break
        mr, mi, phi, within, cut = _tls_level(prefix, pending, guard, threshold2)
        check = ~(within | cut)
        if check.any():
            sub = _Pending(pending.start[check], pending.end[check], pending.owner[check])
            cut[check] = _far_from_line(xy, sub, mr[check], mi[check], phi[check], threshold)
        final = ~cut
        found.add(pending.start[final], pending.end[final], pending.owner[final], phi[final])
        if not cut.any():
            break
        seg = _Pending(pending.start[cut], pending.end[cut], pending.owner[cut])
        pending, split = _children(seg, _chord_cuts(xy, seg), params.min_points)
        unsplit = ~split
        found.add(seg.start[unsplit], seg.end[unsplit], seg.owner[unsplit], phi[cut][unsplit])
    else:
        raise AssertionError("split level bound exceeded")
    return found.sorted()


# ---------------------------------------------------------------------------------------------
# Fits and merge, all segments at once
# ---------------------------------------------------------------------------------------------


class _Fits:
    """``_fit_sums`` of every column of a (6, k) moment array, as arrays."""

    __slots__ = ("cos", "cov_rho_phi", "ok", "phi", "rho", "sin", "var_phi", "var_rho")

    def __init__(self, sums: FloatArray) -> None:
        w, sx, sy, sxx_0, sxy_0, syy_0 = sums
        mx, my = sx / w, sy / w
        sxx = sxx_0 - sx * mx
        syy = syy_0 - sy * my
        dyx = syy - sxx
        sxy2 = -2.0 * (sxy_0 - sx * my)
        phi = 0.5 * _atan2(sxy2, dyx)
        c, s = np.cos(phi), np.sin(phi)
        rho = mx * c + my * s
        flip = rho < 0.0
        if flip.any():
            rho[flip] = -rho[flip]
            # _wrap(φ + π)
            phi[flip] = math.pi - np.remainder(math.pi - (phi[flip] + math.pi), 2.0 * math.pi)
            c[flip] = -c[flip]
            s[flip] = -s[flip]
        a_bar = my * c - mx * s
        saa = 0.5 * (_hypot(dyx, sxy2) + sxx + syy)
        self.ok = saa > 1e-9 * (sxx_0 + syy_0)
        self.var_phi = 1.0 / np.maximum(saa, 1e-300)
        self.cov_rho_phi = a_bar * self.var_phi
        self.var_rho = a_bar * self.cov_rho_phi + 1.0 / w
        self.rho, self.phi, self.cos, self.sin = rho, phi, c, s

    def take(self, index: IntArray | BoolArray) -> _Fits:
        out = object.__new__(_Fits)
        for name in _Fits.__slots__:
            setattr(out, name, getattr(self, name)[index])
        return out

    def put(self, index: IntArray, other: _Fits) -> None:
        for name in _Fits.__slots__:
            getattr(self, name)[index] = getattr(other, name)

    def replace(self, where: BoolArray, other: _Fits) -> None:
        for name in _Fits.__slots__:
            getattr(self, name)[where] = getattr(other, name)[where]


def _pair_chi2(a: _Fits, b: _Fits) -> FloatArray:
    """``_pair_chi2`` of each pair (a[i], b[i]), elementwise in the same operation order."""
    two_pi = 2.0 * math.pi
    e_phi = np.remainder(a.phi - b.phi + math.pi, two_pi) - math.pi
    apart = np.abs(e_phi) > 0.5 * math.pi
    sign = np.where(apart, -1.0, 1.0)
    e_phi = np.where(apart, np.remainder(e_phi + two_pi, two_pi) - math.pi, e_phi)
    e_rho = sign * a.rho - b.rho
    va = a.var_rho + b.var_rho
    vb = sign * a.cov_rho_phi + b.cov_rho_phi
    vd = a.var_phi + b.var_phi
    num = vd * e_rho * e_rho - 2.0 * vb * e_rho * e_phi + va * e_phi * e_phi
    return np.asarray(num / (va * vd - vb * vb), dtype=np.float64)


def _merge_batch(
    moments: FloatArray, owner: IntArray, params: LineExtractionParams
) -> tuple[IntArray, _Fits]:
    """``_merge`` of all segments of all scans at once (owners differ between scans, so no
    group ever spans two). Returns each group's first segment and the groups' fits.
    """
    fits = _Fits(moments)
    first = np.arange(owner.shape[0])
    groups = owner
    threshold = params.merge_chi2
    for _ in range(owner.shape[0]):
        n = first.shape[0]
        candidate = groups[:-1] == groups[1:]
        if not candidate.any():
            break
        pairs = np.flatnonzero(candidate)
        chi2 = np.full(n + 1, math.inf)  # chi2[i + 1] tests groups i and i + 1
        chi2[pairs + 1] = _pair_chi2(fits.take(pairs), fits.take(pairs + 1))
        inner = chi2[1:-1]
        chosen = candidate & (inner < threshold) & (inner < chi2[:-2]) & (inner <= chi2[2:])
        if not chosen.any():
            break
        joined = np.zeros(n, dtype=bool)
        joined[1:] = chosen  # group i + 1 joins group i
        heads = ~joined
        merged = moments[:, heads]
        position = np.cumsum(heads) - 1
        tails = np.flatnonzero(joined)
        merged[:, position[tails - 1]] += moments[:, tails]
        moments, first, groups = merged, first[heads], groups[heads]
        fits = fits.take(heads)
        changed = position[tails - 1]
        fits.put(changed, _Fits(moments[:, changed]))  # the others are as they were
    return first, fits


def _sum_groups(rows: FloatArray, first: IntArray, count: int) -> FloatArray:
    """Sums of the (6, k) columns of each group of segments first[g] … first[g + 1] − 1, added
    left to right as ``_sum_rows`` adds them.
    """
    sizes = np.diff(first, append=count)
    total = rows[:, first]
    for j in range(1, int(sizes.max())):
        more = sizes > j
        total[:, more] += rows[:, first[more] + j]
    return total


# ---------------------------------------------------------------------------------------------
# The whole batch
# ---------------------------------------------------------------------------------------------


def _same_geometry(scans: list[ScanRecord]) -> bool:
    """Whether all scans share beam count, angles, range limits and laser pose."""

    def key(scan: ScanRecord) -> tuple[object, ...]:
        return (
            scan.ranges.shape,
            scan.angle_min,
            scan.angle_increment,
            scan.range_min,
            scan.range_max,
            tuple(np.asarray(scan.laser_pose, dtype=np.float64).tolist()),
        )

    first = key(scans[0])
    return all(key(scan) == first for scan in scans[1:])


def _uniform_points(
    scans: list[ScanRecord], params: LineExtractionParams
) -> tuple[list[int], _Layout | None]:
    """``_valid_points`` of scans of one geometry, all at once, straight into the layout:
    the indices of the scans with at least ``min_points`` points, and their layout.
    """
    scan = scans[0]
    ranges = np.stack([np.asarray(s.ranges, dtype=np.float64).reshape(-1) for s in scans])
    cap = float(scan.range_max)
    if params.max_valid_range_m is not None:
        cap = min(cap, params.max_valid_range_m)
    valid = (ranges > scan.range_min) & (ranges < cap)
    if not math.isfinite(cap):
        valid &= np.isfinite(ranges)
    counts = np.count_nonzero(valid, axis=1)
    kept = np.flatnonzero(counts >= params.min_points)
    if not kept.shape[0]:
        return [], None
    if kept.shape[0] < counts.shape[0]:
        ranges, valid, counts = ranges[kept], valid[kept], counts[kept]
    layout = _Layout(counts.astype(np.int64))
    n = ranges.shape[1]
    beams = np.broadcast_to(np.arange(n), ranges.shape)[valid]  # row by row, in scan order
    lx, ly, lt = np.asarray(scan.laser_pose, dtype=np.float64).tolist()
    table = _beam_directions(n, scan.angle_min, scan.angle_increment, lt)
    values = np.empty((5, beams.shape[0]))
    np.take(table, beams, axis=1, out=values[3:5])
    values[2] = ranges[valid]
    np.multiply(values[3:5], values[2], out=values[0:2])  # as _valid_points places them
    values[0] += lx
    values[1] += ly
    # Row r's i-th valid point goes to column i: a boolean mask fills the rows in that order
    # (3x faster than assigning through flat indices).
    filled = np.arange(layout.width) < layout.counts[:, None]
    for k in range(5):
        layout.rows[k][filled] = values[k]
    layout.beams[filled] = beams
    return kept.tolist(), layout


class _Prepared:
    """The batch's non-empty scans laid out, their clusters, and which scans take the
    scan-at-a-time split.
    """

    def __init__(self, scans: list[ScanRecord], params: LineExtractionParams) -> None:
        self.index: list[int] = []  # position of each laid-out scan in the batch
        layout: _Layout | None = None
        if _same_geometry(scans):
            self.index, layout = _uniform_points(scans, params)
        else:
            points = []
            for i, scan in enumerate(scans):
                pts = _valid_points(scan, params)
                if pts.x.shape[0] >= params.min_points:
                    self.index.append(i)
                    points.append(pts)
            if points:
                layout = _Layout.of_points(points)
        self.scans = [scans[i] for i in self.index]
        if layout is None:
            return
        self.layout = layout
        # Beams increase along every row until full turns are rotated: cut them first.
        starts = _cluster_starts(layout, self.scans, params)
        joined: dict[int, list[_Cluster]] = {}  # rows whose clusters _clusters made
        for r, scan in enumerate(self.scans):
            if _is_full_turn(scan.ranges.shape[0], scan.angle_increment):
                pts, joined[r] = _clusters(layout.row(r), scan, params)
                layout.set_row(r, pts)
        for r, clusters in joined.items():
            starts[r] = False
            starts[r, [c.start for c in clusters]] = True
        rings = {r: clusters[0].ring for r, clusters in joined.items()}
        self.clusters = _Clusters(layout, starts, rings)
        # The budget cannot bind when every segment there could be is within it (see _split).
        self.alone = layout.counts // params.min_points + 1 > params.max_segments


def _split_all(
    prep: _Prepared, params: LineExtractionParams
) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
    """Final segments of every scan: flat starts, ends, cluster ids, normals, in flat order."""
    layout, clusters = prep.layout, prep.clusters
    row = clusters.start // layout.width
    big = (clusters.end - clusters.start >= params.min_points) & ~prep.alone[row]
    ids = np.arange(clusters.start.shape[0])
    pending = _Pending(clusters.start[big], clusters.end[big], ids[big])
    start, end, owner, phi = _split_batch(layout, pending, clusters.ring[big], params)
    if not prep.alone.any():
        return start, end, owner, phi
    parts = [(start, end, owner, phi)]
    for r in np.flatnonzero(prep.alone).tolist():
        offset = int(layout.row_start[r])
        mine = np.flatnonzero(row == r)
        local = [
            _Cluster(s - offset, e - offset, g)
            for s, e, g in zip(
                clusters.start[mine].tolist(),
                clusters.end[mine].tolist(),
                clusters.ring[mine].tolist(),
                strict=True,
            )
        ]
        s, e, own, normals = _split(prep.layout.row(r).xy, local, params)
        parts.append(
            (
                np.array(s, dtype=np.int64) + offset,
                np.array(e, dtype=np.int64) + offset,
                np.array(own, dtype=np.int64) + int(mine[0]),
                np.array(normals, dtype=np.float64),
            )
        )
    start, end, owner, phi = (np.concatenate(c) for c in zip(*parts, strict=True))
    order = np.argsort(start, kind="stable")
    return start[order], end[order], owner[order], phi[order]


def _fitted_groups(
    prep: _Prepared,
    segments: _Segments,
    owner: IntArray,
    normals: FloatArray,
    params: LineExtractionParams,
) -> tuple[IntArray, _Fits]:
    """The merged groups (first segment of each) and their fits, as ``extract_lines`` fits
    them: weights at each segment's normal, merge, then, in scans where anything merged, every
    group refitted with weights at its fitted normal.
    """
    layout = prep.layout
    pts = layout.points()
    range_var = params.range_sigma_m**2
    bearing_var = params.bearing_sigma_rad**2
    bearing_term = bearing_var * pts.ranges * pts.ranges if bearing_var > 0.0 else None
    moments = _moments(pts, segments, normals, range_var, bearing_term)
    first, fits = _merge_batch(moments, owner, params)
    count = owner.shape[0]
    seg_row = np.asarray(segments.starts) // layout.width
    rows = layout.counts.shape[0]
    merged = np.bincount(seg_row[first], minlength=rows) < np.bincount(seg_row, minlength=rows)
    if merged.any():
        sizes = np.diff(first, append=count)
        phi = fits.phi.repeat(sizes)
        again = _moments(pts, segments, phi, range_var, bearing_term)
        refit = _Fits(_sum_groups(again, first, count))
        fits.replace(merged[seg_row[first]], refit)
    return first, fits


def _trimmed_batch(
    prep: _Prepared,
    segments: _Segments,
    first: IntArray,
    fits: _Fits,
    params: LineExtractionParams,
) -> tuple[_Segments, _Fits]:
    """``trim_line_ends`` on every group of the batch (noise pooled per scan), refitted."""
    layout = prep.layout
    pts = layout.points()
    starts, ends = np.asarray(segments.starts), np.asarray(segments.ends)
    row = starts[first] // layout.width
    phi = np.asarray(fits.phi, dtype=np.float64)
    starts, ends, pull, lost = trim_line_ends(pts, starts, ends, first, phi, row, params)
    bounds = _interleave(starts, ends)
    segments = _Segments(starts, ends, bounds, _runs(bounds, layout.size))
    count = starts.shape[0]
    bearing_var = params.bearing_sigma_rad**2
    bearing_term = bearing_var * pts.ranges * pts.ranges if bearing_var > 0.0 else None
    spread = phi.repeat(np.diff(first, append=count))
    again = _moments(pts, segments, spread, params.range_sigma_m**2, bearing_term)
    fits = _Fits(_sum_groups(again, first, count))
    d_rho, d_phi = pull[:, 0], pull[:, 1]
    fits.var_rho = fits.var_rho + d_rho * d_rho
    fits.cov_rho_phi = fits.cov_rho_phi + d_rho * d_phi
    fits.var_phi = fits.var_phi + d_phi * d_phi
    fits.ok &= ~lost
    return segments, fits


def _columns(values: Sequence[FloatArray], keep: IntArray) -> FloatArray:
    """The kept entries of each array as the columns of one (kept, len(values)) array."""
    out = np.empty((keep.shape[0], len(values)))
    for j, v in enumerate(values):
        np.take(v, keep, out=out[:, j])
    return out


def _observations_batch(
    prep: _Prepared,
    segments: _Segments,
    first: IntArray,
    fits: _Fits,
    params: LineExtractionParams,
) -> list[LineObservations]:
    """``_observations`` of every laid-out scan, in order."""
    layout = prep.layout
    starts, ends = np.asarray(segments.starts), np.asarray(segments.ends)
    x, y = layout.flat[0], layout.flat[1]
    i0 = starts[first]
    i1 = ends[np.append(first[1:] - 1, starts.shape[0] - 1)] - 1
    c, s, rho = fits.cos, fits.sin, fits.rho
    x0, y0, x1, y1 = x[i0], y[i0], x[i1], y[i1]
    off0 = x0 * c + y0 * s - rho
    off1 = x1 * c + y1 * s - rho
    x0, y0, x1, y1 = x0 - off0 * c, y0 - off0 * s, x1 - off1 * c, y1 - off1 * s
    keep = np.flatnonzero(fits.ok & (_hypot(x1 - x0, y1 - y0) >= params.min_length_m))
    lines = _columns((rho, fits.phi), keep)
    covs = _columns((fits.var_rho, fits.cov_rho_phi, fits.cov_rho_phi, fits.var_phi), keep)
    covs = covs.reshape(-1, 2, 2)
    endpoints = _columns((x0, y0, x1, y1), keep).reshape(-1, 2, 2)
    rows = layout.counts.shape[0]
    kept_row = i0[keep] // layout.width
    cuts = np.searchsorted(kept_row, np.arange(rows + 1)).tolist()
    group_cuts = np.searchsorted(i0 // layout.width, np.arange(rows + 1)).tolist()
    out: list[LineObservations] = []
    for r, scan in enumerate(prep.scans):
        a, b = cuts[r], cuts[r + 1]
        labelled = scan.beam_labels is not None
        if a == b:
            out.append(_empty(scan.stamp, labelled))
            continue
        truth_ids: IntArray | None = None
        if labelled:
            truth_ids = _scan_labels(prep, r, starts, ends, first, group_cuts, keep[a:b])
        out.append(LineObservations(scan.stamp, lines[a:b], covs[a:b], endpoints[a:b], truth_ids))
    return out


def _scan_labels(
    prep: _Prepared,
    r: int,
    starts: IntArray,
    ends: IntArray,
    first: IntArray,
    group_cuts: list[int],
    kept: IntArray,
) -> IntArray:
    """The majority beam labels of scan r's kept groups (``kept``: flat group indices)."""
    scan = prep.scans[r]
    assert scan.beam_labels is not None
    offset = int(prep.layout.row_start[r])
    g0, g1 = group_cuts[r], group_cuts[r + 1]
    s0 = int(first[g0])
    s1 = int(first[g1]) if g1 < first.shape[0] else starts.shape[0]
    local = _Segments.of(
        (starts[s0:s1] - offset).tolist(),
        (ends[s0:s1] - offset).tolist(),
        prep.layout.row(r).beams.shape[0],
    )
    n_groups = g1 - g0
    sizes = np.diff(first[g0:g1], append=s1)
    group_of_point = local.spread(np.arange(n_groups).repeat(sizes), fill=n_groups)
    labels = np.asarray(scan.beam_labels, dtype=np.int64).reshape(-1)[prep.layout.row(r).beams]
    return _majority_labels(labels, group_of_point.astype(np.int64), n_groups)[kept - g0]


#: What glibc may keep of freed memory (and below which it serves arrays from its heap).
RETAINED_BYTES = 64 << 20
_MMAP_BYTES = 16 << 20


@functools.cache
def retain_freed_memory() -> bool:
    """Ask glibc's allocator to keep freed memory for reuse instead of returning it to the
    system after every batch. A batch's arrays are a few MB; by default glibc hands them back
    when they are freed and the next batch faults every page in again (30 faults a scan at 361
    beams, 90 at 1,080: more time than the extraction itself). One call per process; the
    process then keeps up to ``RETAINED_BYTES`` of freed heap. False where the allocator is not
    glibc's (nothing changes then).
    """
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(mallopt(m_trim_threshold, RETAINED_BYTES)) and bool(
        mallopt(m_mmap_threshold, _MMAP_BYTES)
    )


def batch_size(beams: int) -> int:
    """Scans per batch for scans of ``beams`` beams (1: extract them one at a time)."""
    size = min(POINTS_PER_BATCH // max(beams, 1), MAX_SCANS_PER_BATCH)
    return size if size >= MIN_SCANS_PER_BATCH else 1


def extract_lines_batch(
    scans: Sequence[ScanRecord], params: LineExtractionParams
) -> list[LineObservations]:
    """:func:`extract_lines` of each scan, computed for all of them together (see the module
    docstring); the same lines, covariances, end points and labels, in the same order.
    """
    batch = list(scans)
    for scan in batch:
        if scan.beam_labels is not None and scan.beam_labels.shape != scan.ranges.shape:
            raise ValueError(
                f"beam_labels {scan.beam_labels.shape} and ranges {scan.ranges.shape} "
                "differ in shape"
            )
    out: list[LineObservations | None] = [None] * len(batch)
    prep = _Prepared(batch, params) if batch else None
    if prep is not None and prep.scans:
        start, end, owner, normals = _split_all(prep, params)
        if start.shape[0]:
            bounds = _interleave(start, end)
            segments = _Segments(start, end, bounds, _runs(bounds, prep.layout.size))
            first, fits = _fitted_groups(prep, segments, owner, normals, params)
            if params.end_trim_sigmas is not None:
                segments, fits = _trimmed_batch(prep, segments, first, fits, params)
            found = _observations_batch(prep, segments, first, fits, params)
            for i, obs in zip(prep.index, found, strict=True):
                out[i] = obs
    return [
        obs if obs is not None else _empty(scan.stamp, scan.beam_labels is not None)
        for scan, obs in zip(batch, out, strict=True)
    ]
