"""One filter run: records in, a Result out. No printing, no files (see output.py, cli.py).

``Slam`` is the step-wise engine that the CLI, the viewer and the ROS node share: feed it
records in time order with ``process``; each observation instant becomes one filter step:

    predict (odometry since the last step, or the ICP increment between the last two scans)
    → associate (χ² gate, NN or JCBB; known ids) → batched update → tentative features /
    augmentation → deletion of features predicted in view but not seen ``map.max_misses`` times

Several observation records at one instant (e.g. lines and points of the same simulated
instant) become consecutive steps; the later ones skip the prediction (no time has passed).

``run(source, config)`` drives a whole source through it and returns a ``Result``.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from lineslam.association import (
    Association,
    Compatibility,
    associate,
    chi2_threshold,
    compatibility,
    gate_by_extent,
    nearest_neighbour,
)
from lineslam.config import Config
from lineslam.point_association import PointGates, SightingWindow, associate_points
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
from lineslam.visibility import lines_in_view, points_in_view

if TYPE_CHECKING:
    from lineslam.frontend.icp import ReferenceScan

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
    deleted_feature_ids: list[int] = field(default_factory=list)
    motion_source: str = "odometry"  # "icp" when the step's motion came from scan matching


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
        self._point_gates = PointGates.from_config(config)
        self._point_window = SightingWindow(
            config.points.window_scans, config.points.window_min_sightings
        )
        self._odom: deque[OdometryRecord] = deque(maxlen=256)
        self._odom_at_last_step: FloatArray | None = None
        self._odom_origin: FloatArray | None = None
        self._dead_reckoning: FloatArray | None = None
        self._motion_delta = np.zeros(3)
        self._motion_cov = np.zeros((3, 3))
        self._motion_has_cov = False
        # Path length and total |rotation| of the increments accumulated since the last step:
        # the noise of an accumulated motion grows with what was travelled, not with the net
        # increment (a robot that turned 190° back and forth has a small net rotation).
        self._motion_travel = np.zeros(2)
        self._saw_motion = False
        self._pending: deque[_Event] = deque()
        self._scan_for_display: ScanRecord | None = None
        self._truth: list[tuple[float, FloatArray]] = []
        self._step = 0
        self._last_stamp = -np.inf
        self.counts = AssociationCounts()
        self._observed_truth: set[int] = set()
        self._icp_reference: ReferenceScan | None = None
        self._last_scan: ScanRecord | None = None
        #: ICP outcomes: "icp" for used matches, else the reason of the fallback.
        self.icp_counts: Counter[str] = Counter()
        self._landmark_feature: dict[int, int] = {}  # known association: landmark id → feature id
        self.deleted: list[int] = []  # ids of the features deleted so far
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
            self._last_scan = record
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
            # A scan of the same instant lets deletion check the points for occlusion.
            scan = self._last_scan
            if scan is not None and scan.stamp != record.stamp:
                scan = None
            self._queue(_Event(record.stamp, None, record, scan))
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
        self._motion_travel += (float(np.hypot(delta[0], delta[1])), abs(float(delta[2])))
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
        if self._motion_has_cov:
            q = self._motion_cov
        else:
            travel = np.array([self._motion_travel[0], 0.0, self._motion_travel[1]])
            q = self.config.motion.covariance(travel)
        self._motion_travel = np.zeros(2)
        self._motion_delta = np.zeros(3)
        self._motion_cov = np.zeros((3, 3))
        self._motion_has_cov = False
        return u, q

    def _initial_pose(self, stamp: float, odom: FloatArray | None) -> FloatArray:
        truth = self._truth_at(stamp)
        if truth is None and self._truth and 0.0 <= stamp - self._truth[-1][0] <= 0.1:
            # Truth at its own rate (MRCLAM's Vicon, 100 Hz) has not yet passed this instant:
            # start at its latest pose rather than in another frame than the truth map.
            truth = self._truth[-1][1]
        if truth is not None:
            return truth.copy()
        if odom is not None:
            return odom.copy()
        return np.zeros(3)

    def _filter_step(self, event: _Event, odom: FloatArray | None) -> None:
        t_start = time.perf_counter()
        timings = dict.fromkeys(TIMING_KEYS, 0.0)
        stage = self.config.stage
        motion_source = "odometry"
        if self.state is None:
            pose0 = self._initial_pose(event.stamp, odom)
            self.state = JointState(pose0)
            self._dead_reckoning = pose0.copy()
            self._motion_delta = np.zeros(3)
            self._motion_cov = np.zeros((3, 3))
            self._motion_travel = np.zeros(2)
            self._keep_icp_reference(event.scan)
        elif event.stamp > self._last_stamp:
            t0 = time.perf_counter()
            u, q = self._motion_since_last_step(odom)
            if self.config.motion.model == "icp":
                u, q, motion_source = self._icp_motion(event.scan, u, q)
            self.state.predict(u, q)
            self._point_window.move(u, q)
            assert self._dead_reckoning is not None
            self._dead_reckoning = compose(self._dead_reckoning, u)
            timings["predict"] = time.perf_counter() - t0
        # else: another record of the same instant — no time passed, nothing to predict.
        if odom is not None:
            self._odom_at_last_step = odom
        lines = event.lines
        points, point_groups = self._points_to_decide(event.points)
        if lines is not None and lines.truth_ids is not None:
            self._observed_truth.update(int(t) for t in lines.truth_ids if t >= 0)
        pairs_out: list[tuple[int, int]] = []
        new_ids: list[int] = []
        deleted: list[int] = []
        nis, nis_dof = np.nan, 0
        if stage == "augment":
            t0 = time.perf_counter()
            if lines is not None and len(lines):
                new_ids += self._add_lines(lines, list(range(len(lines))))
            if points is not None and len(points):
                new_ids += self._add_points(points, list(range(len(points))))
            timings["augment"] = time.perf_counter() - t0
        elif stage == "slam":
            t0 = time.perf_counter()
            line_assoc = self._associate(FeatureKind.LINE, lines)
            point_assoc = self._associate(FeatureKind.POINT, points, point_groups)
            timings["associate"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            nis, nis_dof, pairs_out = self._update([line_assoc, point_assoc], [lines, points])
            timings["update"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            if lines is not None and line_assoc is not None:
                self._score(lines, line_assoc)
                new_ids += self._new_lines(lines, line_assoc[0].new)
            if points is not None and point_assoc is not None:
                self._score_points(points, point_assoc)
                if point_assoc[0].new:
                    new_ids += self._new_points(points, point_assoc[0].new, point_groups)
            timings["augment"] = time.perf_counter() - t0
            if self.config.map.max_misses is not None:
                deleted = self._delete_unseen(event, line_assoc, point_assoc)
            self._drop_stale_tentatives()
        timings["step"] = time.perf_counter() - t_start
        self._record(event, timings, pairs_out, new_ids, nis, nis_dof, deleted, motion_source)

    def _associate(
        self,
        kind: FeatureKind,
        obs: LineObservations | PointObservations | None,
        groups: np.ndarray | None = None,
    ) -> tuple[Association, Compatibility] | None:
        if obs is None:
            return None
        assert self.state is not None
        z = obs.lines if isinstance(obs, LineObservations) else obs.measurements
        fej = self.config.ekf.jacobians == "fej"
        compat = compatibility(
            self.state,
            kind,
            z,
            obs.covariances,
            feature_indices=self.state.indices_of_kind(kind, confirmed=True),
            linearization="first" if fej else "current",
        )
        max_gap = self.config.association.max_segment_gap_m
        if isinstance(obs, LineObservations) and max_gap is not None:
            compat = gate_by_extent(compat, self.state, obs.endpoints, max_gap)
        if (
            isinstance(obs, PointObservations)
            and self.config.association.known
            and obs.ids is not None
        ):
            return self._known_association(compat, obs.ids), compat
        if isinstance(obs, PointObservations):
            return associate_points(compat, self.state, self._point_gates, groups), compat
        return associate(compat, self.state, self.config.association), compat

    def _known_association(self, compat: Compatibility, ids: np.ndarray) -> Association:
        """Pair observations with id ≥ 0 with the feature made from that id; new ids are new.

        Observations with id −1 are associated by the configured method among the features
        no known id claimed. ``known_outlier_confidence`` optionally rejects known pairings
        with an implausible D² (they are reported ambiguous: neither updated nor augmented).
        """
        assert self.state is not None
        cfg = self.config.association
        column = {int(j): c for c, j in enumerate(compat.feature_indices)}
        outlier = (
            None
            if cfg.known_outlier_confidence is None
            else chi2_threshold(cfg.known_outlier_confidence, 2)
        )
        result = Association()
        claimed: set[int] = set()
        seen_new: set[int] = set()
        unknown: list[int] = []
        for i, lid in enumerate(int(v) for v in ids):
            if lid < 0:
                unknown.append(i)
                continue
            fid = self._landmark_feature.get(lid)
            if fid is None:
                # New landmark; a second sighting of it in the same instant waits a step.
                (result.ambiguous if lid in seen_new else result.new).append(i)
                seen_new.add(lid)
                continue
            col = column[self.state.index_of(fid)]
            if col in claimed or (outlier is not None and compat.d2[i, col] >= outlier):
                result.ambiguous.append(i)
                continue
            claimed.add(col)
            result.pairs.append((i, col))
        if unknown:
            cols = np.array([c for c in range(compat.shape[1]) if c not in claimed], dtype=int)
            sub = _sub_compatibility(compat, np.array(unknown, dtype=int), cols)
            inner = associate(sub, self.state, cfg)
            result.pairs += [(unknown[i], int(cols[c])) for i, c in inner.pairs]
            result.new += [unknown[i] for i in inner.new]
            result.ambiguous += [unknown[i] for i in inner.ambiguous]
        result.pairs.sort()
        result.new.sort()
        result.ambiguous.sort()
        return result

    def _add_points(self, points: PointObservations, which: list[int]) -> list[int]:
        """Augment point features; their truth id is the observation's id (when it has one)."""
        assert self.state is not None
        if not which:
            return []
        ids = None if points.ids is None else [int(points.ids[i]) for i in which]
        if ids is not None:
            mapped = {
                f.truth_id
                for f in self.state.features
                if f.kind == FeatureKind.POINT and f.truth_id >= 0
            }
            self.counts.duplicates += sum(1 for t in ids if t >= 0 and t in mapped)
        new = self.state.augment(
            points.measurements[which],
            points.covariances[which],
            FeatureKind.POINT,
            self._step,
            None,
            ids,
        )
        if ids is not None:
            for fid, lid in zip(new, ids, strict=True):
                if lid >= 0 and lid not in self._landmark_feature:
                    self._landmark_feature[lid] = fid
        return new

    def _score_points(
        self, points: PointObservations, assoc_item: tuple[Association, Compatibility]
    ) -> None:
        """Association quality of points against their ids (when the source has them)."""
        if points.ids is None:
            return
        assert self.state is not None
        assoc, compat = assoc_item
        mapped = {
            f.truth_id
            for f in self.state.features
            if f.kind == FeatureKind.POINT and f.truth_id >= 0
        }
        for i, col in assoc.pairs:
            if int(points.ids[i]) < 0:
                continue
            j = int(compat.feature_indices[col])
            if self.state.features[j].truth_id == int(points.ids[i]):
                self.counts.correct += 1
            else:
                self.counts.wrong += 1
        for i in assoc.new + assoc.ambiguous:
            if int(points.ids[i]) in mapped:
                self.counts.missed += 1

    # -- scan matching --------------------------------------------------------------------------

    def _keep_icp_reference(self, scan: ScanRecord | None) -> None:
        """Prepare this step's scan as the next ICP target (None when the step has no scan:
        the next step then uses odometry, since its scan cannot be matched to this instant)."""
        if self.config.motion.model != "icp":
            return
        if scan is None:
            self._icp_reference = None
            return
        from lineslam.frontend.icp import prepare_reference
        from lineslam.frontend.line_extraction import scan_points

        points, _ = scan_points(scan, self.config.extraction)
        self._icp_reference = prepare_reference(points, self.config.motion.icp)

    def _icp_motion(
        self, scan: ScanRecord | None, u_odom: FloatArray, q_odom: FloatArray
    ) -> tuple[FloatArray, FloatArray, str]:
        """The increment between the previous step's scan and this one by ICP, seeded (and
        regularized) by the odometry increment; the odometry itself when the match is poor."""
        from lineslam.frontend.icp import icp
        from lineslam.frontend.line_extraction import scan_points

        reference = self._icp_reference
        self._keep_icp_reference(scan)
        if scan is None or reference is None:
            self.icp_counts["no scan"] += 1
            return u_odom, q_odom, "odometry"
        points, _ = scan_points(scan, self.config.extraction)
        prior = (
            q_odom if (self._odom or self._saw_motion) and self.config.motion.icp_prior else None
        )
        result = icp(reference, points, u_odom, self.config.motion.icp, prior)
        if not result.ok:
            self.icp_counts[result.reason] += 1
            return u_odom, q_odom, "odometry"
        self.icp_counts["icp"] += 1
        return result.delta, result.covariance, "icp"

    # -- deletion ---------------------------------------------------------------------------

    def _delete_unseen(
        self,
        event: _Event,
        line_assoc: tuple[Association, Compatibility] | None,
        point_assoc: tuple[Association, Compatibility] | None,
    ) -> list[int]:
        """Count a miss for every feature predicted in view but not observed; delete those
        with ``map.max_misses`` misses in a row (their rows and columns leave x and P).

        Only kinds observed at this step are judged (a points-only record says nothing about
        lines). Conservative: a feature within the wide new-feature gate of any observation
        may have been seen (ambiguous) and is not missed.
        """
        assert self.state is not None
        state = self.state
        cfg = self.config.map
        assert cfg.max_misses is not None
        wide = chi2_threshold(self.config.association.new_feature_confidence, 2)
        drop: list[int] = []
        for item, kind in ((line_assoc, FeatureKind.LINE), (point_assoc, FeatureKind.POINT)):
            if item is None:
                continue
            assoc, compat = item
            paired = {int(compat.feature_indices[c]) for _, c in assoc.pairs}
            near = np.zeros(compat.shape[1], dtype=bool)
            if compat.shape[0]:
                near = np.asarray((compat.d2 < wide).any(axis=0), dtype=bool)
            candidates = [
                int(j)
                for c, j in enumerate(compat.feature_indices)
                if int(j) not in paired
                and not near[c]
                and state.features[int(j)].created_step < self._step
            ]
            if not candidates:
                continue
            if kind == FeatureKind.LINE:
                visible = self._lines_in_view(candidates, event.scan)
            else:
                visible = self._points_in_view(candidates, event.scan)
            for j, vis in zip(candidates, visible, strict=True):
                if not vis:
                    continue
                info = state.features[j]
                info.misses += 1
                if info.misses >= cfg.max_misses:
                    drop.append(j)
        if not drop:
            return []
        ids = [state.features[j].id for j in drop]
        state.remove(drop)
        for lid, fid in list(self._landmark_feature.items()):
            if fid in ids:
                del self._landmark_feature[lid]
        self.deleted += ids
        return ids

    def _points_in_view(self, indices: list[int], scan: ScanRecord | None) -> list[bool]:
        assert self.state is not None
        return points_in_view(
            self.state.pose, self.state.feature_values(indices), scan, self.config.map
        )

    def _lines_in_view(self, indices: list[int], scan: ScanRecord | None) -> list[bool]:
        assert self.state is not None
        if (
            self.frontend == "lines"
        ):  # the observer's own limits: the simulator's, or the extractor's
            min_length, min_points = self.config.sim.min_length_m, self.config.sim.min_points
        else:
            min_length = self.config.extraction.min_length_m
            min_points = self.config.extraction.min_points
        return lines_in_view(
            self.state.pose,
            [self.state.features[j].extent for j in indices],
            scan,
            self.config.map,
            observer_min_length_m=min_length,
            observer_min_points=min_points,
            max_valid_range_m=self.config.extraction.max_valid_range_m,
        )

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
        mapped = self._mapped_truth()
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

    def _add_lines(
        self, lines: LineObservations, which: list[int], confirmed: bool = True
    ) -> list[int]:
        assert self.state is not None
        if not which:
            return []
        truth = None if lines.truth_ids is None else [int(lines.truth_ids[i]) for i in which]
        if truth is not None and confirmed:
            self.counts.duplicates += sum(1 for t in truth if t >= 0 and t in self._mapped_truth())
        ids = self.state.augment(
            lines.lines[which],
            lines.covariances[which],
            FeatureKind.LINE,
            self._step,
            None,
            truth,
            confirmed=confirmed,
        )
        for fid, i in zip(ids, which, strict=True):
            self._grow_extent(self.state.index_of(fid), self._world_endpoints(lines.endpoints[i]))
        return ids

    def _mapped_truth(self) -> set[int]:
        assert self.state is not None
        return {f.truth_id for f in self.state.features if f.truth_id >= 0 and f.confirmed}

    def _new_lines(self, lines: LineObservations, new: list[int]) -> list[int]:
        """Observations matched by no confirmed feature: new features, tentative or not.

        With ``map.min_observations`` = 1 they are augmented as confirmed features. Otherwise
        each is compared (χ² gate, extent gate) with the tentative lines: a match counts one
        sighting, and at the k-th the tentative line is confirmed; the rest are augmented as
        new tentative lines. A tentative line is augmented at its first sighting — so it keeps
        that instant's correlation with the robot (deferring the augmentation instead loses the
        map's anchoring: 20 runs with min_observations 3 had ANEES 6.3) — but its later
        sightings only count; it is not updated, drawn or counted until confirmed. Returns the
        ids of the features that entered the map at this step.
        """
        assert self.state is not None
        state = self.state
        min_obs = self.config.map.min_observations
        if min_obs <= 1:
            return self._add_lines(lines, new)
        confirmed_now: list[int] = []
        fresh = list(new)
        tentative = state.indices_of_kind(FeatureKind.LINE, confirmed=False)
        if fresh and tentative.size:
            rows = np.asarray(fresh)
            compat = compatibility(
                state,
                FeatureKind.LINE,
                lines.lines[rows],
                lines.covariances[rows],
                feature_indices=tentative,
            )
            max_gap = self.config.association.max_segment_gap_m
            if max_gap is not None:
                compat = gate_by_extent(compat, state, lines.endpoints[rows], max_gap)
            assoc = nearest_neighbour(compat, self._gate, self._gate)
            confirming: list[tuple[int, int]] = []
            for r, col in assoc.pairs:
                j = int(compat.feature_indices[col])
                info = state.features[j]
                info.observed += 1
                info.last_seen_step = self._step
                self._grow_extent(j, self._world_endpoints(lines.endpoints[fresh[r]]))
                if info.observed >= min_obs:
                    info.confirmed = True
                    confirmed_now.append(info.id)
                    confirming.append((r, col))
            if confirming:
                # The confirming sighting is the feature's first update (the earlier ones only
                # counted): a second, small batch after the scan's main update.
                obs = [r for r, _ in confirming]
                cols = [c for _, c in confirming]
                state.update(
                    compat.feature_indices[cols],
                    compat.innovations[obs, cols],
                    compat.h_r[cols],
                    compat.h_f[cols],
                    compat.observation_covariances[obs, cols],
                )
            fresh = [fresh[r] for r in assoc.new]
        self._add_lines(lines, fresh, confirmed=False)
        return confirmed_now

    def _drop_stale_tentatives(self) -> None:
        """Tentative features unseen for their kind's timeout (lines:
        ``map.tentative_timeout_steps``; points: ``points.tentative_timeout_steps`` when set)
        leave x and P (run last in a step: removal renumbers the features the step's
        associations refer to)."""
        assert self.state is not None
        timeout = self.config.map.tentative_timeout_steps
        point_timeout = self.config.points.tentative_timeout_steps or timeout
        stale = [
            i
            for i, f in enumerate(self.state.features)
            if not f.confirmed
            and self._step - f.last_seen_step
            >= (point_timeout if f.kind == FeatureKind.POINT else timeout)
        ]
        self.state.remove(stale)

    # -- points without ids (see point_association.py) ----------------------------------------

    def _points_to_decide(
        self, points: PointObservations | None
    ) -> tuple[PointObservations | None, np.ndarray | None]:
        """The sightings to associate at this step: this scan's, or (``points.window_scans`` >
        1, association by geometry) the held window's once it is released; None while held."""
        if points is None or self.config.points.window_scans <= 1 or self._uses_ids(points):
            return points, None
        released = self._point_window.offer(points)
        if released is None:
            return None, None
        return released.observations, released.groups

    def _uses_ids(self, points: PointObservations) -> bool:
        return self.config.association.known and points.ids is not None

    def _new_points(
        self, points: PointObservations, new: list[int], groups: np.ndarray | None
    ) -> list[int]:
        """Sightings outside every confirmed point's new-landmark gate: new points, tentative
        while ``points.min_observations`` > 1 (the counterpart of ``_new_lines``).

        Each is compared with the tentative points: inside the pairing gate of one, it counts
        a sighting of it (the k-th confirms it, with this sighting as its first update); inside
        only the new-landmark gate, it is ambiguous and dropped; otherwise it is augmented as a
        new tentative point. Scans of a released window go in order, so a landmark seen in
        several of them becomes one tentative point seen several times.
        """
        assert self.state is not None
        min_obs = self.config.points.min_observations
        if min_obs <= 1 or self._uses_ids(points):
            return self._add_points(points, new)
        labels = np.zeros(len(points), dtype=int) if groups is None else groups
        confirmed_now: list[int] = []
        for g in sorted({int(labels[i]) for i in new}):
            rows = [i for i in new if int(labels[i]) == g]
            confirmed_now += self._sight_tentative_points(points, rows, min_obs)
        return confirmed_now

    def _sight_tentative_points(
        self, points: PointObservations, rows: list[int], min_obs: int
    ) -> list[int]:
        assert self.state is not None
        state = self.state
        gates = self._point_gates
        tentative = state.indices_of_kind(FeatureKind.POINT, confirmed=False)
        fresh = list(rows)
        confirmed_now: list[int] = []
        if tentative.size:
            sel = np.asarray(rows)
            compat = compatibility(
                state,
                FeatureKind.POINT,
                points.measurements[sel],
                points.covariances[sel],
                feature_indices=tentative,
            )
            assoc = nearest_neighbour(compat, gates.pair, gates.new)
            confirming: list[tuple[int, int]] = []
            for r, col in assoc.pairs:
                info = state.features[int(compat.feature_indices[col])]
                info.observed += 1
                info.last_seen_step = self._step
                if info.observed >= min_obs:
                    info.confirmed = True
                    confirmed_now.append(info.id)
                    confirming.append((r, col))
                    if info.truth_id >= 0 and info.truth_id in self._mapped_point_truth(info.id):
                        self.counts.duplicates += 1
            if confirming:
                obs = [r for r, _ in confirming]
                cols = [c for _, c in confirming]
                state.update(
                    compat.feature_indices[cols],
                    compat.innovations[obs, cols],
                    compat.h_r[cols],
                    compat.h_f[cols],
                    compat.observation_covariances[obs, cols],
                )
            fresh = [rows[r] for r in assoc.new]
        if fresh:
            ids = None if points.ids is None else [int(points.ids[i]) for i in fresh]
            state.augment(
                points.measurements[fresh],
                points.covariances[fresh],
                FeatureKind.POINT,
                self._step,
                None,
                ids,
                confirmed=False,
            )
        return confirmed_now

    def _mapped_point_truth(self, exclude_id: int) -> set[int]:
        assert self.state is not None
        return {
            f.truth_id
            for f in self.state.features
            if f.kind == FeatureKind.POINT and f.confirmed and f.truth_id >= 0 and f.id != exclude_id
        }

    # -- output -------------------------------------------------------------------------------

    def snapshot(self) -> MapSnapshot:
        """The confirmed map now."""
        assert self.state is not None
        state = self.state
        keep = [i for i, f in enumerate(state.features) if f.confirmed]
        tentative = [i for i, f in enumerate(state.features) if not f.confirmed]
        features = [state.features[i] for i in keep]
        n = len(keep)
        values = state.feature_values(keep).reshape(n, 2)
        extents = np.array(
            [np.full((2, 2), np.nan) if f.extent is None else f.extent for f in features]
        ).reshape(n, 2, 2)
        # The line estimate moves after the extent was last grown: keep it on the line.
        normals = np.column_stack([np.cos(values[:, 1]), np.sin(values[:, 1])])
        offset = np.einsum("nkd,nd->nk", extents, normals) - values[:, :1]  # (n, 2)
        kinds = np.array([int(f.kind) for f in features], dtype=int)
        is_line = (kinds == FeatureKind.LINE)[:, None]
        extents = extents - np.where(is_line, offset, 0.0)[:, :, None] * normals[:, None, :]
        return MapSnapshot(
            ids=np.array([f.id for f in features], dtype=int),
            kinds=kinds,
            values=values,
            covariances=state.feature_covariances(keep).reshape(n, 2, 2),
            extents=extents,
            observed=np.array([f.observed for f in features], dtype=int),
            truth_ids=np.array([f.truth_id for f in features], dtype=int),
            tentative=state.feature_values(tentative).reshape(-1, 2),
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
        deleted: list[int] | None = None,
        motion_source: str = "odometry",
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
            deleted_feature_ids=list(deleted or []),
            motion_source=motion_source,
        )
        self._h_stamps.append(event.stamp)
        self._h_poses.append(pose)
        self._h_cov.append(cov)
        self._h_odom.append(out.odometry_pose)
        self._h_truth.append(np.full(3, np.nan) if truth is None else truth.copy())
        self._h_nfeat.append(sum(1 for f in state.features if f.confirmed))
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


def _sub_compatibility(compat: Compatibility, rows: np.ndarray, cols: np.ndarray) -> Compatibility:
    """The compatibility of a subset of observations (rows) and candidate features (cols)."""
    return Compatibility(
        compat.feature_indices[cols],
        compat.innovations[np.ix_(rows, cols)],
        compat.covariances[np.ix_(rows, cols)],
        compat.observation_covariances[np.ix_(rows, cols)],
        compat.d2[np.ix_(rows, cols)],
        compat.h_r[cols],
        compat.h_f[cols],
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
