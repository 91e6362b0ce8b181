"""One filter run: records in, a Result out. No printing, no files (see output.py, cli.py).

``Slam`` is the step-wise engine that the CLI, the viewer and the ROS node share: feed it
records in time order with ``process``; each observation instant becomes one filter step:

    predict (motion.py: odometry since the last step, or the ICP increment between the last
    two scans) → associate (associate.py: χ² gate, NN or JCBB; known ids) → batched update
    (update.py) → tentative features / augmentation → deletion of features predicted in view
    but not seen ``map.max_misses`` times (map.py); outputs and history in telemetry.py

Several observation records at one instant (e.g. lines and points of the same simulated
instant) become consecutive steps; the later ones skip the prediction (no time has passed).

``lineslam.jobs.runner.run(source, config)`` drives a whole source through it.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from lineslam.config import AssociationConfig, Config
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.frontend.line_extraction import LineExtractionParams, extract_lines
from lineslam.geometry import between, compose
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
from lineslam.slam.ambiguous_sightings import update_with_ambiguous
from lineslam.slam.associate import Association, Compatibility, associate_observations
from lineslam.slam.contested import withhold_contested
from lineslam.slam.fuse import fuse_duplicates
from lineslam.slam.hypotheses import (
    PointHypotheses,
    hypotheses_for,
    hypothesis_step,
    predict_all,
    scored_counts,
)
from lineslam.slam.map import AssociationItem, MapKeeper, ObserverLimits, grow_extents
from lineslam.slam.match_error import (
    match_error_in_gate,
    match_error_in_world,
    split_match_error,
    true_pose_covariance,
)
from lineslam.slam.motion import MotionInput
from lineslam.slam.point_association import (
    PointGates,
    SightingWindow,
    associate_points,
    remove_features,
    sightings_to_decide,
    split_contested,
)
from lineslam.slam.repeats import PointRepeats, inflate_repeated_sightings
from lineslam.slam.revisit import close_loops
from lineslam.slam.sighting_tracks import SightingTracks
from lineslam.slam.state import JointState
from lineslam.slam.telemetry import (
    TIMING_KEYS,
    AssociationCounts,
    History,
    MapSnapshot,
    Result,
    StepOutput,
    TruthTrack,
    empty_map,
    feature_pairs,
    mapped_truth,
    pose_nees,
    snapshot,
)
from lineslam.slam.update import (
    Settling,
    reanchor_first_estimates,
    settling_updates,
    update_seen,
)

#: Truth records kept for interpolation when the run keeps no history.
_TRUTH_KEPT = 256


@dataclass
class _Event:
    """An observation instant waiting for the odometry that brackets it."""

    stamp: float
    lines: LineObservations | None
    points: PointObservations | None
    scan: ScanRecord | None


@dataclass
class _StepResult:
    """What the associate → update → map part of one step produced."""

    pairs: list[tuple[int, int]]
    new_ids: list[int]
    deleted: list[int]
    nis: float = np.nan
    nis_dof: int = 0
    fused: list[int] = field(default_factory=list)  # copies deleted by slam/fuse.py


def with_model_error(lines: LineObservations | None, config: Config) -> LineObservations | None:
    """Lines with the wall model error (association.line_sigma_*, line_unevenness_m) added to
    their covariance.

    The error is the wall's, so it acts where the wall was seen: an offset across the wall
    (σ ``line_sigma_rho_m``) and a turn about the observed segment's middle (σ
    ``line_sigma_phi_deg``), not about the line's foot point. With t the middle's coordinate
    along the line (from the foot point), ρ' = ρ + δs + t δφ: the added covariance is
    J diag(σs², σφ²) Jᵀ, J = [[1, t], [0, 1]]. A turn about the foot point would move a
    segment seen 30 m along its line by 30 m · σφ (26 cm at 0.5°), which outdoors, where
    façades are seen far along their lines, drowns the walls (issue 11, Freiburg campus).

    The turn's variance also holds (δ / L)² for a segment of length L when the wall's surface
    wanders by δ (``line_unevenness_m``): a short piece of an uneven wall is tilted by its
    bumps, a long one averages them (:func:`segment_unevenness_variance`).
    """
    cfg = config.association
    if lines is None or (
        cfg.line_sigma_rho_m == 0.0
        and cfg.line_sigma_phi_deg == 0.0
        and cfg.line_unevenness_m == 0.0
    ):
        return lines
    about_middle = cfg.line_model_error_about == "segment"
    extra = segment_model_error(lines, cfg, about_middle)
    return replace(lines, covariances=lines.covariances + extra)


def segment_model_error(
    lines: LineObservations, cfg: AssociationConfig, about_middle: bool = True
) -> FloatArray:
    """(k, 2, 2): the wall model error of each line as an offset and a turn about the middle
    of its observed segment (``about_middle`` False: about the foot point; see
    :func:`with_model_error`)."""
    phi = lines.lines[:, 1]
    if about_middle:
        middle = lines.endpoints.mean(axis=1)  # (k, 2)
        t = -middle[:, 0] * np.sin(phi) + middle[:, 1] * np.cos(phi)
    else:
        t = np.zeros_like(phi)
    s2 = cfg.line_sigma_rho_m**2
    p2 = np.deg2rad(cfg.line_sigma_phi_deg) ** 2 + segment_unevenness_variance(lines, cfg)
    extra = np.empty((len(phi), 2, 2))
    extra[:, 0, 0] = s2 + t * t * p2
    extra[:, 0, 1] = extra[:, 1, 0] = t * p2
    extra[:, 1, 1] = p2
    return extra


def segment_unevenness_variance(lines: LineObservations, cfg: AssociationConfig) -> FloatArray:
    """(k,): (δ / L)² in rad², the orientation error that a wall's unevenness δ
    (``association.line_unevenness_m``) gives a segment fitted over its length L (0 when δ
    is 0). Off in every default: on four development buildings, sightings against their line
    seen from the reference poses show that the fit's own covariance already covers short
    segments; the model is most short of the error at 1–2 m, which no δ / L term fits
    (issue 11)."""
    if cfg.line_unevenness_m == 0.0:
        return np.zeros(len(lines))
    length = np.linalg.norm(lines.endpoints[:, 1] - lines.endpoints[:, 0], axis=1)
    return np.asarray((cfg.line_unevenness_m / np.maximum(length, 1e-3)) ** 2)


def _lines_of(
    scan: ScanRecord,
    ahead: dict[int, tuple[ScanRecord, LineObservations]],
    params: LineExtractionParams,
) -> LineObservations:
    """The scan's lines: those extracted ahead for it (jobs/runner.py extracts an offline log
    in chunks, frontend/line_batch.py: the same lines), else extracted now."""
    found = ahead.pop(id(scan), None)
    if found is not None and found[0] is scan:
        return found[1]
    return extract_lines(scan, params)


class Slam:
    """The step-wise EKF-SLAM engine shared by the CLI, viewers and the ROS node."""

    def __init__(
        self,
        config: Config,
        truth_map: TruthMap | None = None,
        frontend: str = "lines",
        on_step: Callable[[StepOutput], None] | None = None,
        observer: ObserverLimits | None = None,
        history: bool = True,
    ) -> None:
        """``frontend``: "lines" (line observations arrive as records, e.g. the simulator's)
        or "scan" (extracted here from scans). ``observer``: what that line observer can see,
        for deletion's visibility test; default: the extractor's limits with "scan", none
        (every line in view counts) with "lines" — pass the simulator's limits for it.
        ``history=False`` keeps no per-step history (``result()`` then has no trajectory) and
        only recent truth, so memory stays flat over an unbounded run (a long-running node,
        benchmarks/soak.py)."""
        if frontend not in ("lines", "scan"):
            raise ValueError(f"frontend must be 'lines' or 'scan', got {frontend!r}")
        self.config = config
        self.truth_map = truth_map
        self.frontend = frontend
        self.on_step = on_step
        #: False: steps report an empty map (a run read only through ``result()``; see runner).
        self.history, self.step_maps = history, True
        self.state: JointState | None = None
        self.motion = MotionInput(config.motion, config.extraction)
        self.counts = AssociationCounts()
        if observer is None:
            observer = (
                ObserverLimits(config.extraction.min_length_m, config.extraction.min_points)
                if frontend == "scan"
                else ObserverLimits(0.0, 0)
            )
        self.mapper = MapKeeper(config, observer, self.counts)
        self._point_gates = PointGates.from_config(config)
        self.point_window = SightingWindow(
            config.points.window_scans, config.points.window_min_sightings
        )
        #: The multiple-hypothesis branches for points (slam/hypotheses.py), None: off.
        self.hypotheses = hypotheses_for(config)
        self.point_repeats, self.tracks = PointRepeats(config.points), SightingTracks(config.points)
        self.latest: StepOutput | None = None
        self._dead_reckoning: FloatArray | None = None
        self._pending: deque[_Event] = deque()
        self._scan_for_display: ScanRecord | None = None
        self._last_scan: ScanRecord | None = None
        self._truth = TruthTrack(keep=None if history else _TRUTH_KEPT)
        self._observed_truth: set[int] = set()
        self._history = History()
        self._step = 0
        self._last_stamp = -np.inf
        #: Steps at which the revisit search closed a loop (slam/revisit.py).
        self.revisits = 0
        #: Lines of scans still to come, by id(scan): jobs/runner.py extracts logs in chunks.
        self.lines_ahead: dict[int, tuple[ScanRecord, LineObservations]] = {}

    @property
    def steps_done(self) -> int:
        """Filter steps taken so far."""
        return self._step

    @property
    def icp_counts(self) -> Counter[str]:
        """Scan-matching outcomes: "icp" / "scan_to_map" if used, else the fallback's reason."""
        return self.motion.icp.counts + self.motion.scan_to_map.counts

    @property
    def deleted(self) -> list[int]:
        """Ids of the features deleted so far."""
        return self.mapper.deleted

    # -- input ------------------------------------------------------------------------------

    def process(self, record: Record) -> StepOutput | None:
        """Feed one record; returns the newest StepOutput if this record completed a step."""
        before = self._step
        if isinstance(record, OdometryRecord):
            self.motion.odometry.append(record)
            self._drain(final=False)
        elif isinstance(record, MotionRecord):
            self.motion.accumulated.add(record)
        elif isinstance(record, TruthRecord):
            self._truth.add(record.stamp, record.pose)
        elif isinstance(record, ScanRecord):
            self._last_scan = record
            if self.frontend == "scan":
                self._queue(_Event(record.stamp, self._extract(record), None, record))
            else:
                self._scan_for_display = record
        elif isinstance(record, LineObservations):
            if self.frontend == "lines":
                self._queue(
                    _Event(
                        record.stamp,
                        record,
                        None,
                        _same_instant(self._scan_for_display, record.stamp),
                    )
                )
        elif isinstance(record, PointObservations):
            # A scan of the same instant lets deletion check the points for occlusion.
            self._queue(
                _Event(record.stamp, None, record, _same_instant(self._last_scan, record.stamp))
            )
        return self.latest if self._step > before else None

    def flush(self) -> StepOutput | None:
        """Process observations still waiting for odometry (end of data)."""
        before = self._step
        self._drain(final=True)
        return self.latest if self._step > before else None

    def _extract(self, scan: ScanRecord) -> LineObservations:
        return _lines_of(scan, self.lines_ahead, self.config.extraction)

    def _queue(self, event: _Event) -> None:
        self._pending.append(event)
        self._drain(final=False)

    def _drain(self, final: bool) -> None:
        while self._pending:
            event = self._pending[0]
            odom = self.motion.odometry.pose_at(event.stamp, final or len(self._pending) > 16)
            if odom is None and self.motion.odometry:
                return  # wait for odometry that brackets this instant
            self._pending.popleft()
            if event.stamp < self._last_stamp:
                continue  # out of order: a filter cannot go back in time
            self._filter_step(event, odom)

    # -- the filter step ----------------------------------------------------------------------

    def _filter_step(self, event: _Event, odom: FloatArray | None) -> None:
        t_start = time.perf_counter()
        timings = dict.fromkeys(TIMING_KEYS, 0.0)
        motion_source = "odometry"
        if self.state is None:
            pose0 = _initial_pose(self._truth, event.stamp, odom)
            self.state = _new_state(pose0, self.config)
            self._dead_reckoning = pose0.copy()
            self.motion.start(event.scan)
        elif event.stamp > self._last_stamp:
            t0 = time.perf_counter()
            u, q, motion_source = self.motion.increment(odom, event.scan)
            q = _predict(self.state, self.hypotheses, u, q, motion_source, self.config)
            for carried in (self.point_window, self.tracks):
                carried.move(u, q)
            assert self._dead_reckoning is not None
            self._dead_reckoning = compose(self._dead_reckoning, u)
            timings["predict"] = time.perf_counter() - t0
        # else: another record of the same instant — no time passed, nothing to predict.
        self.motion.stepped(odom)
        if event.lines is not None and event.lines.truth_ids is not None:
            self._observed_truth.update(int(t) for t in event.lines.truth_ids if t >= 0)
        if self.config.stage == "augment":
            t0 = time.perf_counter()
            step = _StepResult(
                [], self.mapper.augment_all(self.state, event.lines, event.points, self._step), []
            )
            timings["augment"] = time.perf_counter() - t0
        elif self.config.stage == "slam":
            step = self._slam_step(event, timings)
        else:
            step = _StepResult([], [], [])
        timings["step"] = time.perf_counter() - t_start
        self._record(event, timings, step, motion_source)
        if self.hypotheses is not None:
            self.hypotheses.rewrite(self._history)

    def _slam_step(self, event: _Event, timings: dict[str, float]) -> _StepResult:
        """associate → one batched update → new features → deletion."""
        assert self.state is not None
        if self.hypotheses is not None:
            self.state, hyp = hypothesis_step(
                self.hypotheses,
                self.state,
                event.lines,
                event.points,
                self.config,
                self._step,
                self.counts,
                self._point_gates.relocalizing(self.state),
            )
            if hyp is not None:
                return _StepResult(hyp.pairs, hyp.new_ids, [], hyp.nis, hyp.nis_dof)
        state, lines = self.state, with_model_error(event.lines, self.config)
        landmarks, gates = self.mapper.landmark_feature, self._point_gates
        points, point_groups = sightings_to_decide(
            event.points, self.config, self.point_window, gates.relocalizing(state)
        )
        tracks = self.tracks.link(points, point_groups, state)  # before any compatibility
        t0 = time.perf_counter()
        line_assoc = _associate(state, lines, self.config, landmarks, gates)
        line_assoc = _line_repeats(state, line_assoc, lines, self._step, self.config, self.latest)
        point_assoc = _associate(state, points, self.config, landmarks, gates, point_groups, tracks)
        point_assoc = _point_repeats(self, state, point_assoc, event.stamp)
        timings["associate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = _update_and_blend(
            self, state, line_assoc, point_assoc, lines, points, point_groups, event.stamp
        )
        timings["update"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        closed: list[tuple[int, int]] = []
        if lines is not None and line_assoc is not None and self.config.association.revisit:
            closed = close_loops(state, lines, line_assoc[0], self._step, self.config)
            if closed:
                out.pairs += closed
                self.revisits += 1
        if lines is not None and line_assoc is not None:
            if lines.truth_ids is not None:
                self.counts.score(state, *line_assoc, lines.truth_ids, mapped_truth(state), False)
            out.new_ids += self.mapper.new_lines(state, lines, line_assoc[0].new, self._step)
        if points is not None and point_assoc is not None:
            if points.ids is not None:
                mapped = mapped_truth(state, FeatureKind.POINT, confirmed_only=False)
                self.counts.score(state, *point_assoc, points.ids, mapped, True)
            if point_assoc[0].new:
                out.new_ids += self.mapper.new_points(
                    state, points, point_assoc[0].new, self._step, point_groups, tracks
                )
        split = split_contested(state, points, point_assoc, point_groups, self._step, gates)
        out.new_ids += split[0]
        timings["augment"] = time.perf_counter() - t0
        if self.config.map.max_misses is not None:
            out.deleted = self.mapper.delete_unseen(
                state, self._step, event.scan, line_assoc, point_assoc
            )
        self.mapper.drop_stale_tentatives(state, self._step)
        remove_features(state, split[1])
        out.fused = fuse_duplicates(state, self._step, self.config, bool(closed))
        return out

    # -- output -------------------------------------------------------------------------------

    def snapshot(self) -> MapSnapshot:
        """The confirmed map now."""
        assert self.state is not None
        return snapshot(self.state)

    def map_to_odom(self) -> FloatArray:
        """Pose of the odometry frame in the map frame: x̂ ⊕ ⊖odom (for a ROS map→odom tf)."""
        odom = self.motion.odometry_at_last_step
        if self.state is None or odom is None:
            return np.zeros(3)
        return compose(self.state.pose, between(odom, np.zeros(3)))

    def _record(
        self, event: _Event, timings: dict[str, float], step: _StepResult, motion_source: str
    ) -> None:
        assert self.state is not None and self._dead_reckoning is not None
        state = self.state
        truth = self._truth.at(event.stamp)
        pose, cov = state.pose, true_pose_covariance(state)
        nees = pose_nees(pose, cov, truth) if truth is not None and self._step > 0 else np.nan
        self._last_stamp = event.stamp
        out = StepOutput(
            index=self._step,
            stamp=event.stamp,
            pose=pose,
            pose_covariance=cov,
            odometry_pose=self._dead_reckoning.copy(),
            truth_pose=None if truth is None else truth.copy(),
            map=self.snapshot() if self.step_maps else empty_map(),
            observations=event.lines,
            point_observations=event.points,
            associations=np.array(step.pairs, dtype=int).reshape(-1, 2),
            new_feature_ids=step.new_ids,
            scan=event.scan,
            nees=nees,
            nis=step.nis,
            nis_dof=step.nis_dof,
            timings=timings,
            deleted_feature_ids=list(step.deleted),
            fused_feature_ids=list(step.fused),
            line_sightings=self.mapper.take_line_sightings(),
            motion_source=motion_source,
        )
        if self.history:
            confirmed = len(out.map) if self.step_maps else _confirmed_count(state)
            self._history.append(out, confirmed)
        self._step += 1
        self.latest = out
        if self.on_step is not None:
            self.on_step(out)

    def result(self, source_name: str = "") -> Result:
        """The run so far as a Result (callable at any time, e.g. after an interruption)."""
        return self._history.result(
            self.config,
            source_name,
            self._truth,
            snapshot(self.state, joint=True) if self.state is not None else empty_map(),
            self.truth_map,
            scored_counts(self.hypotheses, self.counts),
            self._observed_truth,
        )


def _predict(
    state: JointState,
    hypotheses: PointHypotheses | None,
    u: FloatArray,
    q: FloatArray,
    source: str,
    config: Config,
) -> FloatArray:
    """The prediction with the Q it used: a matched step's (1 − share)·Q, its match error
    kept as the instant's common pose noise (``motion.match_error_share``, match_error.py)."""
    q, match_error = split_match_error(q, source, config.motion.match_error_share)
    predict_all(state, hypotheses, u, q)
    state.instant_pose_noise = match_error_in_world(state.pose, match_error)
    return q


def _associate(
    state: JointState,
    obs: LineObservations | PointObservations | None,
    config: Config,
    landmark_feature: dict[int, int],
    gates: PointGates,
    groups: np.ndarray | None = None,
    tracks: SightingTracks | None = None,
) -> AssociationItem | None:
    """One kind's association at this step (points decided by slam/point_association.py)."""
    if obs is None:
        return None
    if isinstance(obs, LineObservations):
        reanchor_first_estimates(state, config)  # ekf.reanchor_*: before the lines' Jacobians

    def decide_points(compat: Compatibility) -> Association:
        return associate_points(compat, state, gates, groups, bound)

    bound = None if tracks is None or not config.points.track_confirmed else tracks.bound

    with match_error_in_gate(state, config.motion.match_error_in_gate):
        assoc, compat = associate_observations(state, obs, config, landmark_feature, decide_points)
    if isinstance(obs, LineObservations):
        assoc = withhold_contested(assoc, compat, state, obs.endpoints, config)
    if tracks is not None and isinstance(obs, PointObservations):
        tracks.bind_pairs(state, (assoc, compat))
    return assoc, compat


def _point_repeats(
    slam: Slam, state: JointState, item: AssociationItem | None, stamp: float
) -> AssociationItem | None:
    """The point pairs with repeated sightings' R inflated (slam/repeats.py); a released
    window's sightings at their own scans' stamps."""
    stamps = slam.point_window.released_stamps
    return slam.point_repeats.inflate(state, item, slam._step, stamp, stamps)


def _update_and_blend(
    slam: Slam,
    state: JointState,
    line_assoc: AssociationItem | None,
    point_assoc: AssociationItem | None,
    lines: LineObservations | None,
    points: PointObservations | None,
    groups: np.ndarray | None,
    stamp: float,
) -> _StepResult:
    """The step's pairings in one update, then its ambiguous point sightings against their
    candidate sets (points.ambiguous_update, slam/ambiguous_sightings.py)."""
    settling = settling_updates(slam.config)
    out = _update(state, slam._step, line_assoc, point_assoc, lines, settling)
    gates = slam._point_gates
    reloc = gates.relocalizing(state)
    slam.counts.blended += update_with_ambiguous(
        state,
        points,
        point_assoc,
        groups,
        slam.config,
        gates.pair,
        reloc,
        slam.point_repeats,
        stamp,
    )
    return out


def _update(
    state: JointState,
    step: int,
    line_assoc: AssociationItem | None,
    point_assoc: AssociationItem | None,
    lines: LineObservations | None,
    settling: Settling,
) -> _StepResult:
    """The instant's pairs of both kinds in one update, and the updated lines' extents."""
    items = [item for item in (line_assoc, point_assoc) if item is not None]
    groups = [(compat, assoc.pairs) for assoc, compat in items]
    pairs = feature_pairs(state, groups)
    report = update_seen(state, groups, step, settling)
    if report is None:
        return _StepResult(pairs, [], [])
    if lines is not None and line_assoc is not None:
        assoc, compat = line_assoc
        grow_extents(state, lines, [(i, compat.feature_indices[c]) for i, c in assoc.pairs])
    return _StepResult(pairs, [], [], report.nis, report.dof)


def _line_repeats(
    state: JointState,
    item: AssociationItem | None,
    lines: LineObservations | None,
    step: int,
    config: Config,
    previous: StepOutput | None,
) -> AssociationItem | None:
    """The line pairs with repeated sightings' wall model error inflated (slam/repeats.py;
    off: ``item`` itself). ``previous``: the last step's output (how far the robot moved)."""
    cfg = config.association
    if cfg.line_repeat_correlation == 0.0 or lines is None or item is None:
        return item
    error = segment_model_error(lines, cfg, cfg.line_model_error_about == "segment")
    moved = 0.0 if previous is None else float(np.hypot(*(state.pose[:2] - previous.pose[:2])))
    return inflate_repeated_sightings(state, item, lines, error, step, config, moved)


def _new_state(pose: FloatArray, config: Config) -> JointState:
    ekf = config.ekf
    return JointState(pose, jacobians=ekf.jacobians, anchored_lines=ekf.line_anchors)


def _initial_pose(truth: TruthTrack, stamp: float, odom: FloatArray | None) -> FloatArray:
    """Where the filter starts: at the truth (so the map is in the truth's frame), else at the
    odometry, else at the origin."""
    pose = truth.at(stamp)
    if pose is None and truth and 0.0 <= stamp - truth.latest[0] <= 0.1:
        # Truth at its own rate (MRCLAM's Vicon, 100 Hz) has not yet passed this instant:
        # start at its latest pose rather than in another frame than the truth map.
        pose = truth.latest[1]
    if pose is not None:
        return pose.copy()
    if odom is not None:
        return odom.copy()
    return np.zeros(3)


def _confirmed_count(state: JointState) -> int:
    return [f.confirmed for f in state.features].count(True)


def _same_instant(scan: ScanRecord | None, stamp: float) -> ScanRecord | None:
    return scan if scan is not None and scan.stamp == stamp else None
