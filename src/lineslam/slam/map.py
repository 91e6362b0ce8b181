"""The map's life cycle: augmentation of new features, tentative lines, deletion of unseen ones.

- Augmentation (``JointState.augment``): observations no confirmed feature explains become
  features, their cross-covariance with the robot and the map kept.
- Tentative features (``map.min_observations`` = k > 1 for lines; ``points.min_observations``
  for points associated without ids, see ``new_points``): a new line enters x and P at its first
  sighting as a *tentative* feature; later sightings (χ² and extent gate against the tentative
  lines) only count, and the k-th confirms it with its first update. A tentative line unseen
  for ``map.tentative_timeout_steps`` steps is removed.
- Deletion (``map.max_misses``): a confirmed feature predicted in view but not observed that
  many steps in a row leaves x and P. With ``map.keep_unseen_after_steps`` a feature unseen for
  that long is no longer judged: on return after a long loop the pose error puts the old walls
  outside their gates, and deleting them would remove what closes the loop.
- Extents: each line keeps the world endpoints of its observed part (for the extent gate,
  visibility and drawing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lineslam.config import Config
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import transform_points
from lineslam.records import LineObservations, PointObservations, ScanRecord
from lineslam.slam.associate import (
    Association,
    Compatibility,
    chi2_threshold,
    compatibility,
    gate_by_extent,
    nearest_neighbour,
)
from lineslam.slam.point_association import (
    PointGates,
    decide_tentative_sightings,
    decide_tracked_tentatives,
    refine_tentative,
)
from lineslam.slam.sighting_tracks import SightingTracks
from lineslam.slam.state import JointState
from lineslam.slam.telemetry import AssociationCounts, mapped_truth
from lineslam.slam.update import confirm_with_pairs
from lineslam.visibility import lines_in_view, points_in_view

AssociationItem = tuple[Association, Compatibility]


@dataclass(frozen=True)
class ObserverLimits:
    """What the line observer can see: a line shorter than ``min_length_m`` or with fewer than
    ``min_points`` beams on it is not observed, so its absence is not a miss."""

    min_length_m: float
    min_points: int


def grow_extent(state: JointState, index: int, world_points: FloatArray) -> None:
    """Extend a line feature's observed extent by a newly observed segment (world frame)."""
    info = state.features[index]
    first = state.offset(index)
    rho, phi = state.x[first : first + 2].tolist()
    c, s = np.cos(phi), np.sin(phi)
    d = np.array([-s, c])
    pts = world_points if info.extent is None else np.concatenate([world_points, info.extent])
    t = pts @ d
    foot = np.array([rho * c, rho * s])
    info.extent = np.array([foot + t.min() * d, foot + t.max() * d])


def new_tentative_gate(config: Config) -> float:
    """D² outside which (of every tentative line) a sighting of none becomes a new one."""
    a = config.association
    wide = config.map.tentative_new_gate
    return chi2_threshold(a.new_feature_confidence if wide else a.confidence, 2)


def still_new(
    state: JointState, lines: LineObservations, new: list[int], config: Config
) -> list[int]:
    """The sightings of ``new`` outside every confirmed line's new-feature gate (and extent
    gate) now, after the scan's update: the association judged them before it
    (``map.recheck_new_after_update``; off: all of ``new``)."""
    confirmed = state.indices_of_kind(FeatureKind.LINE, confirmed=True)
    if not config.map.recheck_new_after_update or not new or confirmed.size == 0:
        return new
    rows = np.asarray(new)
    wide = chi2_threshold(config.association.new_feature_confidence, 2)
    compat = compatibility(
        state,
        FeatureKind.LINE,
        lines.lines[rows],
        lines.covariances[rows],
        feature_indices=confirmed,
        judged_below=wide,
        gate_at_current=config.ekf.gate_jacobians == "current",
    )
    max_gap = config.association.max_segment_gap_m
    if max_gap is not None:
        compat = gate_by_extent(compat, state, lines.endpoints[rows], max_gap, judged_below=wide)
    near: list[bool] = np.any(compat.d2 < wide, axis=1).tolist()
    return [i for i, n in zip(new, near, strict=True) if not n]


#: From this many pairs on, extents are grown in one batch (measured break-even: about 4).
_BATCH_FROM = 4


