"""Short-term tracks of point sightings in the sensor frame (issue 14, ``points.track_sightings``).

A single sighting of one of two tubes 0.18 m apart at 3–4 m (σ_r 0.13–0.17 m) cannot say which
tube it is, but two consecutive sightings of one landmark are strongly correlated (MRCLAM
against Vicon: range residuals ρ 0.97 at 0.15 s, bearing 0.64), so the *difference* between
them is small: √(2(1 − ρ)) σ, 0.25 σ in range. Each sighting is therefore linked to the last
sighting of a track, carried into the current robot frame with the odometry in between, inside a
tight gate: the same landmark seen again. This is track-before-initialize / delayed
initialization (Bailey 2002's and Guivant & Nebot's tentative landmarks in Victoria Park;
Lemaire et al. 2007 delayed initialization), with the track doing what a single sighting cannot:

- a tentative point is started by a track and counts only the sightings of its own track (a
  neighbour's sightings cannot confirm it); a tentative point whose track ends before it is
  confirmed leaves the state;
- a sighting whose track is bound to a confirmed point may pair only with that point (JCBB
  still checks it jointly), so a lone sighting of it is decided by its track, not dropped as
  indistinguishable from the neighbour;
- a sighting of an unbound track that a mapped neighbour explains too is neither paired nor
  added (``points.track_unbound_rival_confidence``).

Links are made nearest first, each track and sighting at most once; tracks that one sighting
fits together are merged (bound to different features, the merged track is bound to none).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import compound
from lineslam.records import PointObservations
from lineslam.slam.associate import Association, Compatibility, chi2_threshold
from lineslam.slam.point_association import carry_sightings, remove_features

if TYPE_CHECKING:
    from lineslam.config import PointsConfig
    from lineslam.slam.state import JointState


@dataclass
class _Track:
    z: FloatArray  # (2,) last sighting (range, bearing) in the frame it was taken
    r: FloatArray  # (2, 2) its covariance
    stamp: float
    feature: int = -1  # the feature its sightings are of, −1: none yet
    delta: FloatArray = field(default_factory=lambda: np.zeros(3))  # that frame → now
    covariance: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))


def link_terms(
    tracks_z: FloatArray,
    tracks_q: list[FloatArray],
    z: FloatArray,
    r: FloatArray,
    rho: tuple[FloatArray, FloatArray],
) -> tuple[FloatArray, FloatArray]:
    """Innovation (m, t, 2) and its covariance (m, t, 2, 2) between each sighting and each
    track's last sighting carried into this frame. ``tracks_q`` (t × (2, 2)): the carried
    odometry's covariance in range-bearing; ``rho`` (t,) range and bearing correlation of the
    two sightings' errors: the difference of two sightings with variance σ² each and
    correlation ρ has variance 2σ²(1 − ρ)."""
    m, t = len(z), len(tracks_z)
    nu = np.empty((m, t, 2))
    s = np.empty((m, t, 2, 2))
    for j in range(t):
        nu[:, j] = z - tracks_z[j]
        nu[:, j, 1] = (nu[:, j, 1] + np.pi) % (2 * np.pi) - np.pi
        for i in range(m):
            s[i, j] = tracks_q[j]
            s[i, j, 0, 0] += 2.0 * r[i, 0, 0] * (1.0 - rho[0][j])
            s[i, j, 1, 1] += 2.0 * r[i, 1, 1] * (1.0 - rho[1][j])
    return nu, s


def _distances(nu: FloatArray, s: FloatArray) -> FloatArray:
    return np.einsum("...i,...i->...", nu, np.linalg.solve(s, nu[..., None])[..., 0])


def link_distances(
    tracks_z: FloatArray,
    tracks_q: list[FloatArray],
    z: FloatArray,
    r: FloatArray,
    rho: tuple[FloatArray, FloatArray],
) -> FloatArray:
    """Squared Mahalanobis distance (m, t) of ``link_terms``."""
    return np.asarray(_distances(*link_terms(tracks_z, tracks_q, z, r, rho)))


def common_turn_distances(
    nu: FloatArray, s: FloatArray, heading_var: FloatArray, confidence: float
) -> FloatArray:
    """The distances with the links that are not jointly compatible set to ∞ (a JCBB over
    links, greedy from the nearest). The odometry's heading error is common to every track:
    the bearing innovations of two links correlate by the heading variance both tracks carry
    (min of the two, the increments they share). While the robot turns, the carried heading
    σ (1–3°) is as large as the bearing between two tubes; a second landmark seen in the same
    scan then tells which of them a sighting continues. ``heading_var`` (t,): each track's
    carried heading variance."""
    d2 = np.asarray(_distances(nu, s))
    gate = chi2_threshold(confidence, 2)
    rows, cols = np.nonzero(d2 < gate)
    accepted: list[tuple[int, int]] = []
    for k in np.argsort(d2[rows, cols], kind="stable"):
        i, j = int(rows[k]), int(cols[k])
        if any(i == a or j == b for a, b in accepted):
            continue
        trial = [*accepted, (i, j)]
        if joint_link_distance(nu, s, heading_var, trial) < chi2_threshold(
            confidence, 2 * len(trial)
        ):
            accepted = trial
        else:
            d2[i, j] = np.inf
    return d2


def joint_link_distance(
    nu: FloatArray, s: FloatArray, heading_var: FloatArray, links: list[tuple[int, int]]
) -> float:
    """Joint squared Mahalanobis distance of a set of links (sighting, track) with the common
    heading error's cross terms between their bearings."""
    k = len(links)
    v = np.concatenate([nu[i, j] for i, j in links])
    cov = np.zeros((2 * k, 2 * k))
    for a, (i, j) in enumerate(links):
        cov[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = s[i, j]
        for b, (_, jb) in enumerate(links):
            if b != a:
                cov[2 * a + 1, 2 * b + 1] = min(float(heading_var[j]), float(heading_var[jb]))
    return float(v @ np.linalg.solve(cov, v))


def nearest_links(d2: FloatArray, gate: float) -> tuple[dict[int, int], dict[int, list[int]]]:
    """sighting → track by smallest distance first, each at most once, inside ``gate``; and,
    per linked sighting, the other unlinked tracks it also fits (tracks it cannot be told
    apart from: merged into its own, so that they do not multiply)."""
    links: dict[int, int] = {}
    used: set[int] = set()
    rows, cols = np.nonzero(d2 < gate)
    for k in np.argsort(d2[rows, cols], kind="stable"):
        i, j = int(rows[k]), int(cols[k])
        if i not in links and j not in used:
            links[i] = j
            used.add(j)
    merged: dict[int, list[int]] = {}
    for i, j in links.items():
        others = [int(c) for c in np.flatnonzero(d2[i] < gate) if c != j and c not in used]
        if others:
            merged[i] = others
            used.update(others)
    return links, merged


class SightingTracks:
    """The open tracks; ``link`` each scan's sightings, then ``bind`` them to features."""

    def __init__(self, config: PointsConfig) -> None:
        self.enabled = config.track_sightings
        self.confidence = config.track_confidence
        self.gate = chi2_threshold(config.track_confidence, 2)
        self.max_gap = config.track_max_gap_s
        self.rho0 = (config.track_range_correlation, config.track_bearing_correlation)
        self.tau = config.track_correlation_time_s
        self.common_turn = config.track_common_turn
        limit = config.track_max_carried_bearing_sigma_deg
        self.max_carried_bearing_var = np.inf if limit is None else np.radians(limit) ** 2
        self._tracks: list[_Track] = []
        self._rows: list[int] = []  # the track of each sighting of the scan being decided
        #: The feature each of those sightings' track is bound to (−1: none); None: untracked.
        self.bound: np.ndarray | None = None

    def move(self, u: FloatArray, q: FloatArray) -> None:
        """The robot moved by u (covariance q) since the last step."""
        for track in self._tracks:
            track.delta, j1, j2 = compound(track.delta, u)
            track.covariance = j1 @ track.covariance @ j1.T + j2 @ q @ j2.T

    def live_features(self) -> set[int]:
        return {t.feature for t in self._tracks if t.feature >= 0}

    def link(
        self, points: PointObservations | None, groups: np.ndarray | None, state: JointState
    ) -> SightingTracks:
        """Link this scan's sightings to tracks and set ``bound``: the feature each one's
        track is bound to (m,), −1 for none; None when tracking is off, nothing is decided, or
        the sightings are a released window of several scans (not linked).
        Tentative points whose track ended leave the state."""
        self._rows, self.bound = [], None
        if not self.enabled or points is None:
            return self
        if groups is not None:  # a released window: its scans are not linked (tracks age)
            return self
        stamp = points.stamp
        ended = [t for t in self._tracks if stamp - t.stamp > self.max_gap]
        self._tracks = [t for t in self._tracks if stamp - t.stamp <= self.max_gap]
        self._drop_tentatives(state, [t.feature for t in ended])
        z, r = np.asarray(points.measurements), np.asarray(points.covariances)
        links: dict[int, int] = {}
        if self._tracks and len(z):
            carried_z, carried_q = [], []
            for t in self._tracks:
                cz, cq = carry_sightings(t.z, np.zeros((1, 2, 2)), t.delta, t.covariance)
                carried_z.append(cz[0])
                carried_q.append(cq[0])
            dt = np.array([stamp - t.stamp for t in self._tracks])
            decay = np.exp(-dt / self.tau)
            rho = (self.rho0[0] * decay, self.rho0[1] * decay)
            nu, s = link_terms(np.array(carried_z), carried_q, z, r, rho)
            if self.common_turn:
                heading = np.array([t.covariance[2, 2] for t in self._tracks])
                d2 = common_turn_distances(nu, s, heading, self.confidence)
            else:
                d2 = np.asarray(_distances(nu, s))
            d2[:, [q[1, 1] > self.max_carried_bearing_var for q in carried_q]] = np.inf
            links, merged = nearest_links(d2, self.gate)
            self._merge(links, merged)
        for i in range(len(z)):
            if i in links:
                track = self._tracks[links[i]]
                track.z, track.r, track.stamp = z[i].copy(), r[i].copy(), stamp
                track.delta, track.covariance = np.zeros(3), np.zeros((3, 3))
                self._rows.append(links[i])
            else:
                self._tracks.append(_Track(z[i].copy(), r[i].copy(), stamp))
                self._rows.append(len(self._tracks) - 1)
        present = {f.id for f in state.features}
        self.bound = np.array(
            [
                self._tracks[k].feature if self._tracks[k].feature in present else -1
                for k in self._rows
            ],
            dtype=int,
        )
        return self

    def _merge(self, links: dict[int, int], merged: dict[int, list[int]]) -> None:
        """Tracks one sighting fits together become one; bound to different features, the
        result is bound to none (which of them it follows cannot be told). Renumbers
        ``links``."""
        gone = {j for others in merged.values() for j in others}
        for i, others in merged.items():
            track = self._tracks[links[i]]
            if any(self._tracks[j].feature != track.feature for j in others):
                track.feature = -1
        if not gone:
            return
        keep = [j for j in range(len(self._tracks)) if j not in gone]
        where = {j: k for k, j in enumerate(keep)}
        self._tracks = [self._tracks[j] for j in keep]
        for i in links:
            links[i] = where[links[i]]

    def bind(self, row: int, feature_id: int) -> None:
        """Sighting ``row`` of the current scan is of feature ``feature_id``."""
        if self._rows:
            self._tracks[self._rows[row]].feature = int(feature_id)

    def bind_pairs(self, state: JointState, item: tuple[Association, Compatibility] | None) -> None:
        """Bind the tracks of this scan's paired sightings to the points they paired with."""
        if item is None or not self._rows:
            return
        assoc, compat = item
        for i, c in assoc.pairs:
            self.bind(i, state.features[int(compat.feature_indices[c])].id)

    def _drop_tentatives(self, state: JointState, feature_ids: list[int]) -> None:
        still = self.live_features()
        tentative = {
            f.id for f in state.features if f.kind == FeatureKind.POINT and not f.confirmed
        }
        remove_features(state, [f for f in feature_ids if f in tentative and f not in still])


def columns_of(state: JointState, feature_indices: np.ndarray) -> dict[int, int]:
    """feature id → column of a compatibility matrix over these state indices."""
    return {state.features[int(k)].id: c for c, k in enumerate(feature_indices)}
