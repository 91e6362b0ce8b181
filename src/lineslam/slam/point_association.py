"""Point landmarks without ids: the point-only association path of the filter.

Nearest neighbour judges each sighting alone. Where landmarks stand closer together than the
robot's uncertainty (MRCLAM's clusters of tubes 0.18 m apart, Victoria Park's trees after a long
loop) it pairs with the wrong neighbour, and a sighting that passes no gate becomes a duplicate
of a landmark already mapped. What this module adds, for points only (lines keep their path):

- **Joint compatibility** (Neira & Tardós 2001, JCBB) over all the sightings decided together:
  the hypothesis must be consistent with one robot pose, which individually plausible but
  mutually inconsistent pairings are not.
- **A window of held scans** for scans that see only one or two landmarks (a delayed decision,
  in the spirit of Bailey's batch validation over several frames in Victoria Park): up to
  ``points.window_scans`` consecutive scans are held, their sightings carried into the newest
  robot frame with the odometry in between (its covariance added to theirs), and decided
  jointly as one scan. Sightings from different scans may pair with the same landmark.
- **A separate, wider gate for new landmarks**: an unpaired sighting is new only when it is
  outside the ``new_landmark_confidence`` gate of every point, confirmed or tentative;
  otherwise it is ambiguous and neither paired nor added.
- **Lone pairings** (a scan's hypothesis of one pairing) are made only when they can be told
  apart: not under a heading σ above ``points.lone_pairing_max_bearing_sigma_deg``, and not
  when another confirmed point is inside the ``points.lone_pairing_rival_confidence`` gate.
- **Tentative points** (``points.min_observations``), as Guivant & Nebot's tentative landmark
  list: in x and P from the first sighting, out of association and the map until confirmed.
  With ``points.refine_tentatives`` every sighting of a tentative point refines it by a
  Schmidt (consider) update that leaves the robot and the map alone (``consider_update`` in
  slam/state.py), so later sightings are gated against the fitted point rather than its first
  sighting, and only sightings that fit one tentative point alone count (a delayed, batch
  initialization in the spirit of Bailey's and of Lemaire et al.'s delayed initialization).
- **Contested points** (``points.split_contested``): a confirmed point that two sightings of
  one scan fit, each inside its pairing gate and no other point's, stands between two
  landmarks (the mates of a cluster seen one at a time): it leaves the map and both sightings
  become confirmed points, initialized from the scan that sees the cluster's members together.
- **Re-localization after a gap** (``points.relocalize_*``): while the heading σ is large,
  scans are held a fixed number at a time and decided jointly (multi-scan JCBB); the
  hypothesis is applied only when unique (the best hypothesis disjoint from it has clearly
  fewer pairings) and, with few landmarks, only when the pose correction it implies turns the
  robot little (``relocalize_max_turn_deg``, or a fraction of the heading σ when larger: a lost
  robot's true correction grows with its σ); otherwise nothing is paired (cf. Neira &
  Tardós 2001 on the risk of one scan's hypothesis when the robot is lost, Bailey 2002 on
  batch validation). With ``points.relocalize_unpaired_cost`` the window's hypotheses are
  ranked by joint D² + c × unpaired sightings (a new-landmark charge) instead of by their
  pairings first, so a row of evenly spaced landmarks whose far end is not mapped is not
  paired shifted by one place merely because the shift pairs one sighting more.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import compound
from lineslam.records import PointObservations
from lineslam.slam.associate import (
    Association,
    Compatibility,
    JcbbSearch,
    chi2_threshold,
    jcbb_search,
    nearest_neighbour,
)
from lineslam.slam.state import JointState, consider_update, constrain_features

if TYPE_CHECKING:
    from lineslam.config import Config


def _radians_or_none(degrees: float | None) -> float | None:
    """An optional setting in degrees, in radians (None stays None: the setting is off)."""
    return None if degrees is None else float(np.radians(degrees))


@dataclass(frozen=True)
class PointGates:
    """The point path's association settings, resolved against the ``association`` section."""

    method: str
    confidence: float
    new_confidence: float
    max_nodes: int
    unique: bool = False
    unique_margin: float | None = None
    break_ties: bool = False
    same_scan_exclusion: bool = False
    refine_tentatives: bool = False
    lone_max_bearing_sigma: float | None = None  # radians
    lone_rival_confidence: float | None = None
    split_contested: bool = False
    split_contested_constraint: bool = False
    relocalize_heading_sigma: float | None = None  # radians
    relocalize_margin: int = 2
    relocalize_min_landmarks: int = 1
    relocalize_max_turn: float | None = None  # radians
    relocalize_turn_sigma_fraction: float | None = None
    relocalize_unpaired_cost: float | None = None
    track_rival_confidence: float | None = None
    track_yield_to_nearer: bool = False

    @property
    def pair(self) -> float:
        """χ²(2) threshold of a pairing."""
        return chi2_threshold(self.confidence, 2)

    @property
    def new(self) -> float:
        """χ²(2) threshold outside which a sighting may become a new landmark."""
        return chi2_threshold(self.new_confidence, 2)

    @classmethod
    def from_config(cls, config: Config) -> PointGates:
        a, p = config.association, config.points
        return cls(
            method=a.method if p.method is None else p.method,
            confidence=a.confidence if p.confidence is None else p.confidence,
            new_confidence=(
                a.new_feature_confidence
                if p.new_landmark_confidence is None
                else p.new_landmark_confidence
            ),
            max_nodes=a.jcbb_max_nodes,
            unique=p.unique_pairings,
            unique_margin=p.unique_pairings_margin,
            break_ties=p.break_ties,
            same_scan_exclusion=p.same_scan_exclusion,
            refine_tentatives=p.refine_tentatives,
            lone_max_bearing_sigma=_radians_or_none(p.lone_pairing_max_bearing_sigma_deg),
            lone_rival_confidence=p.lone_pairing_rival_confidence,
            split_contested=p.split_contested,
            split_contested_constraint=p.split_contested_constraint,
            relocalize_heading_sigma=_radians_or_none(p.relocalize_heading_sigma_deg),
            relocalize_margin=p.relocalize_margin,
            relocalize_min_landmarks=p.relocalize_min_landmarks,
            relocalize_max_turn=_radians_or_none(p.relocalize_max_turn_deg),
            relocalize_turn_sigma_fraction=p.relocalize_max_turn_sigma_fraction,
            relocalize_unpaired_cost=p.relocalize_unpaired_cost,
            track_rival_confidence=p.track_unbound_rival_confidence,
            track_yield_to_nearer=p.track_yield_to_nearer,
        )

    def relocalizing(self, state: JointState) -> bool:
        """Whether the robot's heading is too uncertain to decide scan by scan."""
        limit = self.relocalize_heading_sigma
        return limit is not None and float(state.pose_covariance[2, 2]) > limit**2


