"""CARMEN logs (``.clf``, ``.log``, and gzip of either): laser scans and odometry.

Messages read (everything else, and ``#`` lines, is skipped and counted in ``skipped``):

``FLASER n r1..rn x y θ odom_x odom_y odom_θ ipc_ts host logger_ts``
    Old-style front laser, 180° span starting at −90°. With an even n (Intel: 180, Freiburg:
    360) the beams are 180/n degrees apart (−90° … +90° − step); with an odd n (181, 361, the
    SICK's inclusive modes) they are 180/(n−1) apart and cover both ends. Yields an
    OdometryRecord (the odom triple) and then a ScanRecord with the same stamp. The laser sits
    at the robot centre (``laser_pose`` zeros): in both shared logs the two triples are the same
    pose, and in corrected logs (Freiburg 079) the laser triple is a corrected pose in another
    frame than the odometry, so ⊖odom ⊕ laser would be meaningless there.
``RLASER``
    The rear laser, same format; its ``laser_pose`` is (0, 0, π).
``ROBOTLASER1 type start fov res max_range acc rem_mode n r.. m rem.. laser_pose robot_pose
tv rv fwd_safety side_safety turn_axis ipc_ts host logger_ts``
    Yields OdometryRecord(robot pose) and a ScanRecord whose laser pose in the base frame is
    ⊖robot ⊕ laser; ``range_max`` is the message's max_range (its no-return value).
``RAWLASER1..4 type start fov res max_range acc rem_mode n r.. m rem.. ipc_ts host logger_ts``
    A scan without pose information (``laser_pose`` zeros).
``ODOM x y θ tv rv accel ipc_ts host logger_ts`` → OdometryRecord.
``TRUEPOS x y θ odom_x odom_y odom_θ ipc_ts host logger_ts`` (CARMEN simulator) → TruthRecord.

Stamps are the ipc timestamp (the first of the trailing pair), as written. FLASER/RLASER have no
range_max field: readings ≥ ``options.max_valid_range_m or 81.0`` m are invalid (``range_max``),
which catches the SICK no-return codes 81.83 (Intel, 4,172 readings) and 81.91 m (Freiburg) and
keeps every real return (the largest in the shared logs is 36.6 m).

Time order. Messages pass through a reorder buffer of ``reorder_window_s`` (1 s) of data time:
lines out of order by less than that are sorted into place. A message with a zero timestamp
(CARMEN's "unset") is skipped. A message older than records already emitted (out of order by
more than the window) is, for ODOM/TRUEPOS, dropped and counted; for a laser message it is a
SourceError, because silently losing scans would hide a broken log. The Freiburg corrected log
needs this: after each FLASER it repeats the corrected pose as an ODOM line whose timestamp is
0 (4,772 lines) or uninitialised garbage (19 lines, e.g. 1.2e-71).
"""

from __future__ import annotations

import gzip
import heapq
import logging
import zlib
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from lineslam.errors import SourceError
from lineslam.geometry import between
from lineslam.records import (
    FloatArray,
    OdometryRecord,
    Record,
    ScanRecord,
    TruthRecord,
)
from lineslam.sources.base import FileSource, SourceOptions, parse_floats, require_file

logger = logging.getLogger(__name__)

#: Default FLASER/RLASER validity threshold (m); see the module docstring.
FLASER_MAX_VALID_RANGE_M = 81.0

LASER_MESSAGES = frozenset(
    {"FLASER", "RLASER", "ROBOTLASER1", "RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4"}
)
POSE_MESSAGES = frozenset({"ODOM", "TRUEPOS"})


