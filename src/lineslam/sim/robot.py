"""The simulated robot: its configuration, its true route, its sensors, and a driven mode.

Noise models are chosen so that the lineslam filter's own models are *exact* on this data:

* Odometry: per step the measured increment is u_meas = u_true + w, w ~ N(0, Q),
  Q = diag(σxy², σxy², σθ²) — the filter's default motion model — composed onto the previous
  odometry pose. The odometry pose starts at the true start pose.
* Lines: the true robot-frame line h(x, m) plus ε ~ N(0, R), R the covariance a total-least-
  squares fit of the wall's laser hits would report (:func:`line_fit_covariance`), then brought
  to ρ ≥ 0, φ ∈ (−π, π]. So ``line_residual(z, h)`` returns exactly ε.
* Ranges: the true range plus N(0, σr²) on every beam that hits a wall.
* Points (optional, ``points``): range and bearing of each point landmark in view plus
  ε ~ N(0, R), R = diag(σ_r², σ_b²) — the filter's point model; ids are the landmark indices.

Each noise source has its own generator (:class:`NoiseStreams`), so e.g. turning on clutter does
not change the odometry or the line noise of a run.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from lineslam.arrays import FloatArray, IntArray
from lineslam.geometry import (
    between,
    compose,
    inverse,
    line_from_points,
    normalize_line,
    observe_line,
    project_onto_line,
    transform_points,
    wrap_angle,
)
from lineslam.records import (
    LineObservations,
    OdometryRecord,
    PointObservations,
    Record,
    ScanRecord,
    TruthRecord,
)
from lineslam.settings import Settings
from lineslam.sim.world import World


class SimConfig(Settings):
    """Everything that defines a simulated run. Frozen and validated: no negative noise."""

    seed: int = Field(
        default=0, ge=0, description="seed of all noise (the true route never depends on it)"
    )
    laps: float = Field(default=3.0, gt=0.0, description="laps of the route to drive")
    max_steps: int | None = Field(
        default=None, ge=0, description="cap on the number of motion steps"
    )
    dt_s: float = Field(default=0.5, gt=0.0, description="time between instants")
    speed_mps: float = Field(default=0.3, gt=0.0, description="forward speed along the route")
    odom_sigma_xy_m: float = Field(
        default=0.025, ge=0.0, description="σ of x and y of each increment"
    )
    odom_sigma_theta_deg: float = Field(default=2.0, ge=0.0, description="σ of θ of each increment")
    beams: int = Field(default=360, ge=1)
    fov_deg: float = Field(default=360.0, gt=0.0, le=360.0)
    max_range_m: float = Field(default=8.0, gt=0.0)
    min_range_m: float = Field(default=0.05, ge=0.0)
    range_sigma_m: float = Field(
        default=0.01, ge=0.0, description="σ of a range, also of a hit's offset"
    )
    laser_pose: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="laser pose (x, y, θ) in the robot base frame"
    )
    min_points: int = Field(default=10, ge=2, description="hits a wall needs to be observed")
    min_length_m: float = Field(default=0.5, ge=0.0, description="visible length a wall needs")
    line_sigma_rho_m: float = Field(
        default=0.0, ge=0.0, description="extra ρ σ added to the fit's R"
    )
    line_sigma_phi_deg: float = Field(
        default=0.0, ge=0.0, description="extra φ σ added to the fit's R"
    )
    clutter_rate: float = Field(default=0.0, ge=0.0, description="mean spurious lines per instant")
    robot_radius_m: float = Field(default=0.2, ge=0.0, description="driven mode: closest approach")
    scans: bool = Field(default=False, description="also emit raw ScanRecords")
    observations: bool = Field(default=True, description="emit direct LineObservations")
    points: bool = Field(
        default=False, description="emit PointObservations of the world's point landmarks"
    )
    point_range_sigma_m: float = Field(default=0.05, ge=0.0, description="σ of a point's range")
    point_bearing_sigma_deg: float = Field(
        default=1.0, ge=0.0, description="σ of a point's bearing"
    )
    point_max_range_m: float | None = Field(
        default=None, gt=0.0, description="range of the point sensor (None: max_range_m)"
    )
    point_fov_deg: float = Field(
        default=360.0, gt=0.0, le=360.0, description="field of view of the point sensor"
    )
    point_occlusion: bool = Field(default=True, description="walls hide point landmarks")
    vanish_walls: tuple[int, ...] = Field(
        default=(), description="walls (indices) that are gone from instant vanish_step on"
    )
    vanish_points: tuple[int, ...] = Field(
        default=(), description="point landmarks that are gone from instant vanish_step on"
    )
    vanish_step: int = Field(default=0, ge=0, description="first instant without them")
    start_stamp: float = 1000.0

    @model_validator(mode="after")
    def _check_ranges(self) -> Self:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})"
            )
        return self

    @property
    def point_covariance(self) -> FloatArray:
        """R of one point observation (range, bearing in rad)."""
        return np.diag([self.point_range_sigma_m**2, np.deg2rad(self.point_bearing_sigma_deg) ** 2])

    @property
    def odometry_covariance(self) -> FloatArray:
        """Q, the covariance of one step's odometry increment error (x, y, θ in rad)."""
        sxy, sth = self.odom_sigma_xy_m, np.deg2rad(self.odom_sigma_theta_deg)
        return np.diag([sxy**2, sxy**2, sth**2])