def associate_points(
    compat: Compatibility,
    state: JointState,
    gates: PointGates,
    groups: np.ndarray | None = None,
    bound: np.ndarray | None = None,
) -> Association:
    """Pair sightings with confirmed points (NN or JCBB); the rest are new or ambiguous.

    ``groups`` (m,) labels each sighting with the scan it came from (a released window): two
    sightings of one scan never pair with the same landmark, sightings of different scans may.
    Unpaired sightings are new only outside ``gates.new`` of every candidate point (with
    ``gates.same_scan_exclusion``: that no other sighting of the same scan paired with).
    ``gates.break_ties``: JCBB explores ties and takes the smallest joint D² among them.

    ``gates.unique``: keep only the pairings that every best hypothesis shares (JCBB: all
    jointly compatible hypotheses with the most pairings; NN: the sighting's only feature in
    the pairing gate). A sighting that two landmarks explain equally well is ambiguous, not a
    coin toss: MRCLAM's tubes 0.18 m apart in rows of three, seen one or two at a time, are
    the case.

    ``bound`` (m,): the feature id each sighting's track is bound to (slam/sighting_tracks.py),
    −1 for none; a bound sighting may pair only with its feature (tentative: with none here,
    it goes to the tentative points as new).
    """
    m, n = compat.shape
    if m == 0 or n == 0:
        return nearest_neighbour(compat, gates.pair, gates.new)
    if gates.relocalizing(state):
        return _relocalization(compat, state, gates, groups)
    if bound is not None:
        masked, to_tentative = track_masked(compat, state, bound, gates.track_yield_to_nearer)
        assoc = associate_points(masked, state, gates, groups)
        pairs = _without_unbound_rivals(compat, assoc.pairs, bound, gates)
        result = _with_new_and_ambiguous(
            compat, pairs, gates.new, groups, gates.same_scan_exclusion
        )
        result.ambiguous = [i for i in result.ambiguous if i not in to_tentative]
        result.new = sorted(set(result.new) | (set(to_tentative) - {i for i, _ in pairs}))
        return result
    if gates.method == "jcbb":
        # With ties explored, of hypotheses with equally many pairings the one with the
        # smallest joint D² wins, not the first found (which pairs the first sighting listed).
        search = jcbb_search(
            compat,
            state,
            gates.confidence,
            gates.max_nodes,
            groups=groups,
            keep_ties=gates.break_ties or gates.unique,
        )
        if not search.exhausted:
            pairs = (
                unambiguous_pairings(search, gates.unique_margin)
                if gates.unique
                else list(search.pairs)
            )
            pairs = _without_lone_wide_pairing(compat, pairs, gates)
            return _with_new_and_ambiguous(
                compat, pairs, gates.new, groups, gates.same_scan_exclusion
            )
    pairs = _grouped_nearest_neighbour(compat, gates, groups)
    if gates.unique:
        rivals = (compat.d2 < gates.pair).sum(axis=1)
        pairs = [(i, c) for i, c in pairs if rivals[i] == 1]
    pairs = _without_lone_wide_pairing(compat, pairs, gates)
    return _with_new_and_ambiguous(compat, pairs, gates.new, groups, gates.same_scan_exclusion)


