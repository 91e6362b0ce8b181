"""What the ROS 1 and ROS 2 simulator nodes share: the velocity to apply, the route follower.

No ROS here.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from lineslam.geometry import between
from lineslam.records import FloatArray
from lineslam.sim.robot import Route


class RouteFollower:
    """Pure pursuit along a closed route: steer toward the route point ``lookahead`` ahead.

    Why feedback and not the route's own (v, ω) schedule: a fixed-rate step straddling the
    joint of a straight and an arc applies the wrong curvature for part of the step, and that
    error accumulates lap after lap. Steering at the true pose keeps the robot on the route.
    """

    def __init__(self, route: Route, speed: float, lookahead: float = 0.6) -> None:
        self.route = route
        self.speed = speed
        self.lookahead = lookahead
        self.s = 0.0

    def command(self, pose: FloatArray) -> tuple[float, float]:
        """(v, ω) for the robot at true ``pose``."""
        ahead = self.s + np.linspace(0.0, 1.0, 41)
        points = self.route.poses_at(ahead)[:, :2]
        self.s = float(ahead[int(np.argmin(np.linalg.norm(points - pose[:2], axis=1)))])
        target = self.route.poses_at([self.s + self.lookahead])[0]
        local = between(pose, target)
        dist2 = float(local[0] ** 2 + local[1] ** 2)
        curvature = 2.0 * float(local[1]) / dist2 if dist2 > 1e-9 else 0.0
        return self.speed, self.speed * curvature


class VelocityCommand:
    """The velocity the simulator applies: the latest fresh /cmd_vel, else autodrive, else stop.

    A command older than ``timeout`` seconds no longer counts (a dead-man switch, like a real
    base). Thread-safe: commands arrive on the ROS callback thread, the simulator steps on its own.
    """

    def __init__(self, timeout: float, follower: RouteFollower | None) -> None:
        self.timeout = timeout
        self.follower = follower
        self._cmd = (0.0, 0.0)
        self._cmd_time = -np.inf
        self._lock = threading.Lock()

    def receive(self, v: float, omega: float) -> bool:
        """Take a (v, ω) command; False (and ignored) when either is not finite."""
        if not (np.isfinite(v) and np.isfinite(omega)):
            return False
        with self._lock:
            self._cmd = (v, omega)
            self._cmd_time = time.monotonic()
        return True

    def now(self, pose: FloatArray) -> tuple[float, float]:
        """(v, ω) to apply now to the robot at true ``pose``."""
        with self._lock:
            fresh = time.monotonic() - self._cmd_time <= self.timeout
            cmd = self._cmd
        if fresh:
            return cmd
        if self.follower is not None:
            return self.follower.command(pose)
        return (0.0, 0.0)
