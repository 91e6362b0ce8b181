"""Predict's inputs: the increment u and its noise Q between two filter steps.

Three ways to get them, in order of preference of the configured motion model:

- odometry poses, interpolated at the observation instants (:class:`OdometryBuffer`);
  u = odom(t_k−1) ⊖ odom(t_k), Q from ``MotionConfig.covariance``;
- motion increments (v, ω integrated by the reader, or increments with their own covariance),
  compounded between steps (:class:`MotionAccumulator`);
- scan matching (:class:`IcpMotion`, owning the reference scan): ICP between the previous
  step's scan and this one, seeded and regularized by the odometry increment;
- scan-to-map matching (:class:`ScanToMapMotion`): each scan against a local map of the
  recent ones (small_gicp), fused with the odometry increment.
"""

from __future__ import annotations

import statistics
from collections import Counter, deque
from dataclasses import replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from lineslam.features.base import FloatArray
from lineslam.geometry import between, compose, compound, wrap_angle
from lineslam.records import MotionRecord, OdometryRecord, ScanRecord

if TYPE_CHECKING:
    from collections.abc import Iterator

    from lineslam.config import MotionConfig
    from lineslam.frontend.icp import ReferenceScan
    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.frontend.local_map import LocalPointMap
    from lineslam.frontend.scan_to_map import ScanToMapMatcher


class OdometryBuffer:
    """The latest odometry records, for the pose at an observation instant."""

    def __init__(self, maxlen: int = 256) -> None:
        self._records: deque[OdometryRecord] = deque(maxlen=maxlen)

    def __bool__(self) -> bool:
        return bool(self._records)

    def __len__(self) -> int:
        return len(self._records)

    def append(self, record: OdometryRecord) -> None:
        self._records.append(record)

    def pose_at(self, stamp: float, force: bool) -> FloatArray | None:
        """Odometry pose at ``stamp``, interpolated between the records that bracket it.

        None when no record is newer than ``stamp`` yet (wait for one), unless ``force``: then
        the newest pose. Before the oldest record: the oldest pose.
        """
        if not self._records:
            return None
        newest = self._records[-1]
        if newest.stamp < stamp:
            return np.asarray(newest.pose, dtype=float) if force else None
        before = None
        for rec in reversed(self._records):
            if rec.stamp <= stamp:
                before = rec
                break
        if before is None:
            return np.asarray(self._records[0].pose, dtype=float)
        after = next(r for r in self._records if r.stamp >= stamp)
        if after.stamp == before.stamp:
            return np.asarray(before.pose, dtype=float)
        a = (stamp - before.stamp) / (after.stamp - before.stamp)
        d = between(before.pose, after.pose)
        return compose(before.pose, np.array([a * d[0], a * d[1], a * d[2]]))


class MotionAccumulator:
    """Motion increments compounded since the last step, with their covariance if they have one.

    Also the path length and total |rotation| travelled: the noise of an accumulated motion
    grows with what was travelled, not with the net increment (a robot that turned 190° back
    and forth has a small net rotation).
    """

    def __init__(self, random_walk: MotionConfig | None = None) -> None:
        #: Without their own covariance, increments add this config's random-walk noise one
        #: by one, so a heading error along a long step reaches its position (a single Q at
        #: the end of the step would put none there).
        self.random_walk = random_walk if random_walk and random_walk.has_random_walk else None
        self.saw_motion = False
        self.delta = np.zeros(3)
        self.covariance = np.zeros((3, 3))
        self.has_covariance = False
        self.travel = np.zeros(2)

    def add(self, record: MotionRecord) -> None:
        self.saw_motion = True
        delta = np.asarray(record.delta, dtype=float)
        new, j1, j2 = compound(self.delta, delta)
        self.travel += (float(np.hypot(delta[0], delta[1])), abs(float(delta[2])))
        q = record.covariance
        if q is not None:
            self.has_covariance = True
            self.covariance = j1 @ self.covariance @ j1.T + j2 @ np.asarray(q) @ j2.T
        elif self.random_walk is not None:
            q_rw = self.random_walk.random_walk_covariance(delta)
            self.covariance = j1 @ self.covariance @ j1.T + j2 @ q_rw @ j2.T
        else:
            self.covariance = j1 @ self.covariance @ j1.T
        self.delta = new

    def restart(self) -> None:
        """Forget what came before the first step (the filter starts there)."""
        self.delta = np.zeros(3)
        self.covariance = np.zeros((3, 3))
        self.travel = np.zeros(2)

    def take(self, motion: MotionConfig) -> tuple[FloatArray, FloatArray]:
        """(u, Q) accumulated since the last step, and start accumulating anew."""
        u = self.delta
        if self.has_covariance:
            q = self.covariance
        else:
            travel = np.array([self.travel[0], 0.0, self.travel[1]])
            if self.random_walk is None:
                q = motion.covariance(travel)
            else:  # its random walk was propagated increment by increment
                q = motion.covariance(travel, random_walk=False) + self.covariance
        self.travel = np.zeros(2)
        self.delta = np.zeros(3)
        self.covariance = np.zeros((3, 3))
        self.has_covariance = False
        return u, q