def unambiguous_pairings(search: JcbbSearch, margin: float | None) -> list[tuple[int, int]]:
    """The best hypothesis's pairings that no rival contradicts: a rival is a hypothesis with
    as many pairings whose joint D² is within ``margin`` of the best's (None: every one). Two
    tubes 0.18 m apart fit one sighting alike (a rival within a few units of D²), while a
    sighting whose neighbour fits it much worse (a likelihood ratio of exp(margin / 2)) is
    decided."""
    rivals = [
        set(hypothesis)
        for hypothesis, d2 in zip(search.ties, search.tie_d2, strict=True)
        if margin is None or d2 < search.d2 + margin
    ]
    return [p for p in search.pairs if all(p in rival for rival in rivals)]


def track_masked(
    compat: Compatibility, state: JointState, bound: np.ndarray, yield_to_nearer: bool = False
) -> tuple[Compatibility, list[int]]:
    """The compatibility with each tracked sighting's pairings restricted to its track's
    feature (slam/sighting_tracks.py), and the sightings whose track is bound to a tentative
    point (they pair with no confirmed one). ``yield_to_nearer``: a sighting that another
    confirmed point fits better than its track's is left unrestricted."""
    d2 = compat.d2.copy()
    column = {state.features[int(k)].id: c for c, k in enumerate(compat.feature_indices)}
    present = {f.id for f in state.features}
    to_tentative: list[int] = []
    for i, feature in enumerate(np.asarray(bound).tolist()):
        if feature < 0 or feature not in present:
            continue
        keep = d2[i, column[feature]] if feature in column else np.inf
        if yield_to_nearer and feature in column and keep > d2[i].min():
            continue
        d2[i] = np.inf
        if feature in column:
            d2[i, column[feature]] = keep
        else:
            to_tentative.append(i)
    return replace(compat, d2=d2), to_tentative


def _without_unbound_rivals(
    compat: Compatibility, pairs: list[tuple[int, int]], bound: np.ndarray, gates: PointGates
) -> list[tuple[int, int]]:
    """With ``gates.track_rival_confidence``: a pairing of a sighting whose track is bound to
    nothing yet is dropped when another confirmed point is inside that gate of it."""
    if gates.track_rival_confidence is None:
        return pairs
    near = compat.d2 < chi2_threshold(gates.track_rival_confidence, 2)
    return [
        (i, c) for i, c in pairs if int(bound[i]) >= 0 or int(near[i].sum()) - int(near[i, c]) == 0
    ]


