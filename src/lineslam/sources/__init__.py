"""Data sources behind one Protocol: an explicit registry, a guess from the path, one opener.

>>> with open_source("intel-raw.clf", SourceOptions()) as source:   # doctest: +SKIP
...     for record in source:
...         ...

``SOURCE_KINDS`` maps each kind to its factory ``(path, options, sim_config) -> Source``; there
is no discovery magic, so adding a reader means adding one line here. :func:`guess_kind` looks
at the suffix, the folder contents, or the first data line. Every failure to open is a
:class:`~lineslam.errors.SourceError` with one line naming the file and the problem.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

from lineslam.errors import LineslamError, SourceError
from lineslam.records import Record
from lineslam.sources.base import (
    FileSource,
    Source,
    SourceOptions,
    SourceWrapper,
    require_file_or_folder,
    windowed,
)
from lineslam.sources.carmen import CarmenSource
from lineslam.sources.mrclam import MrclamSource
from lineslam.sources.rosbag import RosbagSource, write_bag
from lineslam.sources.tum import Relations, read_relations, read_tum, write_tum
from lineslam.sources.victoria import VictoriaSource

__all__ = [
    "SOURCE_KINDS",
    "CarmenSource",
    "FileSource",
    "MrclamSource",
    "Relations",
    "RosbagSource",
    "Source",
    "SourceFactory",
    "SourceOptions",
    "VictoriaSource",
    "count_scans",
    "guess_kind",
    "open_source",
    "read_relations",
    "read_tum",
    "write_bag",
    "write_tum",
]

SourceFactory = Callable[[Path | None, SourceOptions, object | None], Source]

CARMEN_SUFFIXES = frozenset({".clf", ".log", ".gz"})
ROSBAG_SUFFIXES = frozenset({".bag", ".db3", ".mcap"})
CARMEN_MESSAGES = frozenset(
    {"FLASER", "RLASER", "ROBOTLASER1", "RAWLASER1", "RAWLASER2", "ODOM", "PARAM", "SYNC"}
)
VICTORIA_MESSAGES = frozenset({"ODOMETRY", "LANDMARK"})


def _needs(path: Path | None, kind: str) -> Path:
    if path is None:
        raise SourceError(f"a {kind} source needs a path")
    return path


def _carmen(path: Path | None, options: SourceOptions, _sim: object | None) -> Source:
    return CarmenSource(_needs(path, "carmen"), options)


def _rosbag(path: Path | None, options: SourceOptions, _sim: object | None) -> Source:
    return RosbagSource(_needs(path, "rosbag"), options)


def _mrclam(path: Path | None, options: SourceOptions, _sim: object | None) -> Source:
    return MrclamSource(_needs(path, "mrclam"), options)


def _victoria(path: Path | None, options: SourceOptions, _sim: object | None) -> Source:
    return VictoriaSource(_needs(path, "victoria"), options)


def _sim(_path: Path | None, options: SourceOptions, sim_config: object | None) -> Source:
    """The simulator; imported lazily so the readers do not depend on lineslam.sim."""
    try:
        from lineslam.sim.source import SimulatedSource
    except ModuleNotFoundError as err:
        if err.name not in ("lineslam.sim", "lineslam.sim.source"):
            raise
        raise SourceError(f"the simulated source is not available ({err})") from err
    source: Source = SimulatedSource(sim_config)  # type: ignore[arg-type]
    if options.start is None and options.end is None and options.max_scans is None:
        return source
    return WindowedSource(source, options)


SOURCE_KINDS: dict[str, SourceFactory] = {
    "carmen": _carmen,
    "rosbag": _rosbag,
    "mrclam": _mrclam,
    "victoria": _victoria,
    "sim": _sim,
}


class WindowedSource(SourceWrapper):
    """A source seen through the options' time window and ``max_scans`` (used for the simulator;
    the file readers apply the window themselves). ``inner`` is the wrapped source."""

    def __init__(self, inner: Source, options: SourceOptions) -> None:
        super().__init__(inner)
        self.options = options

    def __iter__(self) -> Iterator[Record]:
        return windowed(iter(self.inner), self.options)


def _first_data_line(path: Path) -> str:
    """The first non-empty, non-comment line of a text file (within its first 64 KiB)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError as err:
        raise SourceError(f"{path}: cannot read: {err.strerror or err}") from err
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as err:
        if err.start < len(head) - 4:  # not just a multi-byte character cut at the 64 KiB edge
            raise SourceError(
                f"{path}: not a text file and not a known bag suffix (.bag, .db3, .mcap); "
                "cannot tell its kind"
            ) from err
        text = head[: err.start].decode("utf-8")
    for line in text.splitlines():
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            return stripped
    return ""