def _agrees(
    u: FloatArray, cov: FloatArray, u_odom: FloatArray, q_odom: FloatArray, gate: float
) -> bool:
    """The match ``u`` within the χ² ``gate`` of the odometry increment (0: always)."""
    if gate <= 0.0:
        return True
    d = np.asarray(u, dtype=float) - u_odom
    d[2] = wrap_angle(float(d[2]))
    return float(d @ np.linalg.solve(cov + q_odom, d)) <= gate


class IcpMotion:
    """ICP between consecutive steps' scans; owns the reference scan (the previous step's)."""

    def __init__(self, motion: MotionConfig, extraction: LineExtractionParams) -> None:
        self.motion = motion
        self.extraction = extraction
        self.enabled = motion.model == "icp"
        self._reference: ReferenceScan | None = None
        #: Outcomes: "icp" for used matches, else the reason of the fallback.
        self.counts: Counter[str] = Counter()
        #: With icp.local_map_m: the last scans at the matcher's own poses (its dead reckoning).
        self._local_map: LocalPointMap | None = None
        self._pose = np.zeros(3)
        self._heading_z: deque[float] = deque(maxlen=100)
        #: The last used match (the constant-velocity seed of icp_recovery); None after a
        #: fallback. ``reseeded``: matches won by a seed other than the odometry's.
        self._last_match: FloatArray | None = None
        self.reseeded = 0
        #: The previous step's scan (the heading check's line vote); matches whose heading the
        #: check doubted (frontend/heading_check.py).
        self._previous_scan: ScanRecord | None = None
        self.heading_doubted = 0
        if motion.icp.local_map_m > 0.0:
            from lineslam.frontend.local_map import LocalPointMap

            p = motion.icp
            self._local_map = LocalPointMap(p.local_map_m, p.local_map_scans, p.local_map_voxel_m)

    def keep_reference(
        self,
        scan: ScanRecord | None,
        points: FloatArray | None = None,
        increment: FloatArray | None = None,
    ) -> None:
        """Prepare this step's scan as the next ICP target (None when the step has no scan:
        the next step then uses odometry, since its scan cannot be matched to this instant).
        ``points``: the scan's valid points when the caller already has them. With a local
        map, the target is the map, which this scan joins ``increment`` after the last one."""
        if not self.enabled:
            return
        self._previous_scan = scan
        if scan is None:
            self._reference = None
            if self._local_map is not None:
                self._local_map.clear()
            return
        from lineslam.frontend.icp import prepare_reference
        from lineslam.frontend.line_extraction import scan_points

        if points is None:
            points, _ = scan_points(scan, self.extraction)
        if self._local_map is None:
            self._reference = prepare_reference(points, self.motion.icp)
            return
        if increment is None or not len(self._local_map):
            self._local_map.clear()
            self._pose = np.zeros(3)
        else:
            self._pose = compose(self._pose, increment)
        self._local_map.add(self._pose, points)
        self._reference = prepare_reference(self._local_map.points_in(self._pose), self.motion.icp)

    def _heading_outlier(self, u: FloatArray, u_odom: FloatArray, q_odom: FloatArray) -> bool:
        """The match turns unlike the odometry by far more than the recent matches did.

        How much to trust the odometry's heading differs between logs by an order of
        magnitude (wheel odometry with slips, or drift-only odometry), so the scale is the
        log's own: the median of the recent |Δθ| / σθ between matches and odometry."""
        ratio = self.motion.icp.odometry_outlier_ratio
        if ratio <= 0.0:
            return False
        z = abs(float(wrap_angle(float(u[2]) - float(u_odom[2])))) / max(
            float(np.sqrt(q_odom[2, 2])), 1e-9
        )
        history = self._heading_z
        # statistics.median: np.median's value ((a + b) / 2 of the middle pair), 5× cheaper here.
        outlier = len(history) >= 10 and z > ratio * statistics.median(history)
        if not outlier:
            history.append(z)
        return outlier

    def increment(
        self, scan: ScanRecord | None, u_odom: FloatArray, q_odom: FloatArray, has_odometry: bool
    ) -> tuple[FloatArray, FloatArray, str]:
        """The increment between the previous step's scan and this one by ICP, seeded (and,
        with odometry, regularized) by the odometry increment; the odometry itself when the
        match is poor. Returns (u, Q, "icp" or "odometry")."""
        from lineslam.frontend.icp_failure import match_with_reseeds, support_inflation
        from lineslam.frontend.line_extraction import scan_points

        reference = self._reference
        # The scan's points serve twice: matched now, and the next step's reference.
        points = None if scan is None else scan_points(scan, self.extraction)[0]
        if scan is None or reference is None or points is None:
            self.keep_reference(scan, points)
            self.counts["no scan"] += 1
            return u_odom, q_odom, "odometry"
        prior = q_odom if has_odometry and self.motion.icp_prior else None
        recovery = self.motion.icp_recovery
        result, seed_index = match_with_reseeds(
            reference, points, u_odom, self.motion.icp, recovery, prior, self._last_match
        )
        result = support_inflation(result, recovery)
        if result.ok and has_odometry and self._heading_outlier(result.delta, u_odom, q_odom):
            result = replace(result, ok=False, reason="turns unlike the odometry")
        if (
            result.ok
            and has_odometry
            and not _agrees(
                result.delta, result.covariance, u_odom, q_odom, self.motion.icp.odometry_gate
            )
        ):
            result = replace(result, ok=False, reason="disagrees with the odometry")
        if not result.ok:
            self.keep_reference(scan, points, u_odom)
            self.counts[result.reason] += 1
            self._last_match = None
            return u_odom, q_odom, "odometry"
        previous = self._previous_scan
        self.keep_reference(scan, points, result.delta)
        self.counts["icp"] += 1
        self._last_match = result.delta
        self.reseeded += seed_index > 0
        if has_odometry and self.motion.heading_check.enabled:
            return (
                *self._checked_heading(
                    result.delta, result.covariance, u_odom, q_odom, previous, scan
                ),
                "icp",
            )
        return result.delta, result.covariance, "icp"

    def _checked_heading(
        self,
        u: FloatArray,
        q: FloatArray,
        u_odom: FloatArray,
        q_odom: FloatArray,
        previous: ScanRecord | None,
        scan: ScanRecord,
    ) -> tuple[FloatArray, FloatArray]:
        """(u, Q) of a used match after the heading check (frontend/heading_check.py): the
        lines are extracted only when ICP and the odometry disagree enough to ask them."""
        from lineslam.frontend import heading_check as hc
        from lineslam.frontend.line_extraction import extract_lines

        params = self.motion.heading_check
        if previous is None or not hc.needs_lines(u, q, u_odom, q_odom, params):
            return u, q
        turn = hc.line_turn(
            extract_lines(previous, self.extraction),
            extract_lines(scan, self.extraction),
            (float(u[2]), float(u_odom[2])),
            params,
        )
        if not hc.doubts_heading(u, q, u_odom, q_odom, turn, params):
            return u, q
        self.heading_doubted += 1
        return hc.doubted_increment(u, q, u_odom, q_odom, params)


