"""UTIAS MRCLAM datasets (Leung, Barfoot & Liu, IJRR 2011): one robot's odometry, landmark
sightings and Vicon ground truth, from a ``MRCLAM_Dataset{k}`` folder.

Files (``#`` lines are comments): ``Robot{n}_Odometry.dat`` (``t v ω``, ≈67 Hz),
``Robot{n}_Measurement.dat`` (``t id range bearing``), ``Robot{n}_Groundtruth.dat`` (``t x y θ``,
optional), ``Landmark_Groundtruth.dat`` (``subject x y σx σy``), ``Barcodes.dat``
(``subject barcode``). Subjects 1–5 are the robots, 6–20 the landmarks.

Records, merged in time order (ties: motion, truth, observations):

- MotionRecord per odometry interval: the command (v, ω) of line i is held until line i+1 and
  integrated with the exact arc model; stamp = the interval's end. No covariance (the dataset
  gives none; the pipeline's motion model supplies it).
- PointObservations per distinct measurement time: (range, bearing) with ids = the landmark's
  subject number. The measurement files of the distribution hold *barcodes* in the id column
  (e.g. 90 = subject 15); ``measurement_ids="auto"`` detects that (the share of values that are
  known barcodes vs. subject numbers) and maps them through Barcodes.dat. Sightings of robots
  (subjects 1–5) are dropped by default, as are barcodes missing from Barcodes.dat (robot 1 of
  dataset 6 has one, barcode 43); ``skipped`` counts both. Covariance diag(σ_r², σ_b²) from
  ``options.mrclam_range_sigma_m`` (0.15 m) and ``mrclam_bearing_sigma_deg`` (1°), the scale of
  the residuals against the Vicon truth; ``mrclam_range_sigma_per_m`` > 0 makes σ_r grow with
  the range, σ_r = σ₀ + k·r (the residuals do: benchmarks/mrclam_calibration.py).
- ``mrclam_speed_scale``, ``mrclam_turn_scale`` / ``mrclam_turn_bias_deg_s``: the integrated
  speed is speed_scale · v and the turn rate turn_scale · ω + bias (the robots move and turn
  less than commanded, and drift; off by default).
- ``mrclam_command_delay_s`` stamps each motion that much later: the commands lead the Vicon
  motion by 0.20–0.25 s on all five robots of dataset 6 (off by default, see the option).
- TruthRecord per ground-truth line, at its own rate (robot 1 of dataset 6: 772 of 888 s).

``truth_map`` holds the surveyed landmarks (points, point_ids = subjects).
Each file must be in time order; a line going back in time is a SourceError.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from lineslam.errors import SourceError
from lineslam.records import (
    FloatArray,
    MotionRecord,
    PointObservations,
    Record,
    TruthMap,
    TruthRecord,
)
from lineslam.sources.base import (
    FileSource,
    SourceOptions,
    check_table_values,
    parse_floats,
    require_file,
)

ROBOT_SUBJECTS = frozenset(range(1, 6))

IdMode = Literal["auto", "barcode", "subject"]


def arc_increment(v: float, omega: float, dt: float) -> FloatArray:
    """The exact pose increment of constant (v, ω) over dt, in the start pose's frame.

    Uses sin θ/θ and (1 − cos θ)/θ, with their series near θ = 0 so straight motion is exact too.
    """
    theta = omega * dt
    dist = v * dt
    if abs(theta) < 1e-6:
        t2 = theta * theta
        a = 1.0 - t2 / 6.0
        b = theta / 2.0 - theta * t2 / 24.0
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta
    return np.array([dist * a, dist * b, theta])


def _table(path: Path, columns: int, what: str) -> Iterator[tuple[int, FloatArray]]:
    """(line number, values) of each data line of a whitespace table; errors name file:line."""
    name = path.name
    lineno = 0
    try:
        with open(path, "rb") as fh:
            for raw in fh:
                lineno += 1
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError as err:
                    raise SourceError(f"{name}:{lineno}: not text (invalid UTF-8)") from err
                tokens = line.split()
                if not tokens or tokens[0].startswith("#"):
                    continue
                if len(tokens) != columns:
                    raise SourceError(
                        f"{name}:{lineno}: {len(tokens)} fields, expected {columns} ({what})"
                    )
                values = parse_floats(tokens, f"{name}:{lineno}", what)
                check_table_values(values, tokens, f"{name}:{lineno}", what)
                yield lineno, values
    except OSError as err:
        raise SourceError(f"{name}:{lineno + 1}: cannot read: {err.strerror or err}") from err


def _timed(path: Path, columns: int, what: str) -> Iterator[tuple[int, FloatArray]]:
    """Like _table, and check that column 0 (time) never decreases."""
    last = -math.inf
    for lineno, values in _table(path, columns, what):
        if values[0] < last:
            raise SourceError(
                f"{path.name}:{lineno}: time {values[0]!r} is before the previous line's "
                f"{last!r} (file not in time order)"
            )
        last = float(values[0])
        yield lineno, values


class MrclamSource(FileSource):
    """One robot of an MRCLAM dataset folder; see the module docstring."""

    kind = "mrclam"

    def __init__(
        self,
        path: Path,
        options: SourceOptions | None = None,
        *,
        drop_robots: bool = True,
        measurement_ids: IdMode = "auto",
    ) -> None:
        path = Path(path)
        if not path.is_dir():
            raise SourceError(f"{path}: not a folder (an MRCLAM dataset is a folder)")
        super().__init__(path, options or SourceOptions(), name=path.name)
        n = self.options.robot
        self.robot = n
        self.odometry_file = path / f"Robot{n}_Odometry.dat"
        self.measurement_file = path / f"Robot{n}_Measurement.dat"
        self.groundtruth_file = path / f"Robot{n}_Groundtruth.dat"
        for file in (self.odometry_file, self.measurement_file):
            require_file(file, f"MRCLAM robot {n}")
        if self.groundtruth_file.exists() or self.groundtruth_file.is_symlink():
            # Optional, but if present it must be a regular file (a FIFO would block forever).
            require_file(self.groundtruth_file, f"MRCLAM robot {n} ground truth")
        self.drop_robots = drop_robots
        self.barcode_to_subject = self._barcodes(path / "Barcodes.dat")
        self.truth_map = self._landmarks(path / "Landmark_Groundtruth.dat")
        self.measurement_ids: IdMode = (
            self._detect_ids() if measurement_ids == "auto" else measurement_ids
        )
        sigma_r = self.options.mrclam_range_sigma_m
        sigma_b = math.radians(self.options.mrclam_bearing_sigma_deg)
        self.measurement_covariance = np.diag([sigma_r**2, sigma_b**2])
        self.skipped: Counter[str] = Counter()

    def covariances(self, ranges: FloatArray) -> FloatArray:
        """(k, 2, 2) noise of sightings at these ranges: σ_r = σ₀ + (σ per m) · range."""
        k = len(ranges)
        out = np.broadcast_to(self.measurement_covariance, (k, 2, 2)).copy()
        per_m = self.options.mrclam_range_sigma_per_m
        if per_m > 0.0:
            sigma_r = self.options.mrclam_range_sigma_m + per_m * np.asarray(ranges, dtype=float)
            out[:, 0, 0] = sigma_r**2
        return out

    # -- metadata -------------------------------------------------------------------------

    @staticmethod
    def _barcodes(file: Path) -> dict[int, int]:
        require_file(file, "MRCLAM barcodes")
        out: dict[int, int] = {}
        for lineno, (subject, barcode) in _table(file, 2, "subject barcode"):
            if barcode in out:
                raise SourceError(f"{file.name}:{lineno}: barcode {int(barcode)} listed twice")
            out[int(barcode)] = int(subject)
        if not out:
            raise SourceError(f"{file.name}: no barcodes")
        return out

    @staticmethod
    def _landmarks(file: Path) -> TruthMap:
        require_file(file, "MRCLAM landmark ground truth")
        rows = [values for _, values in _table(file, 5, "subject x y σx σy")]
        if not rows:
            raise SourceError(f"{file.name}: no landmarks")
        table = np.array(rows)
        return TruthMap(points=table[:, 1:3].copy(), point_ids=table[:, 0].astype(np.int64))

    def _detect_ids(self) -> IdMode:
        """Barcodes or subject numbers in the measurement id column, by which explains more."""
        ids = [int(v[1]) for _, v in _table(self.measurement_file, 4, "t id range bearing")]
        subjects = set(self.barcode_to_subject.values())
        as_barcode = sum(i in self.barcode_to_subject for i in ids)
        as_subject = sum(i in subjects for i in ids)
        return "barcode" if as_barcode >= as_subject else "subject"

    # -- records --------------------------------------------------------------------------

    def _motions(self) -> Iterator[tuple[float, int, Record]]:
        previous: FloatArray | None = None
        delay = self.options.mrclam_command_delay_s
        scale = self.options.mrclam_turn_scale
        speed = self.options.mrclam_speed_scale
        bias = math.radians(self.options.mrclam_turn_bias_deg_s)
        for _, values in _timed(self.odometry_file, 3, "t v ω"):
            if previous is not None:
                t0, v, omega = previous
                dt = float(values[0] - t0)
                delta = arc_increment(speed * float(v), scale * float(omega) + bias, dt)
                stamp = float(values[0]) + delay
                yield stamp, 0, MotionRecord(stamp, delta)
            previous = values

    def _truth(self) -> Iterator[tuple[float, int, Record]]:
        if not self.groundtruth_file.exists():
            return
        for _, values in _timed(self.groundtruth_file, 4, "t x y θ"):
            yield float(values[0]), 1, TruthRecord(float(values[0]), values[1:4].copy())

    def _subject(self, raw_id: int) -> int | None:
        if self.measurement_ids == "barcode":
            subject = self.barcode_to_subject.get(raw_id)
            if subject is None:
                self.skipped["unknown barcode"] += 1
                return None
        else:
            subject = raw_id
        if self.drop_robots and subject in ROBOT_SUBJECTS:
            self.skipped["robot sighting"] += 1
            return None
        return subject

    def _observations(self) -> Iterator[tuple[float, int, Record]]:
        stamp: float | None = None
        group: list[tuple[float, float, int]] = []

        def emit() -> tuple[float, int, Record] | None:
            if stamp is None or not group:
                return None
            z = np.array([(r, b) for r, b, _ in group], dtype=np.float64)
            record = PointObservations(
                stamp=stamp,
                measurements=z,
                covariances=self.covariances(z[:, 0]),
                ids=np.array([i for *_, i in group], dtype=np.int64),
            )
            return stamp, 2, record

        for _, (t, raw_id, rng, bearing) in _timed(self.measurement_file, 4, "t id range bearing"):
            if t != stamp:
                out = emit()
                if out is not None:
                    yield out
                stamp, group = float(t), []
            subject = self._subject(int(raw_id))
            if subject is not None:
                group.append((float(rng), float(bearing), subject))
        out = emit()
        if out is not None:
            yield out

    def _records(self) -> Iterator[Record]:
        self.skipped = Counter()
        merged = heapq.merge(
            self._motions(), self._truth(), self._observations(), key=lambda x: (x[0], x[1])
        )
        for _, _, record in merged:
            yield record
