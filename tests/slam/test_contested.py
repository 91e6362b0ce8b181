"""Pairings the scan does not decide (slam/contested.py), and sightings near a tentative line
(map.tentative_new_gate), on hand-made maps where nearest neighbour guesses."""

from __future__ import annotations

import numpy as np

from lineslam.config import Config, load_config
from lineslam.features.base import FeatureKind
from lineslam.geometry import observe_line
from lineslam.records import LineObservations
from lineslam.slam.associate import associate_observations
from lineslam.slam.contested import withhold_contested
from lineslam.slam.map import MapKeeper, ObserverLimits
from lineslam.slam.state import JointState
from lineslam.slam.telemetry import AssociationCounts

WALL_R = np.diag([0.01**2, np.deg2rad(0.2) ** 2])


def _segment_robot(z: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """Robot-frame ends of the part t ∈ [t0, t1] (along the line's direction) of line z."""
    rho, phi = z
    n, d = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    return np.array([rho * n + t0 * d, rho * n + t1 * d])


def _world_extent(line: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return _segment_robot(line, t0, t1)  # a world line "seen" from the origin


def _add_line(state: JointState, z: np.ndarray, step: int = 0) -> int:
    """Augment line z seen from the current pose, its extent 6 m long about its foot."""
    (fid,) = state.augment(np.array([z]), np.array([WALL_R]), FeatureKind.LINE, step)
    j = state.index_of(fid)
    state.features[j].extent = _world_extent(state.feature_values([j])[0], -3.0, 3.0)
    return fid


def _sighting(*parts: tuple[np.ndarray, float, float]) -> LineObservations:
    z = np.array([p[0] for p in parts])
    ends = np.array([_segment_robot(*p) for p in parts])
    return LineObservations(0.0, z, np.tile(WALL_R, (len(parts), 1, 1)), ends)


def _config(**association: object) -> Config:
    return load_config(None, {"association": {"confidence": 0.95, **association}})


def _decide(state: JointState, obs: LineObservations, config: Config) -> tuple[list, list]:
    assoc, compat = associate_observations(state, obs, config, {})
    assoc = withhold_contested(assoc, compat, state, obs.endpoints, config)
    ids = [(i, state.features[int(compat.feature_indices[c])].id) for i, c in assoc.pairs]
    return ids, assoc.ambiguous


def two_walls_then_drift() -> tuple[JointState, np.ndarray, np.ndarray]:
    """Two parallel walls 0.3 m apart mapped from one pose (their relative position known to
    millimetres), then 10 m of motion with σ 0.3 m: a sighting between them fits both gates."""
    near, far = np.array([2.0, 0.0]), np.array([2.3, 0.0])
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-6, 1e-6, 1e-8]))
    for wall in (near, far):
        _add_line(state, observe_line(state.pose, wall)[0])
    state.predict(np.array([0.0, 0.0, 0.0]), np.diag([0.3**2, 0.3**2, np.deg2rad(0.1) ** 2]))
    return state, near, far


def test_a_sighting_fitting_two_distinct_walls_is_withheld_not_guessed() -> None:
    state, _, _ = two_walls_then_drift()
    between = observe_line(state.pose, np.array([2.12, 0.0]))[0]
    obs = _sighting((between, -1.0, 1.0))
    pairs, _ = _decide(state, obs, _config())
    assert pairs == [(0, state.features[0].id)]  # nearest neighbour guesses the nearer wall
    pairs, ambiguous = _decide(state, obs, _config(contested_lines=True))
    assert pairs == [] and ambiguous == [0]  # fits both: the scan cannot tell which


def test_a_sighting_fitting_one_wall_only_is_still_paired() -> None:
    state, near, _ = two_walls_then_drift()
    # With the pose certain again, a sighting of the near wall fits its gate only.
    state.P[:3, :3] = np.diag([1e-6, 1e-6, 1e-8])
    obs = _sighting((observe_line(state.pose, near)[0], -1.0, 1.0))
    pairs, ambiguous = _decide(state, obs, _config(contested_lines=True))
    assert pairs == [(0, state.features[0].id)] and ambiguous == []


def test_two_copies_of_one_wall_are_no_contest() -> None:
    """A wall mapped, the robot drifts (σ 0.2 m, 2°), the wall is seen again and augmented: a
    copy whose difference from the first is compatible with zero. A sighting fitting both
    copies goes to the nearer, as without the option."""
    wall = np.array([4.0, 0.4])
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-4, 1e-4, 1e-6]))
    _add_line(state, observe_line(state.pose, wall)[0])
    state.predict(np.array([1.0, 0.0, 0.0]), np.diag([0.2**2, 0.2**2, np.deg2rad(2.0) ** 2]))
    true_pose = state.pose + np.array([0.05, -0.02, np.deg2rad(0.5)])
    _add_line(state, observe_line(true_pose, wall)[0], step=1)
    obs = _sighting((observe_line(true_pose, wall)[0], -1.0, 1.0))
    _, compat = associate_observations(state, obs, _config(), {})
    assert (compat.d2[0] < 5.99).sum() == 2  # both copies' gates hold it
    assert _decide(state, obs, _config(contested_lines=True)) == _decide(state, obs, _config())
    assert len(_decide(state, obs, _config(contested_lines=True))[0]) == 1


