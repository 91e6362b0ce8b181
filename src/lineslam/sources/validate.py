"""The checks every record passes on its way out of a reader: no NaN or inf reaches the filter.

Each file reader's pass goes through :func:`validated`. A record whose numbers cannot be right
(a NaN pose, an infinite angle increment, a laser 10 km from the robot, a stamp in the year
30,000) is refused with a SourceError naming the file, the record and the field. What the
formats themselves allow is kept: a range reading of NaN or ±inf is a normal "no return" (the
line extractor and ICP skip it); finite readings beyond :data:`MAX_RANGE_M` cannot be real
returns and are turned into +inf (no return) and counted in ``counts``.

The bounds are far outside anything a 2D robot produces and far inside what float arithmetic
survives (squares and products of them stay finite), so they never reject real data and keep
overflow out of the filter.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import replace

import numpy as np

from lineslam.errors import SourceError
from lineslam.records import (
    FloatArray,
    LineObservations,
    MotionRecord,
    OdometryRecord,
    PointObservations,
    Record,
    ScanRecord,
    TruthRecord,
)

#: |x|, |y| of any pose, increment, landmark or laser mount (m): 1,000 km.
MAX_COORDINATE_M = 1e6
#: |stamp| (s): about year 5138 in Unix time; Victoria Park's pose ids are far below.
MAX_STAMP_S = 1e11
#: Finite range readings beyond this (m) are not returns of any 2D laser: treated as no return;
#: a larger (or infinite) range_max is lowered to it, which changes no reading's validity.
MAX_RANGE_M = 1e5
#: |angle_min| of a scan (rad), |angle_increment| at most π (two beams half a turn apart).
MAX_SCAN_ANGLE_RAD = 4.0 * math.pi
#: Laser mount offset from the base (m): a laser 1 km from the robot is a corrupt transform.
MAX_LASER_OFFSET_M = 1e3
#: Variances (m², rad²) of increments and measurements.
MAX_VARIANCE = 1e12


def _bad(where: str, what: str, value: object) -> SourceError:
    return SourceError(f"{where}: {what} {value!r} is not a usable number")


def _check_real(value: float, bound: float, where: str, what: str) -> None:
    if not (math.isfinite(value) and abs(value) <= bound):
        raise _bad(where, what, value)


def _check_pose(pose: FloatArray, where: str, what: str, bound: float = MAX_COORDINATE_M) -> None:
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape[0] != 3:
        raise SourceError(f"{where}: {what} has {p.shape[0]} values, expected 3")
    _check_real(float(p[0]), bound, where, f"{what} x")
    _check_real(float(p[1]), bound, where, f"{what} y")
    _check_real(float(p[2]), MAX_COORDINATE_M, where, f"{what} θ")


def _check_covariances(cov: FloatArray, where: str, what: str) -> None:
    c = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        raise SourceError(f"{where}: {what} covariance holds NaN or inf")
    if c.size and np.max(np.abs(c)) > MAX_VARIANCE:
        raise SourceError(f"{where}: {what} covariance holds a term beyond {MAX_VARIANCE:g}")
    sym = c if c.ndim == 3 else c[None]
    if not np.allclose(sym, np.swapaxes(sym, -1, -2), rtol=1e-9, atol=1e-12):
        raise SourceError(f"{where}: {what} covariance is not symmetric")
    if sym.size and np.min(np.linalg.eigvalsh(sym)) < 0.0:
        raise SourceError(f"{where}: {what} covariance is not positive semi-definite")


def _check_scan(scan: ScanRecord, where: str, counts: Counter[str]) -> ScanRecord:
    _check_real(scan.angle_min, MAX_SCAN_ANGLE_RAD, where, "scan angle_min")
    inc = scan.angle_increment
    if not (math.isfinite(inc) and 0.0 < abs(inc) <= math.pi):
        raise _bad(where, "scan angle_increment", inc)
    _check_real(scan.range_min, MAX_RANGE_M, where, "scan range_min")
    if math.isnan(scan.range_max) or scan.range_max <= max(scan.range_min, 0.0):
        raise SourceError(
            f"{where}: scan range_max {scan.range_max!r} is not above range_min {scan.range_min!r}"
        )
    if scan.range_max > MAX_RANGE_M:  # +inf or absurd: readings beyond are no return anyway
        scan = replace(scan, range_max=MAX_RANGE_M)
    _check_pose(scan.laser_pose, where, "laser pose", bound=MAX_LASER_OFFSET_M)
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    if ranges.ndim != 1:
        raise SourceError(f"{where}: scan ranges have shape {ranges.shape}, expected (n,)")
    beyond = np.isfinite(ranges) & (np.abs(ranges) > MAX_RANGE_M)
    if beyond.any():
        counts["ranges beyond 100 km (taken as no return)"] += int(beyond.sum())
        ranges = ranges.copy()
        ranges[beyond] = math.inf
        return replace(scan, ranges=ranges)
    return scan


def _check_points(obs: PointObservations, where: str) -> None:
    z = np.asarray(obs.measurements, dtype=np.float64)
    if z.ndim != 2 or z.shape[1] != 2:
        raise SourceError(f"{where}: point measurements have shape {z.shape}, expected (k, 2)")
    if not np.all(np.isfinite(z)):
        raise SourceError(f"{where}: a point measurement holds NaN or inf")
    if z.size and (np.max(np.abs(z[:, 0])) > MAX_COORDINATE_M or np.min(z[:, 0]) < 0.0):
        raise SourceError(f"{where}: a point range is negative or beyond {MAX_COORDINATE_M:g} m")
    if z.size and np.max(np.abs(z[:, 1])) > MAX_SCAN_ANGLE_RAD:
        raise SourceError(f"{where}: a point bearing is beyond ±4π")
    _check_covariances(obs.covariances, where, "point measurement")


def _check_lines(obs: LineObservations, where: str) -> None:
    for name, values in (("line", obs.lines), ("endpoint", obs.endpoints)):
        v = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(v)) or (v.size and np.max(np.abs(v)) > MAX_COORDINATE_M):
            raise SourceError(f"{where}: a {name} holds NaN, inf or a huge value")
    _check_covariances(obs.covariances, where, "line observation")


def check_record(record: Record, where: str, counts: Counter[str]) -> Record:
    """``record`` if its numbers are usable (possibly with far ranges set to no return);
    raises SourceError naming ``where`` and the field otherwise."""
    _check_real(record.stamp, MAX_STAMP_S, where, "stamp")
    if isinstance(record, ScanRecord):
        return _check_scan(record, where, counts)
    if isinstance(record, OdometryRecord | TruthRecord):
        _check_pose(record.pose, where, "pose")
    elif isinstance(record, MotionRecord):
        _check_pose(record.delta, where, "motion increment")
        if record.covariance is not None:
            _check_covariances(record.covariance, where, "motion increment")
    elif isinstance(record, PointObservations):
        _check_points(record, where)
    elif isinstance(record, LineObservations):
        _check_lines(record, where)
    return record


_KINDS = {
    ScanRecord: "scan",
    OdometryRecord: "odometry",
    TruthRecord: "truth pose",
    MotionRecord: "motion",
    PointObservations: "point observations",
    LineObservations: "line observations",
}


def validated(
    records: Iterator[Record], name: str, counts: Counter[str] | None = None
) -> Iterator[Record]:
    """``records`` with every record checked by :func:`check_record`; errors name ``name``, the
    record's number (1-based, in time order) and its kind and stamp."""
    counts = Counter() if counts is None else counts
    try:
        for index, record in enumerate(records, start=1):
            kind = _KINDS.get(type(record), type(record).__name__)
            where = f"{name}: record {index} ({kind} at t={record.stamp!r})"
            yield check_record(record, where, counts)
    finally:
        close = getattr(records, "close", None)
        if close is not None:
            close()  # stopping early closes the reader's files now, not at GC time