def grow_extents(state: JointState, lines: LineObservations, pairs: list[tuple[int, int]]) -> None:
    """Grow the extents of features j by observed segments i, for (i, j) in ``pairs``: what
    :func:`grow_extent` does pair by pair, in one batch (the same products, bit for bit)."""
    if not pairs:
        return
    rows = [i for i, _ in pairs]
    cols = [j for _, j in pairs]
    world = transform_points(state.pose, lines.endpoints[rows].reshape(-1, 2)).reshape(-1, 2, 2)
    if len(cols) < _BATCH_FROM or len(set(cols)) < len(cols):
        # Few pairs (a batch costs more), or a feature grown twice: in order, one at a time.
        for k, j in enumerate(cols):
            grow_extent(state, j, world[k])
        return
    rho, phi = state.feature_values(cols).T
    c, s = np.cos(phi), np.sin(phi)
    d = np.stack([-s, c], axis=1)  # (k, 2) directions
    t = np.matmul(world, d[:, :, None])[:, :, 0]  # (k, 2) positions of the segments' ends
    lo, hi = t.min(axis=1), t.max(axis=1)
    features = [state.features[j] for j in cols]
    has = [k for k, f in enumerate(features) if f.extent is not None]
    if has:
        extents = np.array([features[k].extent for k in has])  # (h, 2, 2)
        t_old = np.matmul(extents, d[has][:, :, None])[:, :, 0]
        lo[has] = np.minimum(lo[has], t_old.min(axis=1))
        hi[has] = np.maximum(hi[has], t_old.max(axis=1))
    foot = np.stack([rho * c, rho * s], axis=1)
    grown = np.stack([foot + lo[:, None] * d, foot + hi[:, None] * d], axis=1)  # (k, 2, 2)
    for f, extent in zip(features, grown, strict=True):
        f.extent = extent


