"""The one reader interface every data source implements, its options, and shared helpers.

A source is a context manager and an iterable of time-ordered :mod:`lineslam.records`. It reads
the data front to back; there is no seeking, no ``len`` and no indexing, because none of the
underlying formats (text logs, gzip streams, bags ordered by receive time) offer honest random
access. Each call of ``iter(source)`` starts a fresh pass from the beginning of the data.
"""

from __future__ import annotations

import os
import stat
from collections import Counter
from collections.abc import Generator, Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Annotated, Literal, Protocol, Self

import numpy as np
from pydantic import Field, model_validator

from lineslam.errors import SourceError
from lineslam.records import (
    FloatArray,
    LineObservations,
    PointObservations,
    Record,
    ScanRecord,
    TruthMap,
)
from lineslam.settings import Settings
from lineslam.sources.validate import validated

SourceKind = Literal["auto", "carmen", "rosbag", "mrclam", "victoria", "sim"]

#: Record types that count as one "scan" for ``SourceOptions.max_scans``: one exteroceptive
#: measurement instant, whether raw (a laser scan) or preprocessed (point or line observations).
EXTEROCEPTIVE = (ScanRecord, PointObservations, LineObservations)


class Source(Protocol):
    """What the pipeline reads from: named, optionally file-backed, time-ordered records.

    ``truth_map`` is the known map (simulator walls, MRCLAM landmark survey) or None.
    ``__exit__`` closes every file the source opened; leaving the ``with`` block early (e.g.
    after ``max_scans``) is fine.
    """

    name: str
    path: Path | None
    truth_map: TruthMap | None
    #: The source kind (a key of lineslam.sources.SOURCE_KINDS): which front end and which
    #: recommended defaults apply (lineslam.sources.recommended).
    kind: str

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...

    def __iter__(self) -> Iterator[Record]: ...


class OdometryNoise(Settings):
    """Noise added to each odometry increment (σ per increment; degrees for the angle)."""

    sigma_xy_m: Annotated[float, Field(ge=0.0)] = 0.02
    sigma_theta_deg: Annotated[float, Field(ge=0.0)] = 1.0
    seed: int = 0


