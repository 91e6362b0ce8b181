"""The tentative-line life cycle (slam/map.py): in x and P at the first sighting, sightings
counted, confirmed (and first updated) at the k-th, removed after the timeout unseen."""

from __future__ import annotations

import numpy as np

from lineslam.config import load_config
from lineslam.features.base import FeatureKind
from lineslam.geometry import transform_points
from lineslam.records import LineObservations, PointObservations
from lineslam.slam.map import MapKeeper, ObserverLimits, grow_extent, grow_extents
from lineslam.slam.state import JointState
from lineslam.slam.telemetry import AssociationCounts

R = np.diag([1e-4, 1e-5])


def sighting(stamp: float, *lines: tuple[float, float]) -> LineObservations:
    """Lines (ρ, φ) seen from the origin, each with a 2 m segment centred on its foot point."""
    z = np.array(lines, dtype=float).reshape(-1, 2)
    ends = []
    for rho, phi in z:
        n, d = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
        ends.append([rho * n - d, rho * n + d])
    return LineObservations(stamp, z, np.tile(R, (len(z), 1, 1)), np.array(ends).reshape(-1, 2, 2))


def keeper(min_observations: int, timeout: int = 3) -> MapKeeper:
    config = load_config(
        None,
        {"map": {"min_observations": min_observations, "tentative_timeout_steps": timeout}},
    )
    return MapKeeper(config, ObserverLimits(0.5, 5), AssociationCounts())


def still_state() -> JointState:
    return JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-4, 1e-4, 1e-5]))


def test_a_line_is_tentative_until_its_kth_sighting_then_confirmed_and_updated() -> None:
    mapper, state = keeper(3), still_state()
    wall = (2.0, 0.3)
    assert mapper.new_lines(state, sighting(0.0, wall), [0], step=0) == []
    # In x and P from the first sighting, but tentative.
    assert state.n_features == 1 and not state.features[0].confirmed
    assert state.features[0].observed == 1
    fid = state.features[0].id
    var_before = state.feature_covariances([0])[0].copy()

    assert mapper.new_lines(state, sighting(1.0, wall), [0], step=1) == []
    info = state.features[0]
    assert (info.observed, info.confirmed, info.last_seen_step) == (2, False, 1)
    # Sightings before the k-th only count: no update.
    np.testing.assert_array_equal(state.feature_covariances([0])[0], var_before)

    assert mapper.new_lines(state, sighting(2.0, wall), [0], step=2) == [fid]
    info = state.features[0]
    assert (info.observed, info.confirmed) == (3, True)
    assert state.n_features == 1  # the same feature, not a duplicate
    # The confirming sighting is its first update: its uncertainty shrinks.
    assert np.trace(state.feature_covariances([0])[0]) < np.trace(var_before)


def test_a_different_line_starts_its_own_count() -> None:
    mapper, state = keeper(2), still_state()
    mapper.new_lines(state, sighting(0.0, (2.0, 0.3)), [0], step=0)
    mapper.new_lines(state, sighting(1.0, (4.0, -1.5)), [0], step=1)
    assert state.n_features == 2
    assert [f.confirmed for f in state.features] == [False, False]
    assert [f.observed for f in state.features] == [1, 1]


def test_unseen_tentatives_time_out_and_seen_ones_stay() -> None:
    mapper, state = keeper(5, timeout=3), still_state()
    mapper.new_lines(state, sighting(0.0, (2.0, 0.3), (4.0, -1.5)), [0, 1], step=0)
    for step in (1, 2, 3):
        mapper.new_lines(state, sighting(float(step), (2.0, 0.3)), [0], step=step)
        mapper.drop_stale_tentatives(state, step)
    # The second line was last seen at step 0: at step 3 it is 3 steps old and leaves x, P.
    assert state.n_features == 1
    assert state.dim == 3 + 2
    assert state.features[0].observed == 4 and not state.features[0].confirmed
    np.testing.assert_allclose(state.feature_values([0])[0], [2.0, 0.3], atol=0.05)


def test_min_observations_one_confirms_at_once_and_points_never_wait() -> None:
    mapper, state = keeper(1), still_state()
    ids = mapper.new_lines(state, sighting(0.0, (2.0, 0.3)), [0], step=0)
    assert ids == [state.features[0].id] and state.features[0].confirmed
    assert state.indices_of_kind(FeatureKind.LINE, confirmed=True).tolist() == [0]
    # The tentative stage is for lines only: points enter confirmed even with k = 3.
    mapper, state = keeper(3), still_state()
    points = PointObservations(0.0, np.array([[2.0, 0.1]]), R[None].copy())
    mapper.add_points(state, points, [0], step=0)
    assert state.features[0].kind == FeatureKind.POINT and state.features[0].confirmed


def test_extents_grown_in_one_batch_are_those_grown_one_by_one() -> None:
    rng = np.random.default_rng(11)
    n = 12
    lines = np.column_stack([rng.uniform(0.5, 6.0, n), rng.uniform(-np.pi, np.pi, n)])
    state = JointState(rng.normal(0.0, 1.0, 3), np.eye(3) * 1e-3)
    state.augment(lines, np.tile(np.eye(2) * 1e-4, (n, 1, 1)), FeatureKind.LINE)
    for j in range(0, n, 2):  # half of them already have an extent
        state.features[j].extent = rng.normal(0.0, 3.0, (2, 2))
    obs = LineObservations(
        stamp=0.0,
        lines=lines[:8],
        covariances=np.tile(np.eye(2) * 1e-4, (8, 1, 1)),
        endpoints=rng.normal(0.0, 3.0, (8, 2, 2)),
    )
    # Distinct features, then one feature grown twice.
    for pairs in ([(i, (3 * i + 1) % n) for i in range(8)], [(0, 4), (1, 4), (2, 5)]):
        batched, single = state.copy(), state.copy()
        grow_extents(batched, obs, pairs)
        for i, j in pairs:
            grow_extent(single, j, transform_points(single.pose, obs.endpoints[i]))
        for j, (a, b) in enumerate(zip(batched.features, single.features, strict=True)):
            if j not in {j for _, j in pairs}:
                assert a.extent is state.features[j].extent  # untouched
            np.testing.assert_array_equal(a.extent, b.extent)
            assert b.extent is not None or j not in {j for _, j in pairs}
