"""The simulator as a lineslam source ("dataset 3"): seeded, deterministic, with ground truth."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np
from numpy.typing import NDArray

from lineslam.geometry import between, compose
from lineslam.records import FloatArray, OdometryRecord, Record, TruthMap, TruthRecord
from lineslam.sim.robot import (
    NoiseStreams,
    Route,
    Sensors,
    SimConfig,
    default_route,
    true_trajectory,
)
from lineslam.sim.world import World, default_world


class SimulatedSource:
    """Records of a simulated run along the default route in the default world.

    Per instant k = 0..n (k = 0 at the start pose) it yields, all stamped
    ``start_stamp + k·dt_s`` and in this order: ``TruthRecord``, ``OdometryRecord`` (noisy,
    starting exactly at the true start pose), ``ScanRecord`` (if ``config.scans``; beam labels
    are the hit wall indices) and ``LineObservations`` (if ``config.observations``; truth ids
    are wall indices, −1 for clutter) and ``PointObservations`` (if ``config.points``; ids are
    landmark indices). From instant ``vanish_step`` on, the walls and points listed in
    ``vanish_walls`` / ``vanish_points`` are gone (a changed world, for deletion). Every
    iteration re-seeds, so iterating twice gives identical records.
    """

    kind = "sim"

    name: str = "sim"
    path: Path | None = None

    def __init__(
        self,
        config: SimConfig | None = None,
        *,
        world: World | None = None,
        route: Route | None = None,
    ) -> None:
        self.config = config or SimConfig()
        self.world = world or default_world()
        self.route = route or default_route()
        self.truth_map: TruthMap | None = self.world.truth_map(points=self.config.points)
        self._trajectory = true_trajectory(self.config, self.route)
        self._trajectory.setflags(write=False)

    @property
    def trajectory(self) -> FloatArray:
        """The true poses (n + 1, 3) of the run, one per instant (read-only)."""
        return self._trajectory

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        return None

    def _present(self, k: int) -> tuple[NDArray[np.bool_] | None, NDArray[np.bool_] | None]:
        """Masks of the walls and points still there at instant k (None: all of them)."""
        cfg = self.config
        if k < cfg.vanish_step or not (cfg.vanish_walls or cfg.vanish_points):
            return None, None
        walls = np.ones(len(self.world), dtype=bool)
        walls[list(cfg.vanish_walls)] = False
        points = np.ones(self.world.points.shape[0], dtype=bool)
        points[list(cfg.vanish_points)] = False
        return walls, points

    def __iter__(self) -> Iterator[Record]:
        cfg = self.config
        sensors = Sensors(self.world, cfg, NoiseStreams.from_seed(cfg.seed))
        odometry = self._trajectory[0].copy()
        for k, pose in enumerate(self._trajectory):
            if k > 0:
                u_true = between(self._trajectory[k - 1], pose)
                odometry = compose(odometry, sensors.odometry_increment(u_true))
            stamp = cfg.start_stamp + k * cfg.dt_s
            truth = np.array(pose, dtype=float)
            walls, points = self._present(k)
            yield TruthRecord(stamp, truth)
            yield OdometryRecord(stamp, odometry.copy())
            if cfg.scans or cfg.observations:
                cast = sensors.cast(truth, walls)
                if cfg.scans:
                    yield sensors.scan(cast, stamp)
                if cfg.observations:
                    yield sensors.lines(truth, cast, stamp)
            if cfg.points:
                yield sensors.points(truth, stamp, walls, points)