class CarmenSource(FileSource):
    """Reads a CARMEN log front to back; see the module docstring for the message formats.

    After (or during) a pass, ``skipped`` counts what was not turned into records, by reason.
    """

    kind = "carmen"

    def __init__(
        self,
        path: Path,
        options: SourceOptions | None = None,
        *,
        reorder_window_s: float = 1.0,
    ) -> None:
        path = Path(path)
        require_file(path, "CARMEN log")
        super().__init__(path, options or SourceOptions())
        if reorder_window_s < 0.0:
            raise ValueError("reorder_window_s must be ≥ 0")
        self.reorder_window_s = reorder_window_s
        self.flaser_range_max = self.options.max_valid_range_m or FLASER_MAX_VALID_RANGE_M
        self.skipped: Counter[str] = Counter()

    # -- reading --------------------------------------------------------------------------

    def _open(self) -> IO[bytes] | gzip.GzipFile:
        """The log as a binary stream (gunzipped for .gz); the caller closes it."""
        path = Path(self.path or "")
        try:
            if path.suffix == ".gz":
                return gzip.open(path, "rb")
            return open(path, "rb")
        except OSError as err:
            raise SourceError(f"{self.name}: cannot open: {err.strerror or err}") from err

    def _lines(self) -> Iterator[tuple[int, list[str], bool]]:
        """(line number, fields, whether the line is complete) of every non-empty, non-comment
        line; I/O errors → SourceError. A line without its newline is the last of a file cut
        short; a gzip stream cut short ends the pass with a warning."""
        lineno = 0
        with self._open() as fh:
            try:
                for raw in fh:
                    lineno += 1
                    try:
                        line = raw.decode("utf-8")
                    except UnicodeDecodeError as err:
                        raise SourceError(
                            f"{self.name}:{lineno}: not text (invalid UTF-8 at byte "
                            f"{err.start}); is this a CARMEN log?"
                        ) from err
                    tokens = line.split()
                    if tokens and not tokens[0].startswith("#"):
                        yield lineno, tokens, raw.endswith(b"\n")
            except EOFError as err:  # a gzip stream cut short: keep what was read
                logger.warning(
                    "%s:%d: log ends early (%s); using the lines before", self.name, lineno + 1, err
                )
                self.skipped["truncated end of the log"] += 1
            except (OSError, zlib.error) as err:
                raise SourceError(
                    f"{self.name}:{lineno + 1}: cannot read ({err}); truncated or corrupt file?"
                ) from err

    def _records(self) -> Iterator[Record]:
        self.skipped = Counter()
        window = self.reorder_window_s
        heap: list[tuple[float, int, Record]] = []
        seq = 0
        newest = -np.inf
        last_out = -np.inf
        emitted = 0
        for lineno, tokens, complete in self._lines():
            kind = tokens[0]
            where = f"{self.name}:{lineno}"
            try:
                parsed = self._parse(kind, tokens, where)
            except SourceError as err:
                if not complete:
                    logger.warning("%s (the last line, cut short): skipped", err)
                    self.skipped[f"{kind} cut short at the end of the log"] += 1
                    continue
                if not self.options.skip_bad_records:
                    raise
                logger.warning("%s: skipped (skip_bad_records)", err)
                self.skipped[f"bad {kind} record"] += 1
                continue
            if parsed is None:
                self.skipped[kind] += 1
                continue
            stamp, records = parsed
            if stamp == 0.0:
                self.skipped[f"{kind} with zero timestamp"] += 1
                continue
            if stamp < last_out:
                if kind in LASER_MESSAGES:
                    raise SourceError(
                        f"{where}: {kind} at t={stamp!r} is {last_out - stamp:.3f} s older than "
                        f"records already read (out of time order beyond the {window:g} s "
                        "reorder window)"
                    )
                self.skipped[f"{kind} out of time order"] += 1
                continue
            for record in records:
                heapq.heappush(heap, (stamp, seq, record))
                seq += 1
            newest = max(newest, stamp)
            while heap and heap[0][0] < newest - window:
                last_out, _, record = heapq.heappop(heap)
                emitted += 1
                yield record
        while heap:
            _, _, record = heapq.heappop(heap)
            emitted += 1
            yield record
        if self.skipped:
            logger.info("%s: skipped %s", self.name, dict(self.skipped))
        if emitted == 0:
            raise SourceError(
                f"{self.name}: no FLASER, RLASER, ROBOTLASER1, RAWLASER or ODOM messages "
                "(empty, or not a CARMEN log)"
            )

    # -- messages ------------------------------------------------------------------------

    def _parse(self, kind: str, tokens: list[str], where: str) -> tuple[float, list[Record]] | None:
        """One message → (stamp, records); None for message types that are not read."""
        if kind in ("FLASER", "RLASER"):
            return self._flaser(kind, tokens, where)
        if kind == "ROBOTLASER1":
            return self._robotlaser(kind, tokens, where)
        if kind.startswith("RAWLASER") and kind in LASER_MESSAGES:
            return self._rawlaser(kind, tokens, where)
        if kind in POSE_MESSAGES:
            return self._pose(kind, tokens, where)
        return None

    def _stamp(self, tokens: list[str], where: str, kind: str) -> float:
        ipc, logger_ts = parse_floats([tokens[-3], tokens[-1]], where, f"{kind} timestamp")
        del logger_ts  # parsed only to reject corrupt lines; the ipc time is the stamp
        if not np.isfinite(ipc):
            raise SourceError(f"{where}: {kind} timestamp {tokens[-3]!r} is not finite")
        return float(ipc)

    def _pose_fields(self, tokens: list[str], where: str, what: str) -> FloatArray:
        pose = parse_floats(tokens, where, what)
        if not np.all(np.isfinite(pose)):
            raise SourceError(f"{where}: {what} {' '.join(tokens)!r} is not finite")
        return pose

    def _flaser(self, kind: str, tokens: list[str], where: str) -> tuple[float, list[Record]]:
        n = _count(tokens, 1, where, kind, "number of readings")
        got = len(tokens) - 11
        if got != n:
            raise SourceError(f"{where}: {kind} has {max(got, 0)} ranges, header says {n}")
        ranges = parse_floats(tokens[2 : 2 + n], where, f"{kind} range")
        odom = self._pose_fields(tokens[5 + n : 8 + n], where, f"{kind} odometry pose")
        self._pose_fields(tokens[2 + n : 5 + n], where, f"{kind} laser pose")
        stamp = self._stamp(tokens, where, kind)
        step = np.pi / (n - 1) if n % 2 == 1 and n > 1 else np.pi / max(n, 1)
        laser_pose = np.array([0.0, 0.0, np.pi if kind == "RLASER" else 0.0])
        scan = ScanRecord(
            stamp=stamp,
            angle_min=-np.pi / 2.0,
            angle_increment=float(step),
            ranges=ranges,
            range_min=0.0,
            range_max=float(self.flaser_range_max),
            laser_pose=laser_pose,
        )
        return stamp, [OdometryRecord(stamp, odom), scan]

    def _laser_header(
        self, kind: str, tokens: list[str], where: str, trailer: int
    ) -> tuple[FloatArray, FloatArray, int]:
        """Header (type … accuracy, 7 values), ranges, and the index after the remissions."""
        if len(tokens) < 9:
            raise SourceError(f"{where}: {kind} has {len(tokens)} fields, the header needs 9")
        header = parse_floats(tokens[1:8], where, f"{kind} header")
        n = _count(tokens, 8, where, kind, "number of readings")
        if len(tokens) < 10 + n:
            raise SourceError(
                f"{where}: {kind} has {max(len(tokens) - 9, 0)} ranges, header says {n}"
            )
        ranges = parse_floats(tokens[9 : 9 + n], where, f"{kind} range")
        m = _count(tokens, 9 + n, where, kind, "number of remissions")
        expected = 10 + n + m + trailer
        if len(tokens) != expected:
            raise SourceError(
                f"{where}: {kind} has {len(tokens)} fields, expected {expected} for {n} ranges "
                f"and {m} remissions (truncated or corrupt line)"
            )
        parse_floats(tokens[10 + n : 10 + n + m], where, f"{kind} remission")
        return header, ranges, 10 + n + m

    def _scan(
        self,
        stamp: float,
        header: FloatArray,
        ranges: FloatArray,
        laser_pose: FloatArray,
        where: str,
        kind: str,
    ) -> ScanRecord:
        _type, start, _fov, resolution, max_range, _acc, _mode = header
        if not (np.isfinite(start) and np.isfinite(resolution) and resolution != 0.0):
            raise SourceError(
                f"{where}: {kind} start angle {start!r} / resolution {resolution!r} not usable"
            )
        if np.isnan(max_range) or max_range <= 0.0:
            raise SourceError(f"{where}: {kind} max_range {max_range!r} is not positive")
        range_max = float(max_range)
        if self.options.max_valid_range_m is not None:
            range_max = min(range_max, self.options.max_valid_range_m)
        return ScanRecord(
            stamp=stamp,
            angle_min=float(start),
            angle_increment=float(resolution),
            ranges=ranges,
            range_min=0.0,
            range_max=range_max,
            laser_pose=laser_pose,
        )

    def _robotlaser(self, kind: str, tokens: list[str], where: str) -> tuple[float, list[Record]]:
        header, ranges, i = self._laser_header(kind, tokens, where, trailer=14)
        laser = self._pose_fields(tokens[i : i + 3], where, f"{kind} laser pose")
        robot = self._pose_fields(tokens[i + 3 : i + 6], where, f"{kind} robot pose")
        parse_floats(tokens[i + 6 : i + 11], where, f"{kind} velocity/safety")
        stamp = self._stamp(tokens, where, kind)
        scan = self._scan(stamp, header, ranges, between(robot, laser), where, kind)
        return stamp, [OdometryRecord(stamp, robot), scan]

    def _rawlaser(self, kind: str, tokens: list[str], where: str) -> tuple[float, list[Record]]:
        header, ranges, _ = self._laser_header(kind, tokens, where, trailer=3)
        stamp = self._stamp(tokens, where, kind)
        return stamp, [self._scan(stamp, header, ranges, np.zeros(3), where, kind)]

    def _pose(self, kind: str, tokens: list[str], where: str) -> tuple[float, list[Record]]:
        if len(tokens) != 10:
            raise SourceError(f"{where}: {kind} has {len(tokens)} fields, expected 10")
        pose = self._pose_fields(tokens[1:4], where, f"{kind} pose")
        parse_floats(tokens[4:7], where, kind)
        stamp = self._stamp(tokens, where, kind)
        record: Record = OdometryRecord(stamp, pose) if kind == "ODOM" else TruthRecord(stamp, pose)
        return stamp, [record]


def _count(tokens: list[str], index: int, where: str, kind: str, what: str) -> int:
    """A non-negative integer count field."""
    token = tokens[index] if index < len(tokens) else ""
    try:
        value = int(token)
    except ValueError as err:
        raise SourceError(f"{where}: {kind} {what} {token[:20]!r} is not an integer") from err
    if value < 0:
        raise SourceError(f"{where}: {kind} {what} is negative ({value})")
    return value
