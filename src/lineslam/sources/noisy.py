"""Corrupt a source's odometry with known noise, keeping the original poses as the reference.

For corrected logs (Freiburg 079: its odometry fields hold the corrected poses) the poses are
the best reference there is: each OdometryRecord is re-emitted as a TruthRecord, and the
odometry the filter sees is rebuilt from the original increments with Gaussian noise added
per increment, u' = u + w, w ~ N(0, diag(σxy², σxy², σθ²)) — the filter's own motion model.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from lineslam.geometry import between, compose
from lineslam.records import OdometryRecord, Record, TruthRecord
from lineslam.sources.base import OdometryNoise, Source, SourceWrapper


class NoisyOdometrySource(SourceWrapper):
    """``inner`` with its odometry corrupted and its original odometry as truth."""

    def __init__(self, inner: Source, noise: OdometryNoise) -> None:
        super().__init__(inner)
        self.noise = noise

    def __iter__(self) -> Iterator[Record]:
        rng = np.random.default_rng(self.noise.seed)  # the same noise on every pass
        sigma = np.array(
            [self.noise.sigma_xy_m, self.noise.sigma_xy_m, np.deg2rad(self.noise.sigma_theta_deg)]
        )
        previous: np.ndarray | None = None
        noisy: np.ndarray | None = None
        for record in self.inner:
            if not isinstance(record, OdometryRecord):
                if not isinstance(record, TruthRecord):  # the odometry is the truth now
                    yield record
                continue
            pose = np.asarray(record.pose, dtype=float)
            if previous is None or noisy is None:
                noisy = pose.copy()
            else:
                noisy = compose(noisy, between(previous, pose) + rng.normal(size=3) * sigma)
            previous = pose
            yield TruthRecord(record.stamp, pose)
            yield OdometryRecord(record.stamp, noisy)