# ---------------------------------------------------------------------------------------------
# The true route
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Route:
    """A closed, smooth path made of straights and circular arcs, parametrized by arc length.

    ``pieces`` are (length, curvature) pairs driven from ``start``; curvature 0 is a straight,
    κ > 0 turns left. The route is closed when the pieces bring the pose back to ``start``.
    """

    start: tuple[float, float, float]
    pieces: tuple[tuple[float, float], ...]

    @property
    def length(self) -> float:
        return float(sum(length for length, _ in self.pieces))

    def poses_at(self, s: ArrayLike) -> FloatArray:
        """Poses (k, 3) at arc lengths ``s`` (k,), taken modulo the route length (laps)."""
        dist = np.mod(np.asarray(s, dtype=float).reshape(-1), self.length)
        lengths = np.array([length for length, _ in self.pieces])
        kappas = np.array([kappa for _, kappa in self.pieces])
        offsets = np.concatenate([[0.0], np.cumsum(lengths)])
        starts = [np.asarray(self.start, dtype=float)]
        for length, kappa in self.pieces[:-1]:
            starts.append(compose(starts[-1], arc_increment(length, kappa)))
        start_poses = np.array(starts)
        piece = np.clip(np.searchsorted(offsets, dist, side="right") - 1, 0, len(self.pieces) - 1)
        u = dist - offsets[piece]
        p0 = start_poses[piece]
        out = np.empty((dist.shape[0], 3))
        for i in range(dist.shape[0]):
            out[i] = compose(p0[i], arc_increment(u[i], kappas[piece[i]]))
        return out


def arc_increment(length: float, curvature: float) -> FloatArray:
    """The base-frame increment of driving ``length`` along a circle of ``curvature`` (exact)."""
    angle = length * curvature
    if abs(angle) < 1e-9:
        return np.array([length, 0.5 * length * angle, angle])
    return np.array(
        [np.sin(angle) / curvature, (1.0 - np.cos(angle)) / curvature, float(wrap_angle(angle))]
    )


def unicycle_increment(v: float, omega: float, dt: float) -> FloatArray:
    """The exact base-frame increment of a unicycle driving (v, ω) for ``dt`` seconds."""
    if abs(omega * dt) < 1e-9:
        return np.array([v * dt, 0.5 * v * omega * dt * dt, omega * dt])
    return arc_increment(v * dt, omega / v) if v != 0.0 else np.array([0.0, 0.0, omega * dt])


def default_route() -> Route:
    """The default lap: a rounded rectangle around the partition's upper piece, 27.6 m.

    Starts at the world origin facing +x, drives east through the doorway (y = 0), north along
    x = 8, west through the passage above the partition (y = 5.5), south along x = −1 and back.
    Corner radius 0.8 m; at least 0.7 m from every wall of :func:`default_world`.
    """
    r = 0.8
    x_left, x_right, y_bottom, y_top = -1.0, 8.0, 0.0, 5.5
    kappa = 1.0 / r
    quarter = 0.5 * np.pi * r
    vertical = (y_top - y_bottom) - 2 * r
    return Route(
        start=(0.0, y_bottom, 0.0),
        pieces=(
            (x_right - r, 0.0),
            (quarter, kappa),
            (vertical, 0.0),
            (quarter, kappa),
            (x_right - x_left - 2 * r, 0.0),
            (quarter, kappa),
            (vertical, 0.0),
            (quarter, kappa),
            (-(x_left + r), 0.0),
        ),
    )