class ScanToMapMotion:
    """Scan-to-map matching (lineslam.frontend.scan_to_map): each step's scan registered
    against a local map of the recent scans, fused with the odometry increment."""

    def __init__(self, motion: MotionConfig, extraction: LineExtractionParams) -> None:
        self.motion = motion
        self.extraction = extraction
        self.enabled = motion.model == "scan_to_map"
        self._matcher: ScanToMapMatcher | None = None
        # Scan-to-scan ICP as the seed, for logs with large motions between scans.
        self._icp = IcpMotion(motion, extraction)
        self._icp.enabled = self.enabled and motion.scan_to_map.seed in ("icp", "both")
        #: Outcomes: "scan_to_map" for used matches, else the reason of the fallback.
        self.counts: Counter[str] = Counter()

    def start(self, scan: ScanRecord | None) -> None:
        """The first scan founds the local map."""
        if not self.enabled or scan is None:
            return
        from lineslam.frontend.line_extraction import scan_points
        from lineslam.frontend.scan_to_map import ScanToMapMatcher

        self._matcher = ScanToMapMatcher(self.motion.scan_to_map)
        self._matcher.start(scan_points(scan, self.extraction)[0])
        self._icp.keep_reference(scan)

    def increment(
        self, scan: ScanRecord | None, u_odom: FloatArray, q_odom: FloatArray, has_odometry: bool
    ) -> tuple[FloatArray, FloatArray, str]:
        """(u, Q, "scan_to_map", "icp" or "odometry"): when the match is poor, its seed (the
        ICP increment when seeded by a successful ICP, else the odometry)."""
        from lineslam.frontend.line_extraction import scan_points

        if scan is None or self._matcher is None:
            self.start(scan)
            self.counts["no scan"] += 1
            return u_odom, q_odom, "odometry"
        points, _ = scan_points(scan, self.extraction)
        u_seed, q_seed, seed_source = u_odom, q_odom, "odometry"
        if self._icp.enabled:
            u_seed, q_seed, seed_source = self._icp.increment(scan, u_odom, q_odom, has_odometry)
        if seed_source == "odometry":
            result = self._matcher.match(points, u_odom, q_odom if has_odometry else None)
        else:
            q_fused = q_odom if has_odometry else None
            result = self._matcher.match(points, u_odom, q_fused, u_seed, q_seed)
        if not result.ok:
            self.counts[result.reason] += 1
            return u_seed, q_seed, seed_source
        self.counts["scan_to_map"] += 1
        return result.delta, result.covariance, "scan_to_map"


