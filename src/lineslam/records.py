"""Typed, time-stamped records: what every source yields and what the front end produces.

Sources yield records in time order. Stamps are carried through exactly as the source gives them.
Poses are (x, y, θ) numpy arrays; lines are (ρ, φ) with ρ ≥ 0 and φ ∈ (−π, π].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lineslam.arrays import FloatArray, IntArray


def _zeros3() -> FloatArray:
    return np.zeros(3)


@dataclass(frozen=True, slots=True)
class OdometryRecord:
    """An absolute wheel-odometry pose of the robot base in the odometry frame."""

    stamp: float
    pose: FloatArray  # (3,)


@dataclass(frozen=True, slots=True)
class MotionRecord:
    """A relative motion of the robot base since the previous MotionRecord, in the base frame.

    For sources that give increments (velocity commands integrated, preprocessed logs).
    ``covariance`` is the 3×3 covariance of the increment when the source knows it.
    """

    stamp: float
    delta: FloatArray  # (3,)
    covariance: FloatArray | None = None  # (3, 3)


@dataclass(frozen=True, slots=True)
class ScanRecord:
    """A 2D laser scan with LaserScan semantics.

    Beam i has bearing ``angle_min + i * angle_increment`` in the laser frame. Invalid readings
    may be NaN, ±inf, ≤ range_min or ≥ range_max. ``laser_pose`` is the pose of the laser in the
    robot base frame. ``beam_labels`` (simulator only) holds the index of the true wall each beam
    hit, −1 for none.
    """

    stamp: float
    angle_min: float
    angle_increment: float
    ranges: FloatArray  # (n,)
    range_min: float
    range_max: float
    laser_pose: FloatArray = field(default_factory=_zeros3)
    beam_labels: IntArray | None = None

    @property
    def bearings(self) -> FloatArray:
        n = self.ranges.shape[0]
        return np.asarray(self.angle_min + self.angle_increment * np.arange(n), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class LineObservations:
    """Lines observed at one instant, in the robot base frame.

    ``endpoints[i]`` holds the two endpoints (x, y) of segment i in the base frame: the observed
    extent of the line. ``truth_ids[i]`` is the index of the true wall (simulator) or −1.
    """

    stamp: float
    lines: FloatArray  # (k, 2) ρ, φ
    covariances: FloatArray  # (k, 2, 2)
    endpoints: FloatArray  # (k, 2, 2)
    truth_ids: IntArray | None = None  # (k,)

    def __len__(self) -> int:
        return int(self.lines.shape[0])


@dataclass(frozen=True, slots=True)
class PointObservations:
    """Range-bearing measurements of point landmarks at one instant, in the robot base frame.

    ``ids[i]`` is the landmark's known identity (e.g. a barcode) or −1 when unknown.
    """

    stamp: float
    measurements: FloatArray  # (k, 2) range, bearing
    covariances: FloatArray  # (k, 2, 2)
    ids: IntArray | None = None  # (k,)

    def __len__(self) -> int:
        return int(self.measurements.shape[0])


@dataclass(frozen=True, slots=True)
class TruthRecord:
    """The true (or reference) pose of the robot base in the world frame."""

    stamp: float
    pose: FloatArray  # (3,)


Record = (
    OdometryRecord | MotionRecord | ScanRecord | LineObservations | PointObservations | TruthRecord
)


@dataclass(frozen=True, slots=True)
class TruthMap:
    """The known map of a source: true walls (as lines and segments) and/or point landmarks."""

    lines: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (n, 2) ρ, φ
    segments: FloatArray = field(default_factory=lambda: np.zeros((0, 2, 2)))  # (n, 2, 2)
    points: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (m, 2) x, y
    point_ids: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (m,)