def _relocalization(
    compat: Compatibility, state: JointState, gates: PointGates, groups: np.ndarray | None
) -> Association:
    """A held window's sightings under a large heading σ (after a gap): the JCBB hypothesis
    is applied only when it pairs at least two landmarks and is unique, i.e. the best
    hypothesis disjoint from it (none of its pairings allowed) has at most its pairings −
    ``gates.relocalize_margin``. A hypothesis shifted by a whole cluster of tubes explains the
    sightings as well as the true one; then nothing is decided: every sighting is ambiguous
    (neither paired nor added), as is a search that ran out of nodes."""
    held = _with_new_and_ambiguous(compat, [], gates.new, groups, gates.same_scan_exclusion)
    cost = gates.relocalize_unpaired_cost
    search = jcbb_search(
        compat, state, gates.confidence, gates.max_nodes, groups=groups, unpaired_cost=cost
    )
    pairs = list(search.pairs)
    if search.exhausted or not pairs:
        return held
    masked = replace(compat, d2=compat.d2.copy())
    for i, c in pairs:
        masked.d2[i, c] = np.inf
    rival = jcbb_search(
        masked, state, gates.confidence, gates.max_nodes, groups=groups, unpaired_cost=cost
    )
    if rival.exhausted or not _unique(search, rival, gates, compat):
        return held
    if len({c for _, c in pairs}) < gates.relocalize_min_landmarks:
        # Few landmarks fit many poses under this heading σ: only a small turn is believed.
        turn = _turn_limit(state, gates)
        if turn is None or abs(implied_pose_correction(compat, state, pairs)[2]) > turn:
            return held
    return _with_new_and_ambiguous(compat, pairs, gates.new, groups, gates.same_scan_exclusion)


def _unique(
    search: JcbbSearch, rival: JcbbSearch, gates: PointGates, compat: Compatibility
) -> bool:
    """Whether the window's best hypothesis beats the best one disjoint from it clearly: by
    ``gates.relocalize_margin`` pairings, or (``gates.relocalize_unpaired_cost`` c) by c ×
    that margin in D² + c × unpaired, counted over the same sightings (a hypothesis shifted
    one place along a row is as plausible as the true one when the shift costs the fit less
    than the sighting it leaves unpaired would)."""
    cost = gates.relocalize_unpaired_cost
    if cost is None:
        return len(rival.pairs) <= len(search.pairs) - gates.relocalize_margin
    levels = int((compat.d2 < gates.pair).any(axis=1).sum())
    best = search.d2 + cost * (levels - len(search.pairs))
    other = rival.d2 + cost * (levels - len(rival.pairs))
    return other >= best + cost * gates.relocalize_margin


def _turn_limit(state: JointState, gates: PointGates) -> float | None:
    """The largest turn a window with few landmarks may apply (radians), None: none."""
    turn, fraction = gates.relocalize_max_turn, gates.relocalize_turn_sigma_fraction
    if fraction is None:
        return turn
    scaled = fraction * float(np.sqrt(state.pose_covariance[2, 2]))
    return scaled if turn is None else max(turn, scaled)


def implied_pose_correction(
    compat: Compatibility, state: JointState, pairs: list[tuple[int, int]]
) -> FloatArray:
    """The robot-pose part of the EKF correction K ν that these pairings would apply (3,):
    (B Hᵀ S⁻¹ ν) over the robot and the paired features, S = H B Hᵀ + R."""
    cols = sorted({c for _, c in pairs})
    where = {c: k for k, c in enumerate(cols)}
    block = state.robot_and_features_covariance([int(compat.feature_indices[c]) for c in cols])
    h = np.zeros((2 * len(pairs), block.shape[0]))
    nu = np.empty(2 * len(pairs))
    r = np.zeros((2 * len(pairs), 2 * len(pairs)))
    for k, (i, c) in enumerate(pairs):
        rows = slice(2 * k, 2 * k + 2)
        h[rows, :3] = compat.h_r[c]
        h[rows, 3 + 2 * where[c] : 5 + 2 * where[c]] = compat.h_f[c]
        nu[rows] = compat.innovations[i, c]
        r[rows, rows] = compat.observation_covariances[i, c]
    gain_t = np.linalg.solve(h @ block @ h.T + r, h @ block[:, :3])
    return np.asarray(gain_t.T @ nu)