class AheadMotion(NamedTuple):
    """One motion call of a run, computed ahead of the filter (jobs/motion_process.py runs the
    same records through slam/motion_ahead.py in a second process)."""

    #: "start" (the first step) or "increment"; the stamp of the step's scan (None: no scan).
    call: str
    scan_stamp: float | None
    u: FloatArray | None
    q: FloatArray | None
    source: str
    #: The outcomes the call counted: ("icp" | "scan_to_map", key) pairs; matches reseeded;
    #: matches whose heading the heading check doubted.
    counted: tuple[tuple[str, str], ...]
    reseeded: int
    heading_doubted: int = 0


class MotionAheadError(RuntimeError):
    """The motion computed ahead does not belong to this step (a bug, never bad input)."""


class MotionInput:
    """Everything predict needs between two steps, from whichever motion records arrive.

    ``ahead``: the run's motion calls computed ahead, in order (offline logs; see
    AheadMotion). Then start and increment only take the next one: the same values as
    computing them here, since they depend on the records alone, never on the filter."""

    def __init__(self, motion: MotionConfig, extraction: LineExtractionParams) -> None:
        self.config = motion
        self.odometry = OdometryBuffer()
        self.accumulated = MotionAccumulator(motion)
        self.icp = IcpMotion(motion, extraction)
        self.scan_to_map = ScanToMapMotion(motion, extraction)
        #: The odometry pose at the last step (None until a step had odometry).
        self.odometry_at_last_step: FloatArray | None = None
        self.ahead: Iterator[AheadMotion] | None = None

    def _take_ahead(self, call: str, scan: ScanRecord | None) -> AheadMotion:
        assert self.ahead is not None
        item = next(self.ahead, None)
        stamp = None if scan is None else scan.stamp
        if item is None or item.call != call or item.scan_stamp != stamp:
            got = "nothing" if item is None else f"{item.call} at {item.scan_stamp!r}"
            raise MotionAheadError(
                f"motion computed ahead: expected {call} at {stamp!r}, got {got}"
            )
        for counter, key in item.counted:
            (self.icp.counts if counter == "icp" else self.scan_to_map.counts)[key] += 1
        self.icp.reseeded += item.reseeded
        self.icp.heading_doubted += item.heading_doubted
        return item

    def start(self, scan: ScanRecord | None) -> None:
        """The first step: nothing to predict; its scan is the first ICP reference."""
        self.accumulated.restart()
        if self.ahead is not None:
            self._take_ahead("start", scan)
            return
        self.icp.keep_reference(scan)
        self.scan_to_map.start(scan)

    def increment(
        self, odom: FloatArray | None, scan: ScanRecord | None
    ) -> tuple[FloatArray, FloatArray, str]:
        """(u, Q, source) from the last step to this one (odometry pose ``odom`` at it)."""
        if self.ahead is not None:
            item = self._take_ahead("increment", scan)
            assert item.u is not None and item.q is not None
            return item.u, item.q, item.source
        if odom is not None and self.odometry_at_last_step is not None:
            u = between(self.odometry_at_last_step, odom)
            q = self.config.covariance(u)
        else:
            u, q = self.accumulated.take(self.config)
        has_odometry = bool(self.odometry) or self.accumulated.saw_motion
        if self.config.model == "icp":
            return self.icp.increment(scan, u, q, has_odometry)
        if self.config.model == "scan_to_map":
            return self.scan_to_map.increment(scan, u, q, has_odometry)
        return u, q, "odometry"

    def stepped(self, odom: FloatArray | None) -> None:
        """A step happened at odometry pose ``odom`` (kept when known)."""
        if odom is not None:
            self.odometry_at_last_step = odom
