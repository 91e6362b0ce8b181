"""Short-term sighting tracks for points without ids (slam/sighting_tracks.py, issue 14)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from lineslam.config import load_config
from lineslam.features.base import FeatureKind
from lineslam.features.points import POINT_MODEL
from lineslam.records import MotionRecord, PointObservations
from lineslam.slam.associate import compatibility
from lineslam.slam.point_association import (
    PointGates,
    associate_points,
    decide_tracked_tentatives,
)
from lineslam.slam.sighting_tracks import (
    SightingTracks,
    link_distances,
    nearest_links,
)
from lineslam.slam.state import JointState
from lineslam.slam.step import Slam

# MRCLAM's sighting noise before calibration: 0.15 m, 1°.
R_WIDE = np.diag([0.15**2, np.deg2rad(1.0) ** 2])
# Two tubes 0.18 m apart across the line of sight, 3.5 m ahead (an MRCLAM cluster).
TUBE_A, TUBE_B = np.array([3.5, -0.09]), np.array([3.5, 0.09])


def _config(**points: Any) -> Any:
    base = {
        "method": "jcbb",
        "min_observations": 3,
        "refine_tentatives": True,
        "new_landmark_confidence": 0.99999,
    }
    return load_config(
        None, {"association": {"method": "jcbb", "known": False}, "points": base | points}
    )


def _scan(stamp: float, landmark: np.ndarray, label: int) -> PointObservations:
    z = POINT_MODEL.predict(np.zeros(3), landmark[None])[0]
    return PointObservations(stamp, z, R_WIDE[None], ids=np.array([label]))


def _run(track: bool) -> Slam:
    """Tube A seen once (a one-off), then tube B seen every 0.15 s for 6 s by a robot that
    stands still. Sighting ids serve as truth labels only (association.known is off)."""
    slam = Slam(_config(track_sightings=track))
    stamps = [1.0 + 0.15 * k for k in range(41)]
    for k, stamp in enumerate(stamps):
        slam.process(MotionRecord(stamp, np.zeros(3), np.diag([1e-6, 1e-6, 1e-8])))
        slam.process(_scan(stamp, TUBE_A, 0) if k == 0 else _scan(stamp, TUBE_B, 1))
    return slam


def test_one_sighting_cannot_tell_the_tubes_apart_but_two_consecutive_ones_can() -> None:
    """A's sighting is inside B's single-sighting pairing gate, but not inside the gate of the
    difference of two sightings of one landmark (errors correlated: ρ 0.97 range, 0.64
    bearing), which holds A's own next sighting."""
    z_a = POINT_MODEL.predict(np.zeros(3), TUBE_A[None])[0]
    z_b = POINT_MODEL.predict(np.zeros(3), TUBE_B[None])[0]
    nu = z_b[0] - z_a[0]
    single = float(nu @ np.linalg.solve(2 * R_WIDE, nu))
    assert single < 9.21  # one sighting against another: B fits A's gate
    rho = (np.array([0.97]), np.array([0.64]))
    offset = np.array([0.1, np.deg2rad(0.5)])  # a correlated error both sightings share
    z_a_again = z_a + offset + np.array([0.02, np.deg2rad(0.3)])
    d2 = link_distances(
        z_a + offset,
        [np.zeros((2, 2))],
        np.vstack([z_a_again, z_b]),
        np.tile(R_WIDE, (2, 1, 1)),
        rho,
    )
    assert d2[0, 0] < 9.21 < d2[1, 0]
    assert nearest_links(d2, 9.21) == ({0: 0}, {})


def test_links_go_nearest_first_each_track_and_sighting_once() -> None:
    d2 = np.array([[1.0, 2.0], [0.5, 30.0]])
    # Sighting 1 takes track 0 (the nearest pair); sighting 0 then takes track 1.
    assert nearest_links(d2, 9.21) == ({1: 0, 0: 1}, {})
    assert nearest_links(np.array([[1.0, 20.0], [30.0, 10.0]]), 9.21) == ({0: 0}, {})


