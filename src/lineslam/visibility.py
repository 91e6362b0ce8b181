"""Which map features the sensor should have seen at a step: the basis of feature deletion.

A feature is missed when it is predicted in view but not observed; ``map.max_misses`` misses
in a row delete it (see ``pipeline.Slam._delete_unseen``). Both tests are conservative: a
feature at the edge of the sensor's reach, or of being reported at all, is not in view.
Pure functions of the pose estimate, the features and the step's scan.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lineslam.config import MapConfig
from lineslam.features.base import FloatArray
from lineslam.geometry import compose, stacked_segments, wrap_angle
from lineslam.records import ScanRecord

#: A line counts as in view only with this many times the observer's minimum length and
#: number of beams visible.
VIEW_MARGIN = 1.5
#: Points: margins on range and field of view.
POINT_RANGE_MARGIN_M = 0.5
POINT_FOV_MARGIN_DEG = 5.0
#: Lines: samples along the extent, and the most grazing incidence still counted as seen.
LINE_SAMPLE_STEP_M = 0.05
MAX_INCIDENCE_DEG = 75.0


def _beams(scan: ScanRecord, bearing: FloatArray) -> tuple[np.ndarray, np.ndarray]:
    """Beam index of each bearing (laser frame) and whether it lies inside the scan."""
    n_beams = int(np.asarray(scan.ranges).shape[0])
    beam = np.rint((bearing - scan.angle_min) / scan.angle_increment).astype(int)
    if abs(scan.angle_increment) * n_beams >= 2.0 * np.pi - 1e-6:  # a full turn wraps
        beam %= n_beams
    return beam, (beam >= 0) & (beam < n_beams)


def points_in_view(
    pose: FloatArray, points: FloatArray, scan: ScanRecord | None, config: MapConfig
) -> list[bool]:
    """Points (n, 2) within ``view_range_m`` and ``view_fov_deg`` (centred ahead), with margins;
    with a scan of the instant also not occluded: the beam toward the point does not return
    shorter than the point by more than ``occlusion_margin_m``. Without a scan only range and
    field of view are known."""
    from lineslam.features.points import POINT_MODEL

    values = np.asarray(points, dtype=float).reshape(-1, 2)
    pred, _, _ = POINT_MODEL.predict(pose, values)
    ok = pred[:, 0] < config.view_range_m - POINT_RANGE_MARGIN_M
    if config.view_fov_deg < 360.0:
        half = 0.5 * np.deg2rad(config.view_fov_deg) - np.deg2rad(POINT_FOV_MARGIN_DEG)
        ok &= np.abs(pred[:, 1]) <= half
    if scan is not None and ok.any():
        laser = compose(pose, np.asarray(scan.laser_pose, dtype=float))
        d = values - laser[:2]
        dist = np.hypot(d[:, 0], d[:, 1])
        beam, inside = _beams(scan, wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - laser[2]))
        reading = np.full(values.shape[0], np.nan)
        reading[inside] = np.asarray(scan.ranges, dtype=float)[beam[inside]]
        free = (reading >= dist - config.occlusion_margin_m) | np.isposinf(reading)
        ok &= inside & free
    return [bool(v) for v in ok]


def lines_in_view(
    pose: FloatArray,
    extents: Sequence[FloatArray | None],
    scan: ScanRecord | None,
    config: MapConfig,
    *,
    observer_min_length_m: float,
    observer_min_points: int,
    max_valid_range_m: float | None = None,
) -> list[bool]:
    """Whether the line observer should have reported each line, judged on its observed extent.

    Needs the step's scan (its field of view and occlusions); without one no line counts as in
    view. The extent is sampled every ≤ 5 cm; a sample is visible when it is within range
    (``view_range_m`` and the scan's range_max), inside the scan's field of view, not seen at
    grazing incidence (> 75°), and its beam does not return shorter than the sample by more
    than ``occlusion_margin_m`` (a return beyond the line, or none, means it should have been
    hit). A line is in view when its longest visible run spans at least
    max(``min_visible_length_m``, 1.5 × the observer's minimum length) and covers 1.5 × the
    observer's minimum number of beams.
    """
    if scan is None:
        return [False] * len(extents)
    laser = compose(pose, np.asarray(scan.laser_pose, dtype=float))
    ranges = np.asarray(scan.ranges, dtype=float)
    cap = float(scan.range_max)
    if max_valid_range_m is not None:
        cap = min(cap, max_valid_range_m)
    max_range = min(config.view_range_m, cap)
    min_len = max(config.min_visible_length_m, VIEW_MARGIN * observer_min_length_m)
    min_beams = int(np.ceil(VIEW_MARGIN * observer_min_points))
    cos_grazing = np.cos(np.deg2rad(MAX_INCIDENCE_DEG))
    segs = _segment_array(extents)
    a, b = segs[:, 0], segs[:, 1]
    length = np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])
    judged = np.flatnonzero(_segments_within(laser[:2], segs, max_range) & (length >= min_len))
    out = np.zeros(len(extents), dtype=bool)
    if judged.size and min_beams > _BEAM_BOUND_SLACK_BEAMS:
        # Most lines in range lie outside the field of view or subtend too few beams: no
        # sampling needed to know that they are not in view (each line is judged alone).
        judged = judged[_may_span_beams(laser, segs[judged], scan, min_beams)]
    if judged.size == 0:
        return out.tolist()
    # Sample all judged lines at once: sample s belongs to line seg[s], at t = i / (k − 1).
    a, b, length = a[judged], b[judged], length[judged]
    k = np.maximum(2, np.ceil(length / LINE_SAMPLE_STEP_M).astype(int) + 1)
    first = np.concatenate([[0], np.cumsum(k)[:-1]])
    seg = np.repeat(np.arange(judged.size), k)
    i = np.arange(seg.size) - first[seg]
    t = i * (1.0 / (k - 1))[seg]  # as np.linspace(0, 1, k) computes it, ends exact
    t[first + k - 1] = 1.0
    ab = b - a
    # x and y apart: gathers from 1-D arrays (the same arithmetic as on (n, 2) rows).
    dx = a[:, 0][seg] + t * ab[:, 0][seg] - laser[0]
    dy = a[:, 1][seg] + t * ab[:, 1][seg] - laser[1]
    dist = np.hypot(dx, dy)
    # Bearings only for the samples within range, the rest of the tests only for those also
    # inside the scan's field of view: the others are not visible whatever they are (and
    # their beam is never read).
    near = np.flatnonzero((dist < max_range) & (dist > scan.range_min))
    dx, dy = dx[near], dy[near]
    near_beam, inside = _beams(scan, wrap_angle(np.arctan2(dy, dx) - laser[2]))
    near, dx, dy, beam_in = near[inside], dx[inside], dy[inside], near_beam[inside]
    dist_in, seg_in = dist[near], seg[near]
    direction = ab / length[:, None]
    incidence = np.abs(dy * direction[:, 0][seg_in] - dx * direction[:, 1][seg_in])
    facing = incidence / np.maximum(dist_in, 1e-9) > cos_grazing
    reading = ranges[beam_in[facing]]
    seen = (np.isinf(reading) | (reading >= cap)) | (
        reading >= dist_in[facing] - config.occlusion_margin_m
    )
    if np.count_nonzero(seen) < min_beams:
        # Every line needs min_beams visible samples in its run: none can be in view (often
        # so, and the runs below are most of the cost).
        return out.tolist()
    unoccluded = np.zeros(seg.size, dtype=bool)
    unoccluded[near[facing]] = seen
    beam = np.zeros(seg.size, dtype=int)
    beam[near] = beam_in
    start, stop = _longest_runs(unoccluded, first, k)
    s0, s1 = first + start, first + np.maximum(stop, 1) - 1
    span = np.where(stop - start >= 2, (t[s1] - t[s0]) * length, 0.0)
    beams = _distinct_in_runs(beam, s0, stop - start)
    out[judged] = (span >= min_len) & (beams >= min_beams)
    return out.tolist()


#: The beams an arc of bearings may show beyond its width in beam steps: rint takes at most
#: L + 2 values over an interval of length L, and the arc may meet the scan in two pieces.
_BEAM_BOUND_SLACK_BEAMS = 4
#: Slack on that bound (rad): far above the rounding of the bearings.
_BEARING_SLACK = 1e-9


def _may_span_beams(
    laser: FloatArray, segs: FloatArray, scan: ScanRecord, min_beams: int
) -> np.ndarray:
    """A necessary condition for :func:`lines_in_view`'s beam count, per segment (k, 2, 2):
    the arc of bearings under which the laser sees the segment, cut to the scan's field of
    view, spans at least min_beams − 4 beam steps. Every sample of the segment lies on that
    arc, and the samples of a visible run show at most (its part inside the field of view) /
    step + 4 distinct beams."""
    step = abs(float(scan.angle_increment))
    n_beams = int(np.asarray(scan.ranges).shape[0])
    ax, ay = segs[:, 0, 0] - laser[0], segs[:, 0, 1] - laser[1]
    bx, by = segs[:, 1, 0] - laser[0], segs[:, 1, 1] - laser[1]
    arc = np.arctan2(np.abs(ax * by - ay * bx), ax * bx + ay * by)  # [0, π]
    fov = n_beams * step
    if fov >= 2.0 * np.pi:
        cover = arc
    else:
        # Bearings from the field of view's first edge, in [0, 2π); the field is [0, fov).
        first = min(scan.angle_min, scan.angle_min + (n_beams - 1) * scan.angle_increment)
        edge = float(laser[2]) + first - 0.5 * step
        ga = np.mod(np.arctan2(ay, ax) - edge, 2.0 * np.pi)
        gb = np.mod(np.arctan2(by, bx) - edge, 2.0 * np.pi)
        lo, hi = np.minimum(ga, gb), np.maximum(ga, gb)
        inside = np.maximum(np.minimum(hi, fov) - lo, 0.0)  # the arc [lo, hi]
        # The arc through 0 instead: [hi, 2π) and [0, lo].
        wrapped = np.minimum(lo, fov) + np.maximum(fov - hi, 0.0)
        cover = np.where(hi - lo > np.pi, wrapped, inside)
    need = (min_beams - _BEAM_BOUND_SLACK_BEAMS) * step - _BEARING_SLACK
    return np.asarray((cover >= need) | (arc >= np.pi - _BEARING_SLACK))


def _segment_array(extents: Sequence[FloatArray | None]) -> FloatArray:
    """Extents as one (n, 2, 2) array, NaN for features without one."""
    return stacked_segments(extents)


def _longest_runs(
    mask: np.ndarray, first: np.ndarray, k: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per group of ``mask`` (group g = mask[first[g] : first[g] + k[g]]), [start, stop) of its
    longest run of True relative to the group (the earliest of equal runs; (0, 0) when none),
    as :func:`longest_run` gives for each group alone."""
    groups = first.size
    start_out, stop_out = np.zeros(groups, dtype=int), np.zeros(groups, dtype=int)
    # A run begins at a True after a False or at its group's first sample, and ends likewise.
    begins, ends = mask.copy(), mask.copy()
    begins[1:] &= ~mask[:-1]
    ends[:-1] &= ~mask[1:]
    last = first + k - 1
    begins[first] = mask[first]
    ends[last] = mask[last]
    starts, stops = np.flatnonzero(begins), np.flatnonzero(ends) + 1
    if starts.size == 0:
        return start_out, stop_out
    group = np.searchsorted(first, starts, side="right") - 1
    order = np.lexsort((starts, -(stops - starts), group))  # longest first, then earliest
    best = order[np.flatnonzero(np.diff(np.concatenate([[-1], group[order]])))]
    g = group[best]
    start_out[g] = starts[best] - first[g]
    stop_out[g] = stops[best] - first[g]
    return start_out, stop_out


def _distinct_in_runs(values: np.ndarray, begin: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Number of distinct values[begin[g] : begin[g] + count[g]] for each group g."""
    groups = begin.size
    total = int(count.sum())
    if total == 0:
        return np.zeros(groups, dtype=int)
    owner = np.repeat(np.arange(groups), count)
    offsets = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    picked = values[np.repeat(begin, count) + offsets]
    order = np.lexsort((picked, owner))
    o, v = owner[order], picked[order]
    fresh = np.ones(total, dtype=bool)
    fresh[1:] = (o[1:] != o[:-1]) | (v[1:] != v[:-1])
    return np.bincount(o[fresh], minlength=groups)


def _segments_within(origin: FloatArray, segs: FloatArray, max_range: float) -> np.ndarray:
    """Whether any point of each segment (n, 2, 2) lies within ``max_range`` of ``origin``
    (a cheap pre-filter: most of a large map is out of range)."""
    ax, ay = segs[:, 0, 0], segs[:, 0, 1]
    abx, aby = segs[:, 1, 0] - ax, segs[:, 1, 1] - ay
    ox, oy = float(origin[0]), float(origin[1])
    length2 = abx * abx + aby * aby
    t = ((ox - ax) * abx + (oy - ay) * aby) / np.where(length2 > 0, length2, 1.0)
    t = np.clip(t, 0.0, 1.0)
    dist = np.hypot(ax + t * abx - ox, ay + t * aby - oy)
    return np.asarray(dist < max_range)


def longest_run(mask: np.ndarray) -> tuple[int, int]:
    """[start, stop) of the longest run of True in a 1-D mask ((0, 0) when none)."""
    padded = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    if edges.size == 0:
        return 0, 0
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])
