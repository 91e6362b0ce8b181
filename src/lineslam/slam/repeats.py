"""Repeated sightings of a wall: the wall model error is correlated from one scan to the next.

A line re-observed at consecutive steps is seen on nearly the same stretch of the same wall,
so the part of its error that is the wall's (``association.line_sigma_*``, the
:func:`~lineslam.slam.step.segment_model_error`: bumps, a slight curve, a door frame) comes
back at the next scan instead of being drawn afresh; only the fit's own (beam) noise is new.
Fed as independent sightings, a corridor's walls seen step after step make the filter
overconfident in them and in the pose (issue 11: the Infinite Corridor holds its heading at
σθ ≈ 1° while 7° off). Measured against the reference poses, one line's φ errors at
consecutive sightings correlate by ρ ≈ 0.25–0.45 (IC) and 0.4–0.6 (CSAIL) on segments ≥ 1 m,
whose error is mostly the model's; the reference's own heading error shared by all lines of a
scan (its correlation with another line of the next scan) accounts for only 0–0.18 of it, and
at two steps the correlation is about ρ² (an AR(1) process).

For N sightings of one quantity whose errors form an AR(1) sequence of correlation ρ, the
information is (2 + (N − 2)(1 − ρ)) / ((1 + ρ) σ²). Giving the first sighting of a run its
variance σ² and every following one σ² (1 + ρ) / (1 − ρ) adds up to exactly that, so a
sighting of a line that was also updated at the previous step gets its model-error
covariance scaled by (1 + ρ) / (1 − ρ) (``association.line_repeat_correlation`` ρ; 0: off);
a sighting after a gap, or a new line's, keeps it. The inflation is for the update only:
the gate still judges each sighting by its own (marginal) error.

Point landmarks (:class:`PointRepeats`, ``points.repeat_*``): a sighting's range and bearing
errors persist for seconds (MRCLAM's camera), so the correlation with the point's previous
sighting decays with the time between them, ρ = ρ₀ exp(−Δt / τ) (a continuous AR(1)), one ρ
for the range and one for the bearing; the R of the pairing is scaled component-wise.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lineslam.arrays import FloatArray
from lineslam.config import Config, PointsConfig
from lineslam.features.base import FeatureKind
from lineslam.records import LineObservations
from lineslam.slam.associate import Association, Compatibility
from lineslam.slam.state import JointState

AssociationItem = tuple[Association, Compatibility]


def repeat_inflation(correlation: float) -> float:
    """(1 + ρ) / (1 − ρ): the variance scale of a sighting that follows a correlated one."""
    return (1.0 + correlation) / (1.0 - correlation)


def repeat_correlation(config: Config, moved: float) -> float:
    """ρ between this sighting and the previous step's, after the robot moved ``moved`` m:
    ``line_repeat_correlation``, decaying as exp(−moved / ``line_repeat_length_m``) when that
    length is set (the robot sees another stretch of the wall)."""
    cfg = config.association
    if cfg.line_repeat_length_m is None:
        return cfg.line_repeat_correlation
    return cfg.line_repeat_correlation * float(np.exp(-moved / cfg.line_repeat_length_m))


def repeated_pairs(
    state: JointState, assoc: Association, compat: Compatibility, step: int
) -> list[int]:
    """Positions in ``assoc.pairs`` of the pairs whose line was updated at the previous step."""
    return [
        k
        for k, (_, c) in enumerate(assoc.pairs)
        if state.features[int(compat.feature_indices[c])].last_seen_step == step - 1
    ]


def inflate_repeated_sightings(
    state: JointState,
    item: AssociationItem | None,
    lines: LineObservations | None,
    model_error: FloatArray | None,
    step: int,
    config: Config,
    moved: float = 0.0,
) -> AssociationItem | None:
    """``item`` with the observation covariance of each pair whose line was updated at the
    previous step raised by ((1 + ρ) / (1 − ρ) − 1) × its wall model error ``model_error``
    ((k, 2, 2), in the observation's own sign; aligned here like the covariance). Unchanged
    (the same object) when ρ is 0 or no pair repeats."""
    rho = repeat_correlation(config, moved)
    if rho == 0.0 or item is None or lines is None or model_error is None:
        return item
    assoc, compat = item
    which = repeated_pairs(state, assoc, compat, step)
    if not which:
        return item
    rows = np.array([assoc.pairs[k][0] for k in which], dtype=np.intp)
    at = compat.slots(np.array([assoc.pairs[k][1] for k in which], dtype=np.intp))
    extra = (repeat_inflation(rho) - 1.0) * model_error[rows]
    # The aligned covariance is D R D, D = diag(±1, 1): the sign of its cross term says D.
    aligned = compat.observation_covariances[rows, at]
    flipped = aligned[:, 0, 1] * lines.covariances[rows, 0, 1] < 0.0
    extra[flipped, 0, 1] *= -1.0
    extra[flipped, 1, 0] *= -1.0
    r = compat.observation_covariances.copy()
    r[rows, at] = aligned + extra
    return assoc, replace(compat, observation_covariances=r)


class PointRepeats:
    """When each point last took a sighting into the state, and the inflation of the next.

    The clock learns lazily: each call first stamps the points seen at the previous call's
    step (``last_seen_step``: updated, initialized, or sighted while tentative), so the Slam
    needs one call per step."""

    def __init__(self, points: PointsConfig) -> None:
        self.range = (points.repeat_range_correlation, points.repeat_range_time_s)
        self.bearing = (points.repeat_bearing_correlation, points.repeat_bearing_time_s)
        self.enabled = self.range[0] > 0.0 or self.bearing[0] > 0.0
        self.within_window = points.repeat_within_window
        self._last: dict[int, float] = {}
        self._previous: tuple[int, float] | None = None

    def variance_scales(self, elapsed: FloatArray) -> FloatArray:
        """(k, 2) variance scales of range and bearing for sightings ``elapsed`` s after the
        point's previous one."""
        out = np.ones((len(elapsed), 2))
        for column, (rho0, tau) in enumerate((self.range, self.bearing)):
            rho = rho0 * np.exp(-np.asarray(elapsed, dtype=float) / tau)
            out[:, column] = repeat_inflation_array(rho)
        return out

    def _learn(self, state: JointState) -> None:
        if self._previous is None:
            return
        step, stamp = self._previous
        for f in state.features:
            if f.kind == FeatureKind.POINT and f.last_seen_step == step:
                self._last[f.id] = stamp
        if len(self._last) > 2 * len(state.features) + 16:
            alive = {f.id for f in state.features}
            self._last = {k: v for k, v in self._last.items() if k in alive}

    def last_sighting(self, feature_id: int) -> float | None:
        """The stamp of the point's previous sighting (paired, or blended: :meth:`note`)."""
        return self._last.get(feature_id)

    def note(self, feature_ids: list[int], stamp: float) -> None:
        """These points were sighted at ``stamp`` without a pairing (an ambiguous sighting
        blended over them, slam/ambiguous_sightings.py): their next sightings repeat it."""
        for feature_id in feature_ids:
            self._last[feature_id] = stamp

    def inflate(
        self,
        state: JointState,
        item: AssociationItem | None,
        step: int,
        stamp: float,
        sighting_stamps: FloatArray | None = None,
    ) -> AssociationItem | None:
        """``item`` with each pair's R scaled for its point's previous sighting (unchanged, the
        same object, when off or when no pair's point was seen before). ``sighting_stamps``
        (m,): each sighting's own scan stamp, for a released window (with
        ``points.repeat_within_window``; else every sighting is taken at ``stamp``)."""
        if not self.enabled:
            return item
        self._learn(state)
        self._previous = (step, stamp)
        if item is None:
            return item
        assoc, compat = item
        ids = [state.features[int(compat.feature_indices[c])].id for _, c in assoc.pairs]
        if self.within_window and sighting_stamps is not None:
            which, elapsed = self._window_elapsed(assoc, ids, np.asarray(sighting_stamps))
        else:
            which, elapsed = [], []
            for k, feature in enumerate(ids):
                last = self._last.get(feature)
                if last is not None and stamp > last:
                    which.append(k)
                    elapsed.append(stamp - last)
        if not which:
            return item
        rows = np.array([assoc.pairs[k][0] for k in which], dtype=np.intp)
        at = compat.slots(np.array([assoc.pairs[k][1] for k in which], dtype=np.intp))
        d = np.sqrt(self.variance_scales(np.array(elapsed)))
        r = compat.observation_covariances.copy()
        r[rows, at] *= d[:, :, None] * d[:, None, :]  # D R D: the correlation is kept
        return assoc, replace(compat, observation_covariances=r)

    def _window_elapsed(
        self, assoc: Association, ids: list[int], stamps: FloatArray
    ) -> tuple[list[int], list[float]]:
        """(positions in ``assoc.pairs``, Δt) of the window's pairs that repeat a sighting:
        taken in the order of their scans, a point's sighting follows its previous one in the
        window, or before the window."""
        last = dict(self._last)
        which, elapsed = [], []
        order = sorted(range(len(ids)), key=lambda k: float(stamps[assoc.pairs[k][0]]))
        for k in order:
            when = float(stamps[assoc.pairs[k][0]])
            before = last.get(ids[k])
            if before is not None and when > before:
                which.append(k)
                elapsed.append(when - before)
            last[ids[k]] = when
        return which, elapsed


def repeat_inflation_array(correlation: FloatArray) -> FloatArray:
    """:func:`repeat_inflation` element-wise."""
    rho = np.asarray(correlation, dtype=float)
    return (1.0 + rho) / (1.0 - rho)