def test_tracks_follow_the_robots_motion_between_scans() -> None:
    """A landmark seen from two poses 0.5 m and 10° apart links to its own track."""
    tracks = SightingTracks(_config(track_sightings=True).points)
    state = JointState(np.zeros(3))
    lm = np.array([[3.0, 1.0], [3.0, -1.0]])
    z0 = POINT_MODEL.predict(np.zeros(3), lm)[0]
    tracks.link(PointObservations(1.0, z0, np.tile(R_WIDE, (2, 1, 1))), None, state)
    for row, fid in enumerate((10, 11)):
        tracks.bind(row, fid)
    u = np.array([0.5, 0.0, np.deg2rad(10.0)])
    tracks.move(u, np.diag([1e-6, 1e-6, 1e-6]))
    z1 = POINT_MODEL.predict(u, lm[::-1])[0]  # listed in the other order
    # Features 10 and 11 are not in this empty state: the binding reads as none.
    assert tracks.link(
        PointObservations(1.2, z1, np.tile(R_WIDE, (2, 1, 1))), None, state
    ).bound.tolist() == [-1, -1]
    assert tracks._rows == [1, 0]


def test_a_neighbours_sightings_do_not_confirm_a_point_another_track_started() -> None:
    """Per sighting, B's sightings confirm the tentative point A's one-off sighting started,
    which then stands for B with A's label; with tracks, A's point leaves when its track ends
    and B's own track starts and confirms B."""
    for track, creator in ((False, 0), (True, 1)):
        slam = _run(track)
        assert slam.state is not None
        confirmed = [f for f in slam.state.features if f.confirmed]
        assert len(confirmed) == 1
        assert confirmed[0].truth_id == creator
        point = slam.snapshot().values[0]
        assert np.linalg.norm(point - TUBE_B) < np.linalg.norm(point - TUBE_A)
    # The tracked run's pairings are all of B's point (the one confirmed and fed by B).
    tracked = _run(True)
    assert tracked.counts.wrong == 0 and tracked.counts.correct > 0
    plain = _run(False)
    assert plain.counts.wrong > 0  # B's sightings paired with the point A's sighting began


def _two_mapped_tubes() -> tuple[JointState, Any]:
    state = JointState(np.zeros(3), covariance=np.diag([1e-10, 1e-10, 1e-10]))
    pts = np.vstack([TUBE_A, TUBE_B])
    z0 = POINT_MODEL.predict(np.zeros(3), pts)[0]
    state.augment(z0, np.tile(np.diag([1e-6, 1e-8]), (2, 1, 1)), FeatureKind.POINT)
    state.predict(np.zeros(3), np.diag([1e-4, 1e-4, np.deg2rad(2.0) ** 2]))
    z = POINT_MODEL.predict(np.zeros(3), TUBE_A[None])[0]
    compat = compatibility(state, FeatureKind.POINT, z, R_WIDE[None], np.arange(2))
    return state, compat


def test_a_tracked_lone_sighting_pairs_with_its_tracks_point_only() -> None:
    """A lone sighting of A, with B mapped inside its gate: per sighting it is not paired
    (the rival rule); a sighting whose track is bound to A pairs with A; bound to B, with B
    or nothing, never with A; unbound, with the track rival rule, it is neither paired nor
    added."""
    state, compat = _two_mapped_tubes()
    assert (compat.d2[0] < 9.21).all()
    ids = [f.id for f in state.features]
    config = _config(lone_pairing_rival_confidence=0.99, track_unbound_rival_confidence=0.99)
    gates = PointGates.from_config(config)
    held = associate_points(compat, state, gates)
    assert held.pairs == [] and held.ambiguous == [0]
    assert associate_points(compat, state, gates, bound=np.array([ids[0]])).pairs == [(0, 0)]
    assert (0, 0) not in associate_points(compat, state, gates, bound=np.array([ids[1]])).pairs
    unbound = associate_points(compat, state, gates, bound=np.array([-1]))
    assert unbound.pairs == [] and unbound.ambiguous == [0] and unbound.new == []


def test_only_a_points_own_track_counts_for_a_tentative_point() -> None:
    state, compat = _two_mapped_tubes()
    for info in state.features:
        info.confirmed = False
    ids = [f.id for f in state.features]
    gates = PointGates.from_config(_config(track_sightings=True))
    own = decide_tracked_tentatives(compat, gates, np.array([ids[0]]), state)
    assert own.pairs == [(0, 0)]
    other = decide_tracked_tentatives(compat, gates, np.array([-1]), state)
    assert other.pairs == [] and other.ambiguous == [0]