def _without_lone_wide_pairing(
    compat: Compatibility, pairs: list[tuple[int, int]], gates: PointGates
) -> list[tuple[int, int]]:
    """Drop a hypothesis of one pairing whose predicted bearing σ exceeds
    ``gates.lone_max_bearing_sigma``: with the robot's heading that uncertain (after a long
    stretch without sightings) one sighting fits whichever landmark the gate happens to hold,
    and nothing in the scan checks it; two or more pairings check each other (JCBB).

    With ``gates.lone_rival_confidence`` the lone pairing is also dropped when another
    confirmed point lies inside that (wider) gate of the sighting: under MRCLAM's typical 2°
    heading σ a tube's neighbour 0.2 m away is inside the pairing gate for 85–93% of single
    sightings (benchmarks/mrclam_separability.py), so a lone sighting does not decide between
    them; seen with another landmark, the joint test does."""
    if len(pairs) != 1:
        return pairs
    i, c = pairs[0]
    limit = gates.lone_max_bearing_sigma
    if limit is not None and float(compat.covariances[i, c, 1, 1]) > limit**2:
        return []
    if gates.lone_rival_confidence is not None:
        near = compat.d2[i] < chi2_threshold(gates.lone_rival_confidence, 2)
        if int(near.sum()) - int(near[c]) > 0:
            return []
    return pairs


def _with_new_and_ambiguous(
    compat: Compatibility,
    pairs: list[tuple[int, int]],
    new_threshold: float,
    groups: np.ndarray | None = None,
    exclude_same_scan: bool = True,
) -> Association:
    """Unpaired sightings: new when outside the wide gate of every point, ambiguous otherwise.

    ``exclude_same_scan``: a point paired with another sighting of the same scan is not a
    candidate: one scan sees a landmark once, so the sighting is of something else (this lets
    the second of two close landmarks enter the map when both are seen together).
    """
    m = compat.shape[0]
    labels = np.zeros(m, dtype=int) if groups is None else np.asarray(groups)
    result = Association(pairs=sorted(pairs))
    paired = {i for i, _ in pairs}
    near = compat.d2 < new_threshold
    for i in range(m):
        if i in paired:
            continue
        row = near[i].copy()
        if exclude_same_scan:
            row[[c for k, c in pairs if labels[k] == labels[i]]] = False
        (result.ambiguous if row.any() else result.new).append(i)
    return result


def _grouped_nearest_neighbour(
    compat: Compatibility, gates: PointGates, groups: np.ndarray | None
) -> list[tuple[int, int]]:
    """Nearest neighbour pairs where the one-sighting-per-landmark rule holds within each scan."""
    if groups is None:
        return nearest_neighbour(compat, gates.pair, gates.new).pairs
    pairs: list[tuple[int, int]] = []
    for g in np.unique(groups):
        rows = np.flatnonzero(groups == g)
        sub = nearest_neighbour(_rows(compat, rows), gates.pair, gates.new)
        pairs += [(int(rows[i]), c) for i, c in sub.pairs]
    return sorted(pairs)


def _rows(compat: Compatibility, rows: np.ndarray) -> Compatibility:
    return Compatibility(
        compat.feature_indices,
        compat.innovations[rows],
        compat.covariances[rows],
        compat.observation_covariances[rows],
        compat.d2[rows],
        compat.h_r,
        compat.h_f,
    )


# -- contested points ---------------------------------------------------------------------------


def contested_points(
    compat: Compatibility, assoc: Association, groups: np.ndarray | None, gates: PointGates
) -> list[tuple[int, list[int]]]:
    """(column, [sighting, sighting]) for each confirmed point that exactly two unpaired
    sightings of one scan fit, each inside its pairing gate and no other point's, while no
    sighting paired with it: one scan sees a landmark once, so the point stands between two
    landmarks (the mates of a cluster seen one at a time, then together)."""
    labels = np.zeros(compat.shape[0], dtype=int) if groups is None else np.asarray(groups)
    inside = compat.d2 < gates.pair
    paired = {c for _, c in assoc.pairs}
    fits: dict[tuple[int, int], list[int]] = {}
    for i in assoc.ambiguous:
        cols = np.flatnonzero(inside[i])
        if cols.size == 1 and int(cols[0]) not in paired:
            fits.setdefault((int(labels[i]), int(cols[0])), []).append(i)
    found: dict[int, list[int]] = {}
    for (_, c), rows in fits.items():
        if len(rows) == 2 and c not in found:
            found[c] = rows
    return sorted(found.items())