def guess_kind(path: str | Path | None) -> str:
    """The source kind of ``path``: from its suffix, the folder's contents or its first line.

    ``.clf``/``.log``/``.gz`` → carmen; ``.bag``/``.db3``/``.mcap`` or a folder with
    metadata.yaml → rosbag; a folder with ``Robot{n}_Odometry.dat`` → mrclam; a text file whose
    first data line starts with ODOMETRY/LANDMARK → victoria (with a CARMEN message → carmen);
    None → sim. Raises SourceError when the path is missing or the kind cannot be told.
    """
    if path is None:
        return "sim"
    p = Path(path)
    require_file_or_folder(p, "data source")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "rosbag"
        if any(p.glob("Robot*_Odometry.dat")):
            return "mrclam"
        raise SourceError(
            f"{p}: folder is neither a ROS 2 bag (no metadata.yaml) nor an MRCLAM dataset "
            "(no Robot1_Odometry.dat)"
        )
    suffix = p.suffix.lower()
    if suffix in CARMEN_SUFFIXES:
        return "carmen"
    if suffix in ROSBAG_SUFFIXES:
        return "rosbag"
    first = _first_data_line(p)
    token = first.split(maxsplit=1)[0] if first else ""
    if token in VICTORIA_MESSAGES:
        return "victoria"
    if token in CARMEN_MESSAGES:
        return "carmen"
    shown = f"first line {first[:40]!r}" if first else "no data lines"
    raise SourceError(f"{p}: cannot tell the kind of source ({shown}); set the source kind")


def open_source(
    path: str | Path | None,
    options: SourceOptions | None = None,
    sim_config: object | None = None,
) -> Source:
    """Open ``path`` with the reader of ``options.kind`` (guessed when "auto").

    ``sim_config`` is passed to the simulator when the kind is "sim" (``path`` None); the other
    readers ignore it. Raises SourceError for missing, unreadable or unrecognised sources.
    """
    options = options or SourceOptions()
    kind = guess_kind(path) if options.kind == "auto" else options.kind
    factory = SOURCE_KINDS.get(kind)
    if factory is None:  # pragma: no cover - SourceOptions.kind is a Literal of the keys
        raise SourceError(f"unknown source kind {kind!r}; known: {', '.join(SOURCE_KINDS)}")
    source = factory(None if path is None else Path(path), options, sim_config)
    if options.add_odometry_noise is not None:
        from lineslam.sources.noisy import NoisyOdometrySource

        return NoisyOdometrySource(source, options.add_odometry_noise)
    return source


def count_scans(path: str | Path | None, options: SourceOptions) -> int | None:
    """A quick count of the exteroceptive records a pass will yield (for a progress bar's total
    and ETA), or None when it cannot be told cheaply. Honours ``max_scans``; ignores the time
    window (a count is then an upper bound)."""
    if path is None:
        return options.max_scans
    try:
        count = _count(Path(path), options)
    except (OSError, ValueError, LineslamError, EOFError):
        count = None
    if options.max_scans is not None:
        return options.max_scans if count is None else min(count, options.max_scans)
    return count


def _count(path: Path, options: SourceOptions) -> int | None:
    kind = guess_kind(path) if options.kind == "auto" else options.kind
    if kind == "carmen":
        import gzip

        from lineslam.sources.carmen import LASER_MESSAGES

        prefixes = tuple(m.encode() + b" " for m in LASER_MESSAGES)
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "rb") as fh:
            return sum(1 for line in fh if line.startswith(prefixes))
    if kind == "rosbag":
        with RosbagSource(path, options) as source:
            return source.message_count(options.scan_topic)
    return None