def _tracks_with_one_sighting(**points: Any) -> tuple[SightingTracks, JointState]:
    tracks = SightingTracks(_config(track_sightings=True, **points).points)
    state = JointState(np.zeros(3))
    z = POINT_MODEL.predict(np.zeros(3), TUBE_A[None])[0]
    tracks.link(PointObservations(1.0, z, R_WIDE[None]), None, state)
    return tracks, state


def test_a_track_carried_through_a_wide_heading_noise_is_not_continued_when_asked() -> None:
    """While the robot turns, the heading noise since the last sighting is as large as the
    bearing between two tubes: with a bound on the carried bearing σ the track ends there."""
    z = POINT_MODEL.predict(np.zeros(3), TUBE_A[None])[0]
    for limit, continued in ((None, True), (1.0, False)):
        tracks, state = _tracks_with_one_sighting(track_max_carried_bearing_sigma_deg=limit)
        tracks.move(np.zeros(3), np.diag([1e-8, 1e-8, np.deg2rad(2.0) ** 2]))
        tracks.link(PointObservations(1.15, z, R_WIDE[None]), None, state)
        assert (tracks._rows == [0]) is continued
        assert len(tracks._tracks) == (1 if continued else 2)


def test_tracks_one_sighting_fits_are_merged_and_unbound_when_they_disagree() -> None:
    d2 = np.array([[1.0, 2.0, 50.0]])
    links, merged = nearest_links(d2, 9.21)
    assert links == {0: 0} and merged == {0: [1]}
    tracks, state = _tracks_with_one_sighting()
    tracks._tracks.append(copy.deepcopy(tracks._tracks[0]))
    tracks._tracks[0].feature, tracks._tracks[1].feature = 3, 4
    z = POINT_MODEL.predict(np.zeros(3), TUBE_A[None])[0]
    tracks.link(PointObservations(1.15, z, R_WIDE[None]), None, state)
    assert len(tracks._tracks) == 1 and tracks._tracks[0].feature == -1


def test_a_tracked_sighting_another_point_fits_better_is_decided_untracked_when_asked() -> None:
    """A sighting of A whose track is bound to B (a link that joined the neighbours): kept to
    B by default, decided as untracked (here: paired with A, the nearer) with
    ``track_yield_to_nearer``."""
    state, compat = _two_mapped_tubes()
    assert compat.d2[0, 0] < compat.d2[0, 1] < 9.21
    to_b = np.array([state.features[1].id])
    for yield_, expected in ((False, [(0, 1)]), (True, [(0, 0)])):
        gates = PointGates.from_config(_config(track_yield_to_nearer=yield_))
        assert associate_points(compat, state, gates, bound=to_b).pairs == expected


def test_a_common_turn_estimated_from_another_landmark_keeps_neighbours_apart() -> None:
    """Scan 1 sees tube A and a far landmark C; the robot turns (carried heading σ 2°) and
    scan 2 sees A's neighbour B and C. Alone, B's sighting fits A's track under the turn's
    heading noise; linked jointly with C's sighting (the heading error common to both
    tracks) it does not (MRCLAM's measured bearing σ 0.6°)."""
    r = np.tile(np.diag([0.15**2, np.deg2rad(0.6) ** 2]), (2, 1, 1))
    far = np.array([2.0, -3.0])
    first = POINT_MODEL.predict(np.zeros(3), np.vstack([TUBE_A, far]))[0]
    second = POINT_MODEL.predict(np.zeros(3), np.vstack([TUBE_B, far]))[0]
    rows = {}
    for common in (False, True):
        tracks = SightingTracks(_config(track_sightings=True, track_common_turn=common).points)
        state = JointState(np.zeros(3))
        tracks.link(PointObservations(1.0, first, r), None, state)
        tracks.move(np.zeros(3), np.diag([1e-8, 1e-8, np.deg2rad(2.0) ** 2]))
        tracks.link(PointObservations(1.15, second, r), None, state)
        rows[common] = list(tracks._rows)
    assert rows[False] == [0, 1]  # B continued A's track
    assert rows[True] == [2, 1]  # B starts its own; C continues its track