class MapKeeper:
    """Augmentation, tentative lines and deletion over one run (keeps the landmark → feature
    table of known association and the ids deleted so far)."""

    def __init__(self, config: Config, observer: ObserverLimits, counts: AssociationCounts) -> None:
        self.config = config
        self.observer = observer
        self.counts = counts
        self._gate = chi2_threshold(config.association.confidence, 2)
        self._new_tentative_gate = new_tentative_gate(config)
        self.landmark_feature: dict[int, int] = {}  # known association: landmark id → feature id
        self.deleted: list[int] = []  # ids of the features deleted so far
        #: (observation, feature id) of the lines created or sighted while tentative since the
        #: last take_line_sightings (the updates of confirmed lines are the step's pairs).
        self.line_sightings: list[tuple[int, int]] = []

    def take_line_sightings(self) -> np.ndarray:
        """The line sightings kept by new_lines since the last call (m, 2), then forgets them."""
        out = np.array(self.line_sightings, dtype=int).reshape(-1, 2)
        self.line_sightings = []
        return out

    # -- augmentation -------------------------------------------------------------------------

    def augment_all(
        self,
        state: JointState,
        lines: LineObservations | None,
        points: PointObservations | None,
        step: int,
    ) -> list[int]:
        """The lab's augment stage: every observation becomes a new feature."""
        new_ids: list[int] = []
        if lines is not None and len(lines):
            new_ids += self.add_lines(state, lines, list(range(len(lines))), step)
        if points is not None and len(points):
            new_ids += self.add_points(state, points, list(range(len(points))), step)
        return new_ids

    def add_lines(
        self,
        state: JointState,
        lines: LineObservations,
        which: list[int],
        step: int,
        confirmed: bool = True,
    ) -> list[int]:
        if not which:
            return []
        truth = None if lines.truth_ids is None else [int(lines.truth_ids[i]) for i in which]
        if truth is not None and confirmed:
            self.counts.count_duplicates(truth, mapped_truth(state))
        ids = state.augment(
            lines.lines[which],
            lines.covariances[which],
            FeatureKind.LINE,
            step,
            None,
            truth,
            confirmed=confirmed,
        )
        grow_extents(
            state, lines, [(i, state.index_of(fid)) for fid, i in zip(ids, which, strict=True)]
        )
        return ids

    def add_points(
        self, state: JointState, points: PointObservations, which: list[int], step: int
    ) -> list[int]:
        """Augment point features; their truth id is the observation's id (when it has one)."""
        if not which:
            return []
        ids = None if points.ids is None else [int(points.ids[i]) for i in which]
        if ids is not None:
            self.counts.count_duplicates(
                ids, mapped_truth(state, FeatureKind.POINT, confirmed_only=False)
            )
        new = state.augment(
            points.measurements[which],
            points.covariances[which],
            FeatureKind.POINT,
            step,
            None,
            ids,
        )
        if ids is not None:
            for fid, lid in zip(new, ids, strict=True):
                if lid >= 0 and lid not in self.landmark_feature:
                    self.landmark_feature[lid] = fid
        return new

    # -- tentative lines ----------------------------------------------------------------------

    def new_lines(
        self, state: JointState, lines: LineObservations, new: list[int], step: int
    ) -> list[int]:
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
        min_obs, new = self.config.map.min_observations, still_new(state, lines, new, self.config)
        if min_obs <= 1:
            ids = self.add_lines(state, lines, new, step)
            self.line_sightings += zip(new, ids, strict=True)
            return ids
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
                gate_at_current=self.config.ekf.gate_jacobians == "current",
            )
            max_gap = self.config.association.max_segment_gap_m
            if max_gap is not None:
                compat = gate_by_extent(compat, state, lines.endpoints[rows], max_gap)
            assoc = nearest_neighbour(compat, self._gate, self._new_tentative_gate)
            confirming: list[tuple[int, int]] = []
            for r, col in assoc.pairs:
                j = int(compat.feature_indices[col])
                info = state.features[j]
                sightings = info.sighted(step)
                self.line_sightings.append((fresh[r], info.id))
                grow_extents(state, lines, [(fresh[r], j)])
                if sightings >= min_obs:
                    info.confirmed = True
                    confirmed_now.append(info.id)
                    confirming.append((r, col))
            # The confirming sighting is the feature's first update (the earlier ones only
            # counted): a second, small batch after the scan's main update.
            confirm_with_pairs(state, [(compat, confirming)], self.config)
            fresh = [fresh[r] for r in assoc.new]
        ids = self.add_lines(state, lines, fresh, step, confirmed=False)
        self.line_sightings += zip(fresh, ids, strict=True)
        return confirmed_now

    def drop_stale_tentatives(self, state: JointState, step: int) -> None:
        """Tentative features unseen for their kind's timeout leave x and P (lines:
        ``map.tentative_timeout_steps``; points: ``points.tentative_timeout_steps``, default
        the same). Run last in a step: removal renumbers the features the step referred to."""
        timeout = self.config.map.tentative_timeout_steps
        point_timeout = self.config.points.tentative_timeout_steps or timeout
        stale = [
            i
            for i, f in enumerate(state.features)
            if not f.confirmed
            and step - f.last_seen_step
            >= (point_timeout if f.kind == FeatureKind.POINT else timeout)
        ]
        state.remove(stale)

    # -- tentative points (points without ids) --------------------------------------------------

    def new_points(
        self,
        state: JointState,
        points: PointObservations,
        new: list[int],
        step: int,
        groups: np.ndarray | None = None,
        tracks: SightingTracks | None = None,
    ) -> list[int]:
        """Sightings outside every confirmed point's new-landmark gate: new points, tentative
        while ``points.min_observations`` > 1 (the counterpart of ``new_lines``).

        Each is compared with the tentative points: inside the pairing gate of one, it counts a
        sighting of it (the k-th confirms it, with this sighting as its first update); inside
        only the new-landmark gate, it is ambiguous and dropped; otherwise it is augmented as a
        new tentative point. The scans of a released window go in order, so a landmark seen in
        several of them becomes one tentative point seen several times. Known ids: confirmed
        at once, as before. ``tracks``: sighting tracks (sight_tentative_points).
        """
        min_obs = self.config.points.min_observations
        if min_obs <= 1 or (self.config.association.known and points.ids is not None):
            return self.add_points(state, points, new, step)
        labels = np.zeros(len(points), dtype=int) if groups is None else np.asarray(groups)
        confirmed_now: list[int] = []
        for g in sorted({int(labels[i]) for i in new}):
            rows = [i for i in new if int(labels[i]) == g]
            confirmed_now += sight_tentative_points(
                state, points, rows, step, self.config, self.counts, tracks
            )
        return confirmed_now

    # -- deletion -----------------------------------------------------------------------------

    def delete_unseen(
        self,
        state: JointState,
        step: int,
        scan: ScanRecord | None,
        line_assoc: AssociationItem | None,
        point_assoc: AssociationItem | None,
    ) -> list[int]:
        """Count a miss for every feature predicted in view but not observed; delete those
        with ``map.max_misses`` misses in a row (their rows and columns leave x and P).

        Only kinds observed at this step are judged (a points-only record says nothing about
        lines). Conservative: a feature within the wide new-feature gate of any observation
        may have been seen (ambiguous) and is not missed.
        """
        max_misses = self.config.map.max_misses
        assert max_misses is not None
        wide = chi2_threshold(self.config.association.new_feature_confidence, 2)
        keep_after = self.config.map.keep_unseen_after_steps
        judged_since = -1 if keep_after is None else step - keep_after
        drop: list[int] = []
        for item, kind in ((line_assoc, FeatureKind.LINE), (point_assoc, FeatureKind.POINT)):
            if item is None:
                continue
            assoc, compat = item
            paired = {int(compat.feature_indices[c]) for _, c in assoc.pairs}
            near = np.zeros(compat.shape[1], dtype=bool)
            if compat.shape[0]:
                near = np.asarray((compat.d2 < wide).any(axis=0), dtype=bool)
            features, near_list = state.features, near.tolist()
            candidates = [
                j
                for c, j in enumerate(compat.feature_indices.tolist())
                if j not in paired
                and not near_list[c]
                and features[j].created_step < step
                and features[j].last_seen_step > judged_since
            ]
            if not candidates:
                continue
            visible = self._in_view(state, kind, candidates, scan)
            for j, vis in zip(candidates, visible, strict=True):
                if vis and state.features[j].missed() >= max_misses:
                    drop.append(j)
        if not drop:
            return []
        ids = [state.features[j].id for j in drop]
        state.remove(drop)
        for lid, fid in list(self.landmark_feature.items()):
            if fid in ids:
                del self.landmark_feature[lid]
        self.deleted += ids
        return ids

    def _in_view(
        self, state: JointState, kind: FeatureKind, indices: list[int], scan: ScanRecord | None
    ) -> list[bool]:
        if kind == FeatureKind.POINT:
            return points_in_view(state.pose, state.feature_values(indices), scan, self.config.map)
        return lines_in_view(
            state.pose,
            [state.features[j].extent for j in indices],
            scan,
            self.config.map,
            observer_min_length_m=self.observer.min_length_m,
            observer_min_points=self.observer.min_points,
            max_valid_range_m=self.config.extraction.max_valid_range_m,
        )


