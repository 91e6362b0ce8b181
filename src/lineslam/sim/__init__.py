"""The built-in simulated world with ground truth: lineslam's default source ("dataset 3").

:mod:`~lineslam.sim.world` holds the walls and ray casting, :mod:`~lineslam.sim.robot` the
configuration, the true route, the sensor models and the driven robot, and
:mod:`~lineslam.sim.source` the seeded, deterministic :class:`SimulatedSource`.
"""

from lineslam.sim.robot import (
    NoiseStreams,
    Route,
    Sensors,
    SimConfig,
    SimulatedRobot,
    default_route,
    line_fit_covariance,
    true_trajectory,
)
from lineslam.sim.source import SimulatedSource
from lineslam.sim.world import Wall, World, default_world

__all__ = [
    "NoiseStreams",
    "Route",
    "Sensors",
    "SimConfig",
    "SimulatedRobot",
    "SimulatedSource",
    "Wall",
    "World",
    "default_route",
    "default_world",
    "line_fit_covariance",
    "true_trajectory",
]