def step_count(config: SimConfig, route: Route) -> int:
    """Number of motion steps of a run: ``laps`` of the route at ``speed_mps``, capped."""
    n = max(1, round(config.laps * route.length / (config.speed_mps * config.dt_s)))
    return n if config.max_steps is None else min(n, config.max_steps)


def true_trajectory(config: SimConfig, route: Route | None = None) -> FloatArray:
    """The true poses (n + 1, 3) at instants k = 0..n; independent of the seed.

    The step length is ``laps·L / n`` with n whole, i.e. the speed is adjusted by less than half
    a step per run so that whole laps end exactly at the start pose.
    """
    route = route or default_route()
    total = max(1, round(config.laps * route.length / (config.speed_mps * config.dt_s)))
    ds = config.laps * route.length / total
    n = step_count(config, route)
    return route.poses_at(ds * np.arange(n + 1))


# ---------------------------------------------------------------------------------------------
# Sensors
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NoiseStreams:
    """One random generator per noise source, so that changing one leaves the others intact."""

    odometry: np.random.Generator
    lines: np.random.Generator
    ranges: np.random.Generator
    clutter: np.random.Generator
    points: np.random.Generator

    # Spawned children are numbered, so adding a fifth stream left the first four (and every
    # earlier run's noise) unchanged.
    @classmethod
    def from_seed(cls, seed: int) -> NoiseStreams:
        children = np.random.SeedSequence(seed).spawn(5)
        return cls(*(np.random.default_rng(child) for child in children))

    @classmethod
    def from_generator(cls, rng: np.random.Generator) -> NoiseStreams:
        return cls(*rng.spawn(5))


def line_fit_covariance(along: ArrayLike, sigma: float) -> FloatArray:
    """Covariance of (ρ, φ) fitted by total least squares to points on a line.

    ``along`` are the points' coordinates t_i along the line direction (−sin φ, cos φ), measured
    from the foot of the normal; each point is off the line by independent N(0, σ²). The fit
    line passes through the centroid with an offset error δd ~ N(0, σ²/n) and an angle error
    δφ ~ N(0, σ²/S), S = Σ(t_i − t̄)², uncorrelated. Since ρ = n(φ)·c, δρ = δd + t̄ δφ, so

        R = σ² [[1/n + t̄²/S, t̄/S],
                [t̄/S,        1/S ]].
    """
    t = np.asarray(along, dtype=float).reshape(-1)
    n = t.shape[0]
    t_mean = float(t.mean())
    spread = float(np.sum((t - t_mean) ** 2))
    if n < 2 or spread <= 0.0:
        raise ValueError("a line fit needs at least two distinct points")
    var = sigma * sigma
    return var * np.array(
        [[1.0 / n + t_mean**2 / spread, t_mean / spread], [t_mean / spread, 1.0 / spread]]
    )


def _sample_gaussian(rng: np.random.Generator, covariances: FloatArray) -> FloatArray:
    """One zero-mean sample per (k, d, d) covariance; exact for singular (PSD) ones too."""
    eigval, eigvec = np.linalg.eigh(covariances)
    standard = rng.standard_normal(covariances.shape[:2])
    scaled = np.sqrt(np.clip(eigval, 0.0, None)) * standard
    return np.asarray(np.einsum("kij,kj->ki", eigvec, scaled))


@dataclass(frozen=True, slots=True)
class Cast:
    """The noise-free laser return at one instant: per beam, range and wall index (or −1)."""

    ranges: FloatArray
    labels: IntArray
    origin: FloatArray  # laser position in the world
    angles: FloatArray  # world bearing of each beam