def sight_tentative_points(
    state: JointState,
    points: PointObservations,
    rows: list[int],
    step: int,
    config: Config,
    counts: AssociationCounts,
    tracks: SightingTracks | None = None,
) -> list[int]:
    """Sightings ``rows`` against the tentative points (MapKeeper.new_points); the ids of the
    points they confirm. With sighting tracks (``tracks.bound``: the feature each sighting's
    track is bound to), a sighting counts only for its own track's point
    (decide_tracked_tentatives) and the track is bound to the point it began."""
    bound = None if tracks is None else tracks.bound
    min_obs = config.points.min_observations
    gates = PointGates.from_config(config)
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
        if bound is not None:
            assert tracks is not None
            live = tracks.live_features()
            assoc = decide_tracked_tentatives(compat, gates, bound[sel], state, live)
        else:
            assoc = decide_tentative_sightings(compat, gates)
        confirming: list[tuple[int, int]] = []
        for r, col in assoc.pairs:
            info = state.features[int(compat.feature_indices[col])]
            if info.sighted(step) < min_obs and gates.refine_tentatives:
                refine_tentative(state, compat, r, col)
            if info.observed >= min_obs:
                # A duplicate when a confirmed point already stands for its landmark.
                counts.count_duplicates([info.truth_id], mapped_truth(state, FeatureKind.POINT))
                info.confirmed = True
                confirmed_now.append(info.id)
                confirming.append((r, col))
        confirm_with_pairs(state, [(compat, confirming)], config)
        fresh = [rows[r] for r in assoc.new]
    if fresh:
        ids = None if points.ids is None else [int(points.ids[i]) for i in fresh]
        added = state.augment(
            points.measurements[fresh],
            points.covariances[fresh],
            FeatureKind.POINT,
            step,
            None,
            ids,
            confirmed=False,
        )
        if tracks is not None:
            for row, feature_id in zip(fresh, added, strict=True):
                tracks.bind(row, feature_id)
    return confirmed_now