def split_contested(
    state: JointState,
    points: PointObservations | None,
    item: tuple[Association, Compatibility] | None,
    groups: np.ndarray | None,
    step: int,
    gates: PointGates,
) -> tuple[list[int], list[int]]:
    """With ``gates.split_contested`` (not while re-localizing): the two sightings of each
    contested point become confirmed points (initialized from the scan that sees both members
    of the cluster). Returns (new ids, ids of the contested points), the latter to be removed
    once nothing in the step refers to state indices any more."""
    if not gates.split_contested or points is None or item is None or gates.relocalizing(state):
        return [], []
    assoc, compat = item
    found = contested_points(compat, assoc, groups, gates)
    if not found:
        return [], []
    rows = [i for _, pair in found for i in pair]
    ids = None if points.ids is None else [int(points.ids[i]) for i in rows]
    new = state.augment(
        points.measurements[rows], points.covariances[rows], FeatureKind.POINT, step, None, ids
    )
    contested = [int(compat.feature_indices[c]) for c, _ in found]
    if gates.split_contested_constraint:
        successors = [state.index_of(f) for f in new]
        constrain_between(state, contested, successors[0::2], successors[1::2], gates.pair)
    return new, [state.features[j].id for j in contested]


def constrain_between(
    state: JointState, points: list[int], first: list[int], second: list[int], gate: float
) -> int:
    """Each point ``points[k]`` lay between ``first[k]`` and ``second[k]`` (a contested point
    and its two successors, split_contested): one EKF update of the whole state with
    h = p − (a + b)/2 = 0, noise ¼ d dᵀ along their separation d = a − b (a point fitted to
    sightings of both lies on the segment, at an end at worst: 1σ) and a floor of 1 mm. The
    successors then hold what the map knew of the point, not only the robot's pose of this
    scan. Constraints outside the χ²(2) ``gate`` are skipped; returns how many were applied."""
    p, a, b = (np.asarray(v, dtype=int) for v in (points, first, second))
    xp, xa, xb = (state.feature_values(v).reshape(-1, 2) for v in (p, a, b))
    d = xa - xb
    r = 0.25 * np.einsum("ki,kj->kij", d, d) + 1e-6 * np.eye(2)
    innovations = 0.5 * (xa + xb) - xp  # −h
    eye = np.broadcast_to(np.eye(2), (len(p), 2, 2))
    jacobians = np.stack([eye, -0.5 * eye, -0.5 * eye])
    keep = []
    for k in range(len(p)):
        rows = [int(j) for j in (p[k], a[k], b[k])]
        block = state.covariance_block(
            np.concatenate([np.arange(2) + state.offset(j) for j in rows])
        )
        hk = np.hstack(list(jacobians[:, k]))
        s = hk @ block @ hk.T + r[k]
        if float(innovations[k] @ np.linalg.solve(s, innovations[k])) < gate:
            keep.append(k)
    if keep:
        constrain_features(
            state, (p[keep], a[keep], b[keep]), innovations[keep], jacobians[:, keep], r[keep]
        )
    return len(keep)


def remove_features(state: JointState, feature_ids: list[int]) -> None:
    """Remove the features with these ids that are still in the state."""
    present = {f.id: i for i, f in enumerate(state.features)}
    drop = [present[f] for f in feature_ids if f in present]
    if drop:
        state.remove(drop)


# -- sightings of tentative points ---------------------------------------------------------------


def decide_tentative_sightings(compat: Compatibility, gates: PointGates) -> Association:
    """Which tentative point each sighting (unpaired with confirmed points) is a sighting of.

    Without ``gates.refine_tentatives``: gated nearest neighbour (pairing gate, then the
    new-landmark gate). With it, a sighting must be unambiguous to count: inside the pairing
    gate of exactly one tentative point and outside the new-landmark gate of every other one;
    a sighting that fits two candidates is held back (ambiguous), not given to the nearer, so
    sightings of two landmarks 0.18 m apart do not grow one tentative point between them.
    """
    if not gates.refine_tentatives:
        return nearest_neighbour(compat, gates.pair, gates.new)
    m, n = compat.shape
    result = Association()
    if n == 0:
        result.new = list(range(m))
        return result
    d2 = compat.d2
    taken: set[int] = set()
    for i in np.argsort(d2.min(axis=1), kind="stable"):
        i = int(i)
        inside = np.flatnonzero(d2[i] < gates.pair)
        near = np.flatnonzero(d2[i] < gates.new)
        if inside.size == 1 and near.size == 1 and int(inside[0]) not in taken:
            taken.add(int(inside[0]))
            result.pairs.append((i, int(inside[0])))
        elif near.size:
            result.ambiguous.append(i)
        else:
            result.new.append(i)
    result.pairs.sort()
    result.ambiguous.sort()
    result.new.sort()
    return result