class Sensors:
    """The robot's odometry, laser and line observer, drawing from :class:`NoiseStreams`."""

    def __init__(self, world: World, config: SimConfig, streams: NoiseStreams) -> None:
        self.world = world
        self.config = config
        self.streams = streams
        fov = np.deg2rad(config.fov_deg)
        if config.fov_deg >= 360.0:
            self.angle_min, self.angle_increment = -np.pi, 2.0 * np.pi / config.beams
        else:
            self.angle_min = -0.5 * fov
            self.angle_increment = fov / (config.beams - 1) if config.beams > 1 else 0.0
        self.beam_angles = self.angle_min + self.angle_increment * np.arange(config.beams)
        self.laser_pose = np.asarray(config.laser_pose, dtype=float)
        self._odom_sigma = np.sqrt(np.diag(config.odometry_covariance))
        self._line_floor = np.diag(
            [config.line_sigma_rho_m**2, np.deg2rad(config.line_sigma_phi_deg) ** 2]
        )

    def odometry_increment(self, u_true: FloatArray, scale: float = 1.0) -> FloatArray:
        """u_true + w with w ~ N(0, scale·Q); θ wrapped."""
        w = np.sqrt(scale) * self._odom_sigma * self.streams.odometry.standard_normal(3)
        u = np.asarray(u_true, dtype=float) + w
        u[2] = float(wrap_angle(u[2]))
        return u

    def cast(self, pose: FloatArray, present: NDArray[np.bool_] | None = None) -> Cast:
        """Where each beam of the laser at robot ``pose`` hits, without noise (``present``
        masks walls that are gone)."""
        laser = compose(pose, self.laser_pose)
        angles = laser[2] + self.beam_angles
        ranges, labels = self.world.cast_rays(
            laser[:2], angles, self.config.max_range_m, present=present
        )
        return Cast(ranges, labels, laser[:2], angles)

    def points(
        self,
        pose: FloatArray,
        stamp: float,
        present_walls: NDArray[np.bool_] | None = None,
        present_points: NDArray[np.bool_] | None = None,
    ) -> PointObservations:
        """Range-bearing observations of the point landmarks in view, ids = landmark index.

        A landmark is in view when its range lies in [min_range_m, point range] and its bearing
        in the point sensor's field of view (centred on the heading), and, with
        ``point_occlusion``, no wall is closer along the line of sight. z = h(pose, p) + ε,
        ε ~ N(0, R), R = ``point_covariance`` — the filter's point model exactly.
        """
        cfg = self.config
        pts = self.world.points
        if present_points is not None:
            keep = np.flatnonzero(np.asarray(present_points, dtype=bool))
        else:
            keep = np.arange(pts.shape[0])
        delta = pts[keep] - pose[:2]
        rng = np.hypot(delta[:, 0], delta[:, 1])
        bearing = wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - pose[2])
        max_range = cfg.point_max_range_m or cfg.max_range_m
        ok = (rng >= max(cfg.min_range_m, 1e-6)) & (rng <= max_range)
        if cfg.point_fov_deg < 360.0:
            ok &= np.abs(bearing) <= 0.5 * np.deg2rad(cfg.point_fov_deg)
        if cfg.point_occlusion and ok.any():
            angles = np.arctan2(delta[ok, 1], delta[ok, 0])
            hit, _ = self.world.cast_rays(pose[:2], angles, max_range, present=present_walls)
            visible = np.ones(ok.shape, dtype=bool)
            visible[ok] = ~(hit < rng[ok] - 1e-9)
            ok &= visible
        k = int(ok.sum())
        r = cfg.point_covariance
        z = np.column_stack([rng[ok], bearing[ok]])
        if k:
            z = z + _sample_gaussian(self.streams.points, np.broadcast_to(r, (k, 2, 2)).copy())
            z[:, 1] = wrap_angle(z[:, 1])
        return PointObservations(
            stamp=stamp,
            measurements=z.reshape(k, 2),
            covariances=np.broadcast_to(r, (k, 2, 2)).copy(),
            ids=keep[ok].astype(np.int64),
        )

    def scan(self, cast: Cast, stamp: float) -> ScanRecord:
        """The raw scan: true ranges plus N(0, σr²) where a wall was hit, inf elsewhere."""
        noise = self.config.range_sigma_m * self.streams.ranges.standard_normal(cast.ranges.shape)
        hit = np.isfinite(cast.ranges)
        ranges = np.where(hit, np.maximum(np.where(hit, cast.ranges, 0.0) + noise, 0.0), np.inf)
        return ScanRecord(
            stamp=stamp,
            angle_min=self.angle_min,
            angle_increment=self.angle_increment,
            ranges=ranges,
            range_min=self.config.min_range_m,
            range_max=self.config.max_range_m,
            laser_pose=self.laser_pose.copy(),
            beam_labels=cast.labels.copy(),
        )

    def lines(self, pose: FloatArray, cast: Cast, stamp: float) -> LineObservations:
        """Direct line observations of the walls visible at ``pose``, plus clutter.

        A wall is visible when at least ``min_points`` beams hit it (beyond ``min_range_m``)
        and its hits span at least ``min_length_m`` along it; whether it is in front or behind
        does not matter. Its observation is h(pose, wall) + ε, ε ~ N(0, R), R from
        :func:`line_fit_covariance` over its hits plus the configured floor.
        """
        cfg = self.config
        valid = (cast.labels >= 0) & (cast.ranges > cfg.min_range_m)
        labels = cast.labels[valid]
        hits_world = cast.origin + cast.ranges[valid, None] * np.stack(
            [np.cos(cast.angles[valid]), np.sin(cast.angles[valid])], axis=1
        )
        hits = transform_points(inverse(pose)[0], hits_world)
        counts = np.bincount(labels, minlength=len(self.world))
        ids, truths, covs, extremes = [], [], [], []
        for wall in np.flatnonzero(counts >= cfg.min_points):
            points = hits[labels == wall]
            h, _, _ = observe_line(pose, self.world.lines[wall])
            t = points @ np.array([-np.sin(h[1]), np.cos(h[1])])
            if float(t.max() - t.min()) < cfg.min_length_m:
                continue
            ids.append(int(wall))
            truths.append(h)
            covs.append(line_fit_covariance(t, cfg.range_sigma_m) + self._line_floor)
            extremes.append(points[[int(np.argmin(t)), int(np.argmax(t))]])
        k = len(ids)
        lines = np.zeros((k, 2))
        endpoints = np.zeros((k, 2, 2))
        covariances = np.array(covs) if k else np.zeros((0, 2, 2))
        if k:
            noise = _sample_gaussian(self.streams.lines, covariances)
            for i in range(k):
                lines[i] = normalize_line(truths[i] + noise[i])
                endpoints[i] = project_onto_line(extremes[i], lines[i])
        c_lines, c_covs, c_ends = self._clutter()
        return LineObservations(
            stamp=stamp,
            lines=np.concatenate([lines, c_lines]),
            covariances=np.concatenate([covariances, c_covs]),
            endpoints=np.concatenate([endpoints, c_ends]),
            truth_ids=np.array(ids + [-1] * c_lines.shape[0], dtype=np.int64),
        )

    def _clutter(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Poisson(clutter_rate) spurious short segments in the laser's field of view.

        Each looks like a real detection: at least ``min_length_m`` long, with the covariance a
        fit of its would-be hits (one per beam it spans, at least ``min_points``) would report.
        """
        cfg = self.config
        rng = self.streams.clutter
        count = int(rng.poisson(cfg.clutter_rate)) if cfg.clutter_rate > 0.0 else 0
        lines, covs, ends = np.zeros((count, 2)), np.zeros((count, 2, 2)), np.zeros((count, 2, 2))
        short = max(cfg.min_length_m, 0.3)
        fov = np.deg2rad(cfg.fov_deg)
        for i in range(count):
            distance = rng.uniform(max(0.5, cfg.min_range_m), max(1.0, 0.6 * cfg.max_range_m))
            bearing = rng.uniform(-0.5 * fov, 0.5 * fov)
            direction = rng.uniform(0.0, np.pi)
            length = rng.uniform(short, 2.0 * short)
            center = distance * np.array([np.cos(bearing), np.sin(bearing)])
            half = 0.5 * length * np.array([np.cos(direction), np.sin(direction)])
            segment = transform_points(self.laser_pose, np.array([center - half, center + half]))
            line = line_from_points(segment[0], segment[1])
            span = abs(2.0 * np.arctan2(0.5 * length, distance))
            beams = max(cfg.min_points, round(span / max(self.angle_increment, 1e-9)))
            points = segment[0] + np.linspace(0.0, 1.0, beams)[:, None] * (segment[1] - segment[0])
            t = points @ np.array([-np.sin(line[1]), np.cos(line[1])])
            lines[i] = line
            covs[i] = line_fit_covariance(t, cfg.range_sigma_m) + self._line_floor
            ends[i] = segment
        return lines, covs, ends


# ---------------------------------------------------------------------------------------------
# Driven mode
# ---------------------------------------------------------------------------------------------


class SimulatedRobot:
    """A robot driven by velocity commands (e.g. a ROS node on /cmd_vel), with ground truth.

    ``step(v, ω, dt)`` moves the true pose along the exact unicycle arc, unless that would take
    the robot closer than ``robot_radius_m`` to a wall or through one: then only the rotation is
    applied (a round robot can always turn in place). Odometry gets N(0, (dt/dt_s)·Q) per step
    while commanded to move — exactly the filter's per-step model at dt = dt_s, the same drift
    per second at other rates — and no noise while the command is zero (encoders read zero).
    """

    def __init__(
        self,
        world: World,
        config: SimConfig | None = None,
        rng: np.random.Generator | None = None,
        *,
        start_pose: Sequence[float] | None = None,
    ) -> None:
        self._world = world
        self._config = config or SimConfig()
        streams = (
            NoiseStreams.from_generator(rng)
            if rng is not None
            else NoiseStreams.from_seed(self._config.seed)
        )
        self._sensors = Sensors(world, self._config, streams)
        start = default_route().start if start_pose is None else start_pose
        self._pose = np.array(start, dtype=float).reshape(3)
        self._pose[2] = float(wrap_angle(self._pose[2]))
        self._odometry = self._pose.copy()
        self._stamp = float(self._config.start_stamp)

    @property
    def pose(self) -> FloatArray:
        """The true pose (x, y, θ) in the world frame (a copy)."""
        return self._pose.copy()

    @property
    def odometry_pose(self) -> FloatArray:
        """The noisy odometry pose (a copy); starts at the true start pose."""
        return self._odometry.copy()

    @property
    def stamp(self) -> float:
        return self._stamp

    def observe(self) -> list[Record]:
        """Truth, odometry, scan and line observations at the current instant, in that order."""
        cast = self._sensors.cast(self._pose)
        return [
            TruthRecord(self._stamp, self._pose.copy()),
            OdometryRecord(self._stamp, self._odometry.copy()),
            self._sensors.scan(cast, self._stamp),
            self._sensors.lines(self._pose, cast, self._stamp),
        ]

    def step(self, v: float, omega: float, dt: float) -> list[Record]:
        """Drive (v, ω) for ``dt`` seconds, then return the records of the new instant."""
        if not (np.isfinite(v) and np.isfinite(omega) and np.isfinite(dt)) or dt <= 0.0:
            raise ValueError(f"need finite v, omega and dt > 0, got {v}, {omega}, {dt}")
        target = compose(self._pose, unicycle_increment(v, omega, dt))
        if self._blocked(v, omega, dt):
            target = self._pose.copy()
            target[2] = float(wrap_angle(self._pose[2] + omega * dt))
        u_true = between(self._pose, target)
        if v != 0.0 or omega != 0.0:
            u_meas = self._sensors.odometry_increment(u_true, scale=dt / self._config.dt_s)
            self._odometry = compose(self._odometry, u_meas)
        self._pose = target
        self._stamp += dt
        return self.observe()

    def _blocked(self, v: float, omega: float, dt: float) -> bool:
        """Whether the swept arc crosses a wall or comes too close to one (and closer than now)."""
        distance = abs(v) * dt
        if distance == 0.0:
            return False
        samples = max(2, int(np.ceil(distance / 0.02)) + 1)
        fractions = np.linspace(0.0, 1.0, samples)
        path = np.array(
            [compose(self._pose, unicycle_increment(v, omega, f * dt))[:2] for f in fractions]
        )
        if any(self._world.crosses(a, b) for a, b in itertools.pairwise(path)):
            return True
        clearance = self._world.distances(path).min(axis=1)
        return bool(np.any(clearance[1:] < min(self._config.robot_radius_m, clearance[0])))