def test_two_parallel_segments_side_by_side_on_one_line_are_withheld() -> None:
    """One wall, uncertain robot: the scan shows two parallel segments 0.12 m apart that overlap
    along the wall (a wall and a shelf in front of it): both fit, at most one is the wall."""
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-6, 1e-6, 1e-8]))
    wall = np.array([2.0, 0.0])
    _add_line(state, observe_line(state.pose, wall)[0])
    state.predict(np.array([0.0, 0.0, 0.0]), np.diag([0.3**2, 0.3**2, np.deg2rad(0.1) ** 2]))
    z_wall = observe_line(state.pose, wall)[0]
    z_shelf = observe_line(state.pose, wall - np.array([0.12, 0.0]))[0]
    side_by_side = _sighting((z_wall, -1.0, 1.0), (z_shelf, -0.5, 1.5))
    pairs, ambiguous = _decide(state, side_by_side, _config())
    assert pairs == [(0, state.features[0].id)] and ambiguous == [1]
    pairs, ambiguous = _decide(state, side_by_side, _config(contested_segments=True))
    assert pairs == [] and ambiguous == [0, 1]
    # Collinear pieces of the wall (a door between them) do not overlap: still paired.
    pieces = _sighting((z_wall, -2.0, -0.5), (z_shelf, 0.5, 2.0))
    assert _decide(state, pieces, _config(contested_segments=True)) == _decide(
        state, pieces, _config()
    )


def _mapper_and_state(**map_options: bool) -> tuple[MapKeeper, JointState]:
    """A map keeper with tentative lines (3 sightings to confirm) and ``map_options``, and a
    robot known almost exactly at the origin."""
    config = load_config(
        None,
        {"association": {"confidence": 0.95}, "map": {"min_observations": 3, **map_options}},
    )
    mapper = MapKeeper(config, ObserverLimits(0.5, 5), AssociationCounts())
    return mapper, JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-8, 1e-8, 1e-10]))


def test_a_sighting_near_a_tentative_line_is_not_made_a_second_copy() -> None:
    """A tentative wall; the next sighting of it falls outside the pairing gate (3σ in ρ) but
    inside the new-feature gate: by default it starts a second tentative copy of the wall, with
    ``map.tentative_new_gate`` it is ambiguous and dropped."""
    for wide, copies in ((False, 2), (True, 1)):
        mapper, state = _mapper_and_state(tentative_new_gate=wide)
        wall = np.array([2.0, 0.0])
        mapper.new_lines(state, _sighting((wall, -1.0, 1.0)), [0], step=0)
        sigma = np.sqrt(2.0) * 0.01  # the difference of two sightings' ρ
        off = _sighting((wall + np.array([3.0 * sigma, 0.0]), -1.0, 1.0))
        mapper.new_lines(state, off, [0], step=1)
        assert state.n_features == copies
        assert all(not f.confirmed for f in state.features)


def test_a_rival_clearly_worse_than_the_pick_does_not_contest_it() -> None:
    state, near, _ = two_walls_then_drift()
    obs = _sighting((observe_line(state.pose, near)[0], -1.0, 1.0))
    _, compat = associate_observations(state, obs, _config(), {})
    gap = float(compat.d2[0, 1] - compat.d2[0, 0])  # the far wall's D² above the near one's
    assert 0.5 < gap < 2.0
    assert _decide(state, obs, _config(contested_lines=True, contested_margin=2.0))[0] == []
    kept = _decide(state, obs, _config(contested_lines=True, contested_margin=0.5))[0]
    assert kept == [(0, state.features[0].id)]


def test_a_sighting_judged_new_before_the_update_is_checked_again_after_it() -> None:
    """The scan's association called a sighting new against the pose before the update; after
    the update it lies inside a confirmed line's new-feature gate: with
    ``map.recheck_new_after_update`` it is dropped, not made a tentative copy of that line."""
    wall = np.array([2.0, 0.0])
    for recheck, added in ((False, 1), (True, 0)):
        mapper, state = _mapper_and_state(recheck_new_after_update=recheck)
        _add_line(state, wall)
        sigma = np.sqrt(2.0) * 0.01
        near = _sighting((wall + np.array([3.0 * sigma, 0.0]), -1.0, 1.0))  # D² ≈ 9
        far = _sighting((wall + np.array([10.0 * sigma, 0.0]), -1.0, 1.0))  # D² ≈ 100
        mapper.new_lines(state, near, [0], step=1)
        assert state.n_features == 1 + added
        mapper.new_lines(state, far, [0], step=2)  # outside every gate: new either way
        assert state.n_features == 2 + added