def decide_tracked_tentatives(
    compat: Compatibility,
    gates: PointGates,
    bound: np.ndarray,
    state: JointState,
    tracked: set[int] | frozenset[int] = frozenset(),
) -> Association:
    """With sighting tracks: a sighting counts for the tentative point its track is bound to
    (inside its pairing gate) and for no other tracked point (``tracked``: ids of the points
    a live track is bound to); a sighting of no track yet may count for an untracked one
    (its track broke, or it began in a released window) when it fits that one alone
    (decide_tentative_sightings); any other sighting near a tentative point is ambiguous (a
    neighbour's sightings cannot confirm a point another track started), the rest new."""
    m, n = compat.shape
    column = {state.features[int(k)].id: c for c, k in enumerate(compat.feature_indices)}
    near = np.asarray((compat.d2 < gates.new).any(axis=1)) if n else np.zeros(m, dtype=bool)
    untracked = [c for f, c in column.items() if f not in tracked]
    loose = decide_tentative_sightings(compat, gates)
    loose_pairs = dict(loose.pairs)
    result = Association()
    for i, feature in enumerate(np.asarray(bound).tolist()):
        c = column.get(int(feature))
        if c is not None and compat.d2[i, c] < gates.pair:
            result.pairs.append((i, c))
        elif c is None and feature < 0 and loose_pairs.get(i) in untracked:
            result.pairs.append((i, loose_pairs[i]))
        elif near[i]:
            result.ambiguous.append(i)
        else:
            result.new.append(i)
    return result


def refine_tentative(state: JointState, compat: Compatibility, row: int, col: int) -> None:
    """Sighting ``row`` of tentative point ``col`` refines that point alone (consider update)."""
    consider_update(
        state,
        int(compat.feature_indices[col]),
        compat.innovations[row, col],
        compat.h_r[col],
        compat.h_f[col],
        compat.observation_covariances[row, col],
    )


# -- the window of held scans -------------------------------------------------------------------


