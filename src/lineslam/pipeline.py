"""One filter run: records in, a Result out. No printing, no files (see output.py, cli.py).

``Slam`` is the step-wise engine that the CLI, the viewer and the ROS node share: feed it
records in time order with ``process``; each observation instant becomes one filter step:

    predict (odometry since the last step) → associate (χ² gate, NN or JCBB) → batched update
    → tentative features / augmentation → deletion of features that stopped being seen

``run(source, config)`` drives a whole source through it and returns a ``Result``.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from lineslam.association import (
    Association,
    Compatibility,
    associate,
    chi2_threshold,
    compatibility,
)
from lineslam.config import Config
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import (
    between,
    compose,
    compound,
    line_direction,
    transform_points,
    wrap_angle,
)
from lineslam.records import (
    LineObservations,
    MotionRecord,
    OdometryRecord,
    PointObservations,
    Record,
    ScanRecord,
    TruthMap,
    TruthRecord,
)
from lineslam.state import JointState

TIMING_KEYS = ("predict", "associate", "update", "augment", "step")


@dataclass(frozen=True)
class MapSnapshot:
    """The confirmed map at one instant (values and marginal covariances; not P)."""

    ids: np.ndarray  # (n,)
    kinds: np.ndarray  # (n,) FeatureKind values
    values: FloatArray  # (n, 2) lines (ρ, φ) or points (x, y), world frame
    covariances: FloatArray  # (n, 2, 2)
    extents: FloatArray  # (n, 2, 2) world endpoints of each line's observed part (NaN: none)
    observed: np.ndarray  # (n,) times observed
    truth_ids: np.ndarray  # (n,) true landmark each was created from (−1: unknown)
    tentative: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (t, 2) lines

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def lines(self) -> FloatArray:
        return self.values[self.kinds == FeatureKind.LINE]


@dataclass(frozen=True)
class StepOutput:
    """Everything about one filter step that a viewer, a recorder or a node needs."""

    index: int
    stamp: float
    pose: FloatArray
    pose_covariance: FloatArray
    odometry_pose: FloatArray  # dead reckoning in the map frame
    truth_pose: FloatArray | None
    map: MapSnapshot
    observations: LineObservations | None
    point_observations: PointObservations | None
    associations: np.ndarray  # (m, 2): observation index, feature id (lines then points)
    new_feature_ids: list[int]
    scan: ScanRecord | None
    nees: float
    nis: float
    nis_dof: int
    timings: dict[str, float]


@dataclass
class AssociationCounts:
    """Association quality, known only when the source labels observations with truth."""

    correct: int = 0
    wrong: int = 0
    missed: int = 0
    duplicates: int = 0


@dataclass
class Result:
    """A whole run."""

    config: Config
    source_name: str
    stamps: FloatArray
    poses: FloatArray
    covariances: FloatArray
    odometry_poses: FloatArray
    truth_stamps: FloatArray
    truth_poses: FloatArray
    step_truth: FloatArray  # (K, 3) truth at each step (NaN where unknown)
    map: MapSnapshot
    truth_map: TruthMap | None
    n_features: np.ndarray  # (K,) confirmed features after each step
    nees: FloatArray  # (K,) NaN where truth is unknown
    nis: FloatArray
    nis_dof: np.ndarray
    timings: dict[str, FloatArray]
    associations: AssociationCounts
    runtime_s: float
    observed_truth_ids: set[int]
    interrupted: bool = False

    @property
    def steps(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def data_duration_s(self) -> float:
        return float(self.stamps[-1] - self.stamps[0]) if self.steps > 1 else 0.0


@dataclass(eq=False)
class _Tentative:
    """A candidate line seen too few times to enter the state (kept outside x and P)."""

    value: FloatArray
    covariance: FloatArray
    count: int
    last_seen: int


@dataclass
class _Event:
    """An observation instant waiting for the odometry that brackets it."""

    stamp: float
    lines: LineObservations | None
    points: PointObservations | None
    scan: ScanRecord | None


class Slam:
    """The step-wise EKF-SLAM engine shared by the CLI, viewers and the ROS node."""

    def __init__(
        self,
        config: Config,
        truth_map: TruthMap | None = None,
        frontend: str = "lines",
        on_step: Callable[[StepOutput], None] | None = None,
    ) -> None:
        if frontend not in ("lines", "scan"):
            raise ValueError(f"frontend must be 'lines' or 'scan', got {frontend!r}")
        self.config = config
        self.truth_map = truth_map
        self.frontend = frontend
        self.on_step = on_step
        self.state: JointState | None = None
        self._gate = chi2_threshold(config.association.confidence, 2)
        self._odom: deque[OdometryRecord] = deque(maxlen=256)
        self._odom_at_last_step: FloatArray | None = None
        self._odom_origin: FloatArray | None = None
        self._dead_reckoning: FloatArray | None = None
        self._motion_delta = np.zeros(3)
        self._motion_cov = np.zeros((3, 3))
        self._motion_has_cov = False
        self._saw_motion = False
        self._pending: deque[_Event] = deque()
        self._scan_for_display: ScanRecord | None = None
        self._truth: list[tuple[float, FloatArray]] = []
        self._tentative: list[_Tentative] = []
        self._step = 0
        self._last_stamp = -np.inf
        self.counts = AssociationCounts()
        self._observed_truth: set[int] = set()
        self.latest: StepOutput | None = None
        # History for the Result.
        self._h_stamps: list[float] = []
        self._h_poses: list[FloatArray] = []
        self._h_cov: list[FloatArray] = []
        self._h_odom: list[FloatArray] = []
        self._h_truth: list[FloatArray] = []
        self._h_nfeat: list[int] = []
        self._h_nees: list[float] = []
        self._h_nis: list[float] = []
        self._h_nis_dof: list[int] = []
        self._h_timing: dict[str, list[float]] = {k: [] for k in TIMING_KEYS}
        self._started = time.perf_counter()

    # -- input ------------------------------------------------------------------------------

    def process(self, record: Record) -> StepOutput | None:
        """Feed one record; returns the newest StepOutput if this record completed a step."""
        before = self._step
        if isinstance(record, OdometryRecord):
            self._odom.append(record)
            self._drain(final=False)
        elif isinstance(record, MotionRecord):
            self._add_motion(record)
        elif isinstance(record, TruthRecord):
            self._truth.append((record.stamp, np.asarray(record.pose, dtype=float)))
        elif isinstance(record, ScanRecord):
            if self.frontend == "scan":
                self._queue(_Event(record.stamp, self._extract(record), None, record))
            else:
                self._scan_for_display = record
        elif isinstance(record, LineObservations):
            if self.frontend == "lines":
                scan = self._scan_for_display
                if scan is not None and scan.stamp != record.stamp:
                    scan = None
                self._queue(_Event(record.stamp, record, None, scan))
        elif isinstance(record, PointObservations):
            self._queue(_Event(record.stamp, None, record, None))
        return self.latest if self._step > before else None

    def flush(self) -> StepOutput | None:
        """Process observations still waiting for odometry (end of data)."""
        before = self._step
        self._drain(final=True)
        return self.latest if self._step > before else None

    def _extract(self, scan: ScanRecord) -> LineObservations:
        from lineslam.frontend.line_extraction import extract_lines

        return extract_lines(scan, self.config.extraction)

    def _add_motion(self, record: MotionRecord) -> None:
        self._saw_motion = True
        delta = np.asarray(record.delta, dtype=float)
        new, j1, j2 = compound(self._motion_delta, delta)
        q = record.covariance
        if q is not None:
            self._motion_has_cov = True
            self._motion_cov = j1 @ self._motion_cov @ j1.T + j2 @ np.asarray(q) @ j2.T
        else:
            self._motion_cov = j1 @ self._motion_cov @ j1.T
        self._motion_delta = new

    def _queue(self, event: _Event) -> None:
        self._pending.append(event)
        self._drain(final=False)

    def _drain(self, final: bool) -> None:
        while self._pending:
            event = self._pending[0]
            odom = self._odometry_at(event.stamp, final or len(self._pending) > 16)
            if odom is None and self._odom:
                return  # wait for odometry that brackets this instant
            self._pending.popleft()
            if event.stamp < self._last_stamp:
                continue  # out of order: a filter cannot go back in time
            self._filter_step(event, odom)

    def _odometry_at(self, stamp: float, force: bool) -> FloatArray | None:
        """Odometry pose at ``stamp``, interpolated between the records that bracket it."""
        if not self._odom:
            return None
        newest = self._odom[-1]
        if newest.stamp < stamp:
            return np.asarray(newest.pose, dtype=float) if force else None
        before = None
        for rec in reversed(self._odom):
            if rec.stamp <= stamp:
                before = rec
                break
        if before is None:
            return np.asarray(self._odom[0].pose, dtype=float)
        after = next(r for r in self._odom if r.stamp >= stamp)
        if after.stamp == before.stamp:
            return np.asarray(before.pose, dtype=float)
        a = (stamp - before.stamp) / (after.stamp - before.stamp)
        d = between(before.pose, after.pose)
        return compose(before.pose, np.array([a * d[0], a * d[1], a * d[2]]))

    def _truth_at(self, stamp: float) -> FloatArray | None:
        if not self._truth:
            return None
        t_last, p_last = self._truth[-1]
        if abs(t_last - stamp) < 1e-9:
            return p_last
        # Truth at its own rate: interpolate between the two records around the stamp.
        for k in range(len(self._truth) - 1, 0, -1):
            t0, p0 = self._truth[k - 1]
            t1, p1 = self._truth[k]
            if t0 <= stamp <= t1:
                a = (stamp - t0) / (t1 - t0) if t1 > t0 else 0.0
                d = p1 - p0
                d[2] = wrap_angle(d[2])
                out = p0 + a * d
                out[2] = wrap_angle(out[2])
                return out
            if t1 < stamp:
                break
        return None

    # -- the filter step ----------------------------------------------------------------------

    def _motion_since_last_step(self, odom: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        if odom is not None and self._odom_at_last_step is not None:
            u = between(self._odom_at_last_step, odom)
            return u, self.config.motion.covariance(u)
        u = self._motion_delta
        q = self._motion_cov if self._motion_has_cov else self.config.motion.covariance(u)
        self._motion_delta = np.zeros(3)
        self._motion_cov = np.zeros((3, 3))
        self._motion_has_cov = False
        return u, q

    def _initial_pose(self, stamp: float, odom: FloatArray | None) -> FloatArray:
        truth = self._truth_at(stamp)
        if truth is not None:
            return truth.copy()
        if odom is not None:
            return odom.copy()
        return np.zeros(3)

    def _filter_step(self, event: _Event, odom: FloatArray | None) -> None:
        t_start = time.perf_counter()
        timings = dict.fromkeys(TIMING_KEYS, 0.0)
        stage = self.config.stage
        if self.state is None:
            pose0 = self._initial_pose(event.stamp, odom)
            self.state = JointState(pose0)
            self._dead_reckoning = pose0.copy()
            self._motion_delta = np.zeros(3)
            self._motion_cov = np.zeros((3, 3))
        else:
            t0 = time.perf_counter()
            u, q = self._motion_since_last_step(odom)
            self.state.predict(u, q)
            assert self._dead_reckoning is not None
            self._dead_reckoning = compose(self._dead_reckoning, u)
            timings["predict"] = time.perf_counter() - t0
        if odom is not None:
            self._odom_at_last_step = odom
        state = self.state
        lines = event.lines
        points = event.points
        if lines is not None and lines.truth_ids is not None:
            self._observed_truth.update(int(t) for t in lines.truth_ids if t >= 0)
        pairs_out: list[tuple[int, int]] = []
        new_ids: list[int] = []
        nis, nis_dof = np.nan, 0
        if stage == "augment":
            t0 = time.perf_counter()
            if lines is not None and len(lines):
                new_ids += self._add_lines(lines, list(range(len(lines))))
            if points is not None and len(points):
                new_ids += state.augment(
                    points.measurements, points.covariances, FeatureKind.POINT, self._step
                )
            timings["augment"] = time.perf_counter() - t0
        elif stage == "slam":
            t0 = time.perf_counter()
            line_assoc = self._associate(FeatureKind.LINE, lines)
            point_assoc = self._associate(FeatureKind.POINT, points)
            timings["associate"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            nis, nis_dof, pairs_out = self._update([line_assoc, point_assoc], [lines, points])
            timings["update"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            if lines is not None and line_assoc is not None:
                self._score(lines, line_assoc)
                new_ids += self._new_lines(lines, line_assoc[0].new)
            if points is not None and point_assoc is not None and point_assoc[0].new:
                new = point_assoc[0].new
                new_ids += state.augment(
                    points.measurements[new], points.covariances[new], FeatureKind.POINT, self._step
                )
            timings["augment"] = time.perf_counter() - t0
        timings["step"] = time.perf_counter() - t_start
        self._record(event, timings, pairs_out, new_ids, nis, nis_dof)

    def _associate(
        self, kind: FeatureKind, obs: LineObservations | PointObservations | None
    ) -> tuple[Association, Compatibility] | None:
        if obs is None:
            return None
        assert self.state is not None
        z = obs.lines if isinstance(obs, LineObservations) else obs.measurements
        fej = self.config.ekf.jacobians == "fej"
        compat = compatibility(
            self.state, kind, z, obs.covariances, linearization="first" if fej else "current"
        )
        return associate(compat, self.state, self.config.association), compat

    def _update(
        self,
        assocs: list[tuple[Association, Compatibility] | None],
        observations: list[LineObservations | PointObservations | None],
    ) -> tuple[float, int, list[tuple[int, int]]]:
        assert self.state is not None
        state = self.state
        feat, v, h_r, h_f, r = [], [], [], [], []
        pairs_out: list[tuple[int, int]] = []
        line_pairs: list[tuple[int, int]] = []
        offset = 0
        for item, obs in zip(assocs, observations, strict=True):
            if item is None or obs is None:
                continue
            assoc, compat = item
            for i, col in assoc.pairs:
                j = int(compat.feature_indices[col])
                feat.append(j)
                v.append(compat.innovations[i, col])
                h_r.append(compat.h_r[col])
                h_f.append(compat.h_f[col])
                r.append(compat.observation_covariances[i, col])
                pairs_out.append((offset + i, state.features[j].id))
                if isinstance(obs, LineObservations):
                    line_pairs.append((i, j))
            offset += len(obs)
        if not feat:
            return np.nan, 0, pairs_out
        report = state.update(feat, np.array(v), np.array(h_r), np.array(h_f), np.array(r))
        for j in feat:
            info = state.features[j]
            info.observed += 1
            info.misses = 0
            info.last_seen_step = self._step
        lines = observations[0]
        if isinstance(lines, LineObservations):
            for i, j in line_pairs:
                self._grow_extent(j, self._world_endpoints(lines.endpoints[i]))
        return report.nis, report.dof, pairs_out

    def _score(
        self, lines: LineObservations, assoc_item: tuple[Association, Compatibility]
    ) -> None:
        """Association quality against the simulator's labels."""
        if lines.truth_ids is None:
            return
        assert self.state is not None
        assoc, compat = assoc_item
        mapped = {f.truth_id for f in self.state.features if f.truth_id >= 0}
        for i, col in assoc.pairs:
            j = int(compat.feature_indices[col])
            if self.state.features[j].truth_id == int(lines.truth_ids[i]):
                self.counts.correct += 1
            else:
                self.counts.wrong += 1
        for i in assoc.new + assoc.ambiguous:
            if int(lines.truth_ids[i]) in mapped:
                self.counts.missed += 1

    def _world_endpoints(self, endpoints: FloatArray) -> FloatArray:
        assert self.state is not None
        return transform_points(self.state.pose, endpoints)

    def _grow_extent(self, index: int, world_points: FloatArray) -> None:
        """Extend a line feature's observed extent by a newly observed segment (world frame)."""
        assert self.state is not None
        info = self.state.features[index]
        rho, phi = self.state.feature_values([index])[0]
        d = line_direction([rho, phi])
        n = np.array([np.cos(phi), np.sin(phi)])
        pts = world_points
        if info.extent is not None:
            pts = np.vstack([pts, info.extent])
        t = pts @ d
        info.extent = np.array([rho * n + t.min() * d, rho * n + t.max() * d])

    def _add_lines(self, lines: LineObservations, which: list[int]) -> list[int]:
        assert self.state is not None
        if not which:
            return []
        truth = None if lines.truth_ids is None else [int(lines.truth_ids[i]) for i in which]
        if truth is not None:
            mapped = {f.truth_id for f in self.state.features if f.truth_id >= 0}
            self.counts.duplicates += sum(1 for t in truth if t >= 0 and t in mapped)
        ids = self.state.augment(
            lines.lines[which], lines.covariances[which], FeatureKind.LINE, self._step, None, truth
        )
        for fid, i in zip(ids, which, strict=True):
            self._grow_extent(self.state.index_of(fid), self._world_endpoints(lines.endpoints[i]))
        return ids

    def _new_lines(self, lines: LineObservations, new: list[int]) -> list[int]:
        """Observations matched by no feature: augment now, or count them as tentative."""
        assert self.state is not None
        min_obs = self.config.map.min_observations
        if min_obs <= 1:
            return self._add_lines(lines, new)
        from lineslam.features.lines import LINE_MODEL

        promote: list[int] = []
        p_rr = self.state.pose_covariance
        pose = self.state.pose
        for i in new:
            value, g_r, g_z = LINE_MODEL.initialize(pose, lines.lines[i])
            cov = g_r @ p_rr @ g_r.T + g_z @ lines.covariances[i] @ g_z.T
            best, best_d2 = None, self._gate
            for cand in self._tentative:
                dv = value - cand.value
                dv[1] = wrap_angle(dv[1])
                s = cov + cand.covariance
                d2 = float(dv @ np.linalg.solve(s, dv))
                if d2 < best_d2:
                    best, best_d2 = cand, d2
            if best is None:
                self._tentative.append(_Tentative(value, cov, 1, self._step))
                continue
            best.count += 1
            best.value, best.covariance, best.last_seen = value, cov, self._step
            if best.count >= min_obs:
                self._tentative.remove(best)
                promote.append(i)
        self._tentative = [
            c
            for c in self._tentative
            if self._step - c.last_seen < self.config.map.tentative_timeout_steps
        ]
        return self._add_lines(lines, promote)

    # -- output -------------------------------------------------------------------------------

    def snapshot(self) -> MapSnapshot:
        """The confirmed map now."""
        assert self.state is not None
        state = self.state
        n = state.n_features
        extents = np.full((n, 2, 2), np.nan)
        for i, f in enumerate(state.features):
            if f.extent is not None:
                extents[i] = f.extent
        return MapSnapshot(
            ids=np.array([f.id for f in state.features], dtype=int),
            kinds=np.array([int(f.kind) for f in state.features], dtype=int),
            values=state.feature_values(),
            covariances=state.feature_covariances(),
            extents=extents,
            observed=np.array([f.observed for f in state.features], dtype=int),
            truth_ids=np.array([f.truth_id for f in state.features], dtype=int),
            tentative=np.array([c.value for c in self._tentative]).reshape(-1, 2),
        )

    def map_to_odom(self) -> FloatArray:
        """Pose of the odometry frame in the map frame: x̂ ⊕ ⊖odom (for a ROS map→odom tf)."""
        if self.state is None or self._odom_at_last_step is None:
            return np.zeros(3)
        return compose(self.state.pose, between(self._odom_at_last_step, np.zeros(3)))

    def _record(
        self,
        event: _Event,
        timings: dict[str, float],
        pairs: list[tuple[int, int]],
        new_ids: list[int],
        nis: float,
        nis_dof: int,
    ) -> None:
        assert self.state is not None and self._dead_reckoning is not None
        state = self.state
        truth = self._truth_at(event.stamp)
        pose, cov = state.pose, state.pose_covariance
        nees = np.nan
        if truth is not None and self._step > 0:
            e = pose - truth
            e[2] = wrap_angle(e[2])
            try:
                nees = float(e @ np.linalg.solve(cov, e))
            except np.linalg.LinAlgError:
                nees = np.nan
        self._last_stamp = event.stamp
        out = StepOutput(
            index=self._step,
            stamp=event.stamp,
            pose=pose,
            pose_covariance=cov,
            odometry_pose=self._dead_reckoning.copy(),
            truth_pose=None if truth is None else truth.copy(),
            map=self.snapshot(),
            observations=event.lines,
            point_observations=event.points,
            associations=np.array(pairs, dtype=int).reshape(-1, 2),
            new_feature_ids=new_ids,
            scan=event.scan,
            nees=nees,
            nis=nis,
            nis_dof=nis_dof,
            timings=timings,
        )
        self._h_stamps.append(event.stamp)
        self._h_poses.append(pose)
        self._h_cov.append(cov)
        self._h_odom.append(out.odometry_pose)
        self._h_truth.append(np.full(3, np.nan) if truth is None else truth.copy())
        self._h_nfeat.append(state.n_features)
        self._h_nees.append(nees)
        self._h_nis.append(nis)
        self._h_nis_dof.append(nis_dof)
        for k in TIMING_KEYS:
            self._h_timing[k].append(timings[k])
        self._step += 1
        self.latest = out
        if self.on_step is not None:
            self.on_step(out)

    def result(self, source_name: str = "") -> Result:
        """The run so far as a Result (callable at any time, e.g. after an interruption)."""
        k = len(self._h_stamps)
        truth = sorted(self._truth, key=lambda item: item[0])
        return Result(
            config=self.config,
            source_name=source_name,
            stamps=np.array(self._h_stamps, dtype=float),
            poses=np.array(self._h_poses).reshape(k, 3),
            covariances=np.array(self._h_cov).reshape(k, 3, 3),
            odometry_poses=np.array(self._h_odom).reshape(k, 3),
            truth_stamps=np.array([t for t, _ in truth], dtype=float),
            truth_poses=np.array([p for _, p in truth]).reshape(-1, 3),
            step_truth=np.array(self._h_truth).reshape(k, 3),
            map=self.snapshot() if self.state is not None else _empty_map(),
            truth_map=self.truth_map,
            n_features=np.array(self._h_nfeat, dtype=int),
            nees=np.array(self._h_nees, dtype=float),
            nis=np.array(self._h_nis, dtype=float),
            nis_dof=np.array(self._h_nis_dof, dtype=int),
            timings={key: np.array(v) for key, v in self._h_timing.items()},
            associations=self.counts,
            runtime_s=time.perf_counter() - self._started,
            observed_truth_ids=set(self._observed_truth),
        )