class SourceOptions(Settings):
    """How to open and window a source. Every field has a default that works for the shared data.

    ``laser_frame`` None means "the frame_id in the scan headers". ``start``/``end`` are a window
    in data time (the records' stamps, seconds; for Victoria Park, pose ids); ``max_scans``
    stops after that many exteroceptive records (laser scans, or point-observation instants for
    MRCLAM and Victoria Park). ``max_valid_range_m`` lowers every scan's ``range_max`` (CARMEN
    FLASER logs have no range_max field; there the default threshold is 81.0 m, just below the
    81.83 / 81.91 m no-return codes of the SICK LMS).
    """

    kind: SourceKind = "auto"
    #: The data source (log, bag or folder) a run read; recorded in a run's config.yaml so that
    #: `lineslam run -c config.yaml` repeats the run. None: given on the command line, or the
    #: simulated world.
    path: str | None = None
    scan_topic: str = "/scan"
    odom_topic: str = "/odom"
    base_frame: str = "base_link"
    laser_frame: str | None = None
    truth_topic: str | None = None
    robot: Annotated[int, Field(ge=1, le=5)] = 1
    max_valid_range_m: Annotated[float, Field(gt=0.0)] | None = None
    start: float | None = None
    end: float | None = None
    max_scans: Annotated[int, Field(ge=1)] | None = None
    #: MRCLAM range noise (σ, m). Residuals of robots 1–3 against the Vicon truth have a
    #: standard deviation of 0.12–0.19 m.
    mrclam_range_sigma_m: Annotated[float, Field(gt=0.0)] = 0.15
    #: MRCLAM range noise growth (σ grows by this many m per m of range, on top of
    #: ``mrclam_range_sigma_m``): the residuals of all five robots of dataset 6 grow with the
    #: range (their 95% quantile is ≈ 1.96 × (0.02 + 0.045 r), see sources/recommended.py).
    mrclam_range_sigma_per_m: Annotated[float, Field(ge=0.0)] = 0.0
    #: MRCLAM bearing noise (σ, degrees, like every angle in the config). The residuals have a
    #: standard deviation of 0.7–1.1° (robust estimate 0.35–0.65°).
    mrclam_bearing_sigma_deg: Annotated[float, Field(gt=0.0)] = 1.0
    #: MRCLAM command latency (s): each odometry command (v, ω) acts this long after its
    #: stamp. The Vicon motion of all five robots of dataset 6 follows the commands by
    #: 0.20–0.25 s in ω (0.3–0.4 s in v): the RMS difference of the rates is smallest there.
    mrclam_command_delay_s: Annotated[float, Field(ge=0.0, le=2.0)] = 0.0
    #: MRCLAM turn calibration: the robot turns ``mrclam_turn_scale`` × the commanded ω plus
    #: ``mrclam_turn_bias_deg_s`` (°/s). Against Vicon all five robots of dataset 6 turn
    #: 3–9% less than commanded and drift by −0.04…−0.21 °/s (benchmarks/mrclam_odometry.py).
    mrclam_turn_scale: Annotated[float, Field(gt=0.5, lt=1.5)] = 1.0
    #: MRCLAM speed calibration: the robot moves ``mrclam_speed_scale`` × the commanded v
    #: (dataset 6: 0.91–0.95 of the commanded displacement over 2 s windows).
    mrclam_speed_scale: Annotated[float, Field(gt=0.5, lt=1.5)] = 1.0
    mrclam_turn_bias_deg_s: Annotated[float, Field(ge=-10.0, le=10.0)] = 0.0
    #: Victoria Park: scale of the σ of the odometry covariance the file gives (1 reads it as
    #: it is; the recommended profile sets its own value, see sources/recommended.py).
    victoria_odometry_sigma_scale: Annotated[float, Field(gt=0.0)] = 1.0
    #: Corrupt the odometry with this noise and keep the original as the reference (for
    #: corrected logs such as Freiburg 079, whose odometry fields are the corrected poses).
    add_odometry_noise: OdometryNoise | None = None
    #: Skip (and count) corrupt records in the middle of a log instead of stopping with an
    #: error. A record cut off at the very end of a log (the robot lost power) is always
    #: skipped with a warning.
    skip_bad_records: bool = False

    @model_validator(mode="after")
    def _window_is_ordered(self) -> SourceOptions:
        if self.start is not None and self.end is not None and self.end < self.start:
            raise ValueError(f"end ({self.end}) is before start ({self.start})")
        return self


def windowed(records: Iterable[Record], options: SourceOptions) -> Generator[Record, None, None]:
    """Apply the time window and ``max_scans`` to a time-ordered record stream.

    Stops reading as soon as a record passes ``end`` (the stream is time ordered, so nothing
    later can fall inside the window) or the ``max_scans``-th exteroceptive record is out, and
    then closes ``records`` if it is a generator.
    """
    start, end, limit = options.start, options.end, options.max_scans
    count = 0
    try:
        for record in records:
            if start is not None and record.stamp < start:
                continue
            if end is not None and record.stamp > end:
                return
            yield record
            if limit is not None and isinstance(record, EXTEROCEPTIVE):
                count += 1
                if count >= limit:
                    return
    finally:
        close = getattr(records, "close", None)
        if close is not None:
            close()  # stopping early closes the reader's files now, not at GC time