def carry_sightings(
    z: FloatArray, r: FloatArray, delta: FloatArray, q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Range-bearing sightings (k, 2) taken in a frame A, expressed in frame B = A ⊕ delta.

    With p_A = r (cos b, sin b) and delta = (d, δθ): p_B = R(δθ)ᵀ (p_A − d). The covariance is
    J_z R J_zᵀ + J_δ Q J_δᵀ in Cartesian coordinates, then mapped back to range-bearing.
    Returns (z_B (k, 2), R_B (k, 2, 2)).
    """
    z = np.asarray(z, dtype=float).reshape(-1, 2)
    r = np.asarray(r, dtype=float).reshape(-1, 2, 2)
    dx, dy, dth = (float(v) for v in delta)
    c, s = np.cos(dth), np.sin(dth)
    rot_t = np.array([[c, s], [-s, c]])
    d_rot_t = np.array([[-s, c], [-c, -s]])  # ∂R(δθ)ᵀ/∂δθ
    out_z = np.empty_like(z)
    out_r = np.empty_like(r)
    for i, (rng, b) in enumerate(z):
        cb, sb = np.cos(b), np.sin(b)
        p_a = np.array([rng * cb, rng * sb])
        j_polar = np.array([[cb, -rng * sb], [sb, rng * cb]])
        rel = p_a - np.array([dx, dy])
        p_b = rot_t @ rel
        j_z = rot_t @ j_polar
        j_d = np.column_stack([-rot_t, d_rot_t @ rel])
        cov = j_z @ r[i] @ j_z.T + j_d @ q @ j_d.T
        rb2 = float(p_b @ p_b)
        rb = np.sqrt(rb2)
        j_back = np.array([[p_b[0] / rb, p_b[1] / rb], [-p_b[1] / rb2, p_b[0] / rb2]])
        out_z[i] = (rb, np.arctan2(p_b[1], p_b[0]))
        cov = j_back @ cov @ j_back.T
        out_r[i] = 0.5 * (cov + cov.T)
    return out_z, out_r


@dataclass
class _Held:
    observations: PointObservations
    delta: FloatArray = field(default_factory=lambda: np.zeros(3))  # its frame → newest frame
    covariance: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))


@dataclass(frozen=True)
class ReleasedSightings:
    """Sightings of one or more scans in the newest robot frame, to be decided together."""

    observations: PointObservations
    groups: np.ndarray  # (m,) index of the scan each sighting came from (0: oldest)
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (m,) their scans' stamps


class SightingWindow:
    """Holds point scans with few sightings until enough are in hand to decide them jointly.

    A scan with at least ``min_sightings`` sightings, and the ``scans``-th scan held, release
    the window. ``move`` carries every held scan along with the robot's predicted motion.
    """

    def __init__(self, scans: int, min_sightings: int) -> None:
        self.scans = scans
        self.min_sightings = min_sightings
        self._held: list[_Held] = []
        #: Each sighting's scan stamp in the last released window (None: not a window).
        self.released_stamps: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._held)

    def move(self, u: FloatArray, q: FloatArray) -> None:
        """The robot moved by u (covariance q) since the last scan."""
        for held in self._held:
            held.delta, j1, j2 = compound(held.delta, u)
            held.covariance = j1 @ held.covariance @ j1.T + j2 @ q @ j2.T

    def offer(
        self, obs: PointObservations, hold_scans: int | None = None
    ) -> ReleasedSightings | None:
        """Add this scan; the sightings to decide now, or None while they are held.
        ``hold_scans``: hold exactly that many scans, however many sightings they have (the
        re-localization window)."""
        self._held.append(_Held(obs))
        if hold_scans is not None:
            return self.release() if len(self._held) >= hold_scans else None
        total = sum(len(h.observations) for h in self._held)
        if self.scans > 1 and len(self._held) < self.scans and total < self.min_sightings:
            return None
        return self.release()

    def release(self) -> ReleasedSightings | None:
        """Everything held, carried into the newest frame (None when nothing is held)."""
        if not self._held:
            return None
        held, self._held = self._held, []
        newest = held[-1].observations
        z, r, ids, groups, stamps = [], [], [], [], []
        for g, h in enumerate(held):
            obs = h.observations
            if not len(obs):
                continue
            if h is held[-1]:
                zi, ri = obs.measurements, obs.covariances
            else:
                zi, ri = carry_sightings(obs.measurements, obs.covariances, h.delta, h.covariance)
            z.append(zi)
            r.append(ri)
            ids.append(np.full(len(obs), -1) if obs.ids is None else np.asarray(obs.ids))
            groups.append(np.full(len(obs), g))
            stamps.append(np.full(len(obs), obs.stamp, dtype=float))
        has_ids = any(h.observations.ids is not None for h in held)
        if not z:
            return ReleasedSightings(newest, np.zeros(0, dtype=int))
        merged = PointObservations(
            stamp=newest.stamp,
            measurements=np.concatenate(z),
            covariances=np.concatenate(r),
            ids=np.concatenate(ids).astype(np.int64) if has_ids else None,
        )
        return ReleasedSightings(merged, np.concatenate(groups).astype(int), np.concatenate(stamps))


def sightings_to_decide(
    points: PointObservations | None,
    config: Config,
    window: SightingWindow,
    relocalizing: bool,
) -> tuple[PointObservations | None, np.ndarray | None]:
    """The sightings to associate at this step: this scan's, or (``points.window_scans`` > 1,
    or ``relocalizing``: association by geometry under a large heading σ) the held window's
    once it is released; None while held."""
    window.released_stamps = None
    if points is None or (config.association.known and points.ids is not None):
        return points, None
    if relocalizing:
        released = window.offer(points, config.points.relocalize_window_scans)
    elif config.points.window_scans > 1 or len(window):
        released = window.offer(points)
    else:
        return points, None
    if released is None:
        return None, None
    window.released_stamps = released.stamps
    return released.observations, released.groups