def _empty_map() -> MapSnapshot:
    return MapSnapshot(
        ids=np.zeros(0, dtype=int),
        kinds=np.zeros(0, dtype=int),
        values=np.zeros((0, 2)),
        covariances=np.zeros((0, 2, 2)),
        extents=np.zeros((0, 2, 2)),
        observed=np.zeros(0, dtype=int),
        truth_ids=np.zeros(0, dtype=int),
    )


def resolve_frontend(config: Config, source_kind: str) -> str:
    """'auto' means: the simulator's direct line observations, else lines extracted from scans."""
    if config.frontend != "auto":
        return config.frontend
    if source_kind == "sim" and config.sim.observations:
        return "lines"
    return "scan"


def run(
    source: Iterable[Record],
    config: Config,
    *,
    source_kind: str = "sim",
    truth_map: TruthMap | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
    source_name: str = "",
) -> Result:
    """Run the filter over every record of ``source`` and return the Result.

    ``on_step`` is called after every filter step (progress bars, viewers, recorders). If it
    raises KeyboardInterrupt the run stops and the Result of the steps so far is returned.
    """
    slam = Slam(
        config,
        truth_map=truth_map if truth_map is not None else getattr(source, "truth_map", None),
        frontend=resolve_frontend(config, source_kind),
        on_step=on_step,
    )
    interrupted = False
    try:
        for record in source:
            slam.process(record)
        slam.flush()
    except KeyboardInterrupt:
        interrupted = True
    result = slam.result(source_name or getattr(source, "name", ""))
    result.interrupted = interrupted
    return result