class FileSource:
    """Shared plumbing of the file-backed readers: the context manager and one pass at a time.

    Subclasses implement :meth:`_records`, a generator that opens its files inside ``with``
    blocks; closing the generator (``close()``, ``__exit__``, a new pass) therefore closes the
    files. The subclass guarantees time order; this class applies the options' window.
    """

    name: str
    path: Path | None
    truth_map: TruthMap | None
    kind: str = "file"  # each reader names its kind

    def __init__(self, path: Path, options: SourceOptions, *, name: str | None = None) -> None:
        self.path = Path(path)
        self.options = options
        self.name = name or self.path.name
        self.truth_map = None
        #: Values the validation changed (e.g. absurd ranges set to no return), by reason.
        self.sanitized: Counter[str] = Counter()
        self._pass: Generator[Record, None, None] | None = None

    def _records(self) -> Iterator[Record]:  # pragma: no cover - abstract
        raise NotImplementedError

    def __iter__(self) -> Iterator[Record]:
        self.close()
        self.sanitized = Counter()
        checked = validated(self._records(), self.name, self.sanitized)
        self._pass = windowed(checked, self.options)
        return self._pass

    def close(self) -> None:
        """Stop the current pass, if any, and close its files."""
        current, self._pass = self._pass, None
        if current is not None:
            current.close()  # runs the pass's ``with`` exits, closing its files

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


class SourceWrapper:
    """A source seen through a transformation of its records (a window, added noise).

    Subclasses implement ``__iter__`` over ``self.inner``; name, path, truth map and the
    context-manager behaviour are the inner source's.
    """

    def __init__(self, inner: Source) -> None:
        self.inner = inner
        self.name: str = inner.name
        self.path: Path | None = inner.path
        self.truth_map: TruthMap | None = inner.truth_map
        self.kind: str = inner.kind

    def __enter__(self) -> Self:
        self.inner.__enter__()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.inner.__exit__(exc_type, exc, tb)

    def __iter__(self) -> Iterator[Record]:
        return iter(self.inner)


def require_file(path: Path, what: str) -> None:
    """Fail early, with one line, when ``path`` is not a readable regular file.

    FIFOs, devices and sockets (or symlinks to them, e.g. /dev/zero) are refused before anything
    reads them: reading one would wait forever or never end.
    """
    try:
        mode = path.stat().st_mode
    except FileNotFoundError as err:
        raise SourceError(f"{path}: no such file ({what})") from err
    except OSError as err:
        raise SourceError(f"{path}: cannot read: {err.strerror or err} ({what})") from err
    if stat.S_ISDIR(mode):
        raise SourceError(f"{path}: is a folder, expected a file ({what})")
    if not stat.S_ISREG(mode):
        raise SourceError(
            f"{path}: is not a regular file (a FIFO, device or socket?); refusing to read it "
            f"({what})"
        )
    if not os.access(path, os.R_OK):
        raise SourceError(f"{path}: not readable (permission denied)")


def require_file_or_folder(path: Path, what: str) -> None:
    """Like :func:`require_file`, but a folder is accepted too (its files are checked by the
    reader that lists them)."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError as err:
        raise SourceError(f"{path}: no such file or folder ({what})") from err
    except OSError as err:
        raise SourceError(f"{path}: cannot read: {err.strerror or err} ({what})") from err
    if not stat.S_ISDIR(mode):
        require_file(path, what)


def parse_floats(tokens: list[str], where: str, what: str) -> FloatArray:
    """Convert whitespace-split fields to floats, naming the first bad field in the error."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError as err:
        bad = next((i for i, t in enumerate(tokens) if not _is_float(t)), 0)
        raise SourceError(
            f"{where}: {what} field {bad + 1} {tokens[bad][:20]!r} is not a number"
        ) from err


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


#: |value| of any number in a text table (TUM, relations, MRCLAM): beyond every real stamp
#: (Unix seconds), coordinate or id, far inside what sums of squares survive.
MAX_TABLE_VALUE = 1e12


def check_table_values(values: FloatArray, tokens: list[str], where: str, what: str) -> None:
    """Refuse NaN, ±inf and absurd magnitudes (±1e308) in a parsed table row, naming the field."""
    bad = ~np.isfinite(values) | (np.abs(values) > MAX_TABLE_VALUE)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SourceError(
            f"{where}: {what} field {i + 1} {tokens[i][:20]!r} is non-finite or beyond "
            f"±{MAX_TABLE_VALUE:g}"
        )
