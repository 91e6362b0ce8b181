"""The revisit search (slam/revisit.py): old walls found again despite a pose error the filter
does not know about, and no closure from walls that are all parallel."""

from __future__ import annotations

import numpy as np

from lineslam.config import load_config
from lineslam.features.base import FeatureKind
from lineslam.features.lines import LineModel
from lineslam.records import LineObservations
from lineslam.slam.associate import Association, chi2_threshold, compatibility
from lineslam.slam.revisit import (
    close_loops,
    hypothesis_pose,
    old_lines_near,
    revisit_search,
    scan_support,
    search_pose_variances,
)
from lineslam.slam.state import JointState, pose_variance_added

TRUE_POSE = np.zeros(3)
ERROR = np.array([0.4, -0.3, np.deg2rad(3.0)])  # the estimate's error, ≫ its covariance


def _segment(line: np.ndarray, t0: float, t1: float) -> np.ndarray:
    rho, phi = line
    n, d = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    return np.array([rho * n + t0 * d, rho * n + t1 * d])


def _mapped_state(world: np.ndarray) -> JointState:
    """Walls mapped long ago (step 0) from the true pose; now the estimate is off by ERROR."""
    state = JointState(TRUE_POSE, np.diag([1e-4, 1e-4, 1e-6]))
    r = np.tile(np.diag([0.01**2, np.deg2rad(0.3) ** 2]), (len(world), 1, 1))
    extents = [_segment(w, -2.0, 2.0) for w in world]
    state.augment(world, r, FeatureKind.LINE, step=0, extents=extents)
    state.x[:3] = TRUE_POSE + ERROR
    state.P[:3, :3] = np.diag([0.05**2, 0.05**2, np.deg2rad(1.0) ** 2])
    return state


def _observed(world: np.ndarray) -> LineObservations:
    """The same walls seen from the true pose (robot frame = world frame here)."""
    z, _, _ = LineModel().predict(TRUE_POSE, world)
    return LineObservations(
        stamp=100.0,
        lines=z,
        covariances=np.tile(np.diag([0.01**2, np.deg2rad(0.3) ** 2]), (len(world), 1, 1)),
        endpoints=np.array([_segment(w, -1.5, 1.5) for w in world]),
    )


def _config(**extra: object):
    assoc = {"revisit": True, "revisit_after_steps": 50, **extra}
    return load_config(None, {"association": assoc})


def test_old_walls_outside_their_gates_are_found_again_jointly() -> None:
    world = np.array([[2.0, 0.0], [3.0, np.pi / 2], [1.5, np.pi]])
    state, obs = _mapped_state(world), _observed(world)
    compat = compatibility(state, FeatureKind.LINE, obs.lines, obs.covariances)
    # Each wall is far outside its ordinary gate: nearest neighbour would map copies.
    assert np.all(np.diag(compat.d2) > chi2_threshold(0.999, 2))
    found = revisit_search(state, obs, [0, 1, 2], step=100, config=_config())
    assert sorted(found.pairs) == [(0, 0), (1, 1), (2, 2)]


def test_recently_seen_walls_are_not_searched_again() -> None:
    world = np.array([[2.0, 0.0], [3.0, np.pi / 2], [1.5, np.pi]])
    state, obs = _mapped_state(world), _observed(world)
    assert revisit_search(state, obs, [0, 1, 2], step=10, config=_config()).pairs == []


def test_parallel_walls_alone_do_not_close_a_loop() -> None:
    world = np.array([[2.0, 0.0], [1.5, np.pi], [4.0, 0.0]])  # all along y: x is fixed only
    state, obs = _mapped_state(world), _observed(world)
    assert revisit_search(state, obs, [0, 1, 2], step=100, config=_config()).pairs == []


def test_old_lines_near_keeps_old_lines_whose_extent_comes_within_the_radius() -> None:
    rng = np.random.default_rng(3)
    world = np.column_stack([rng.uniform(0.5, 8.0, 40), rng.uniform(-np.pi, np.pi, 40)])
    state = _mapped_state(world)
    for j, info in enumerate(state.features):
        info.last_seen_step = int(rng.integers(0, 100))
        if j % 7 == 0:
            info.extent = None
    radius = 4.0
    near = old_lines_near(state, step=100, after_steps=50, radius_m=radius).tolist()
    xy = state.pose[:2]
    expected = []
    for j, info in enumerate(state.features):
        if info.extent is None or 100 - info.last_seen_step < 50:
            continue
        a, b = info.extent
        # Distance from the robot to the segment, by dense sampling (a brute-force reference).
        samples = a + np.linspace(0.0, 1.0, 20001)[:, None] * (b - a)
        if np.hypot(*(samples - xy).T).min() <= radius:
            expected.append(j)
    assert near == expected
    assert near  # the draw has some of each
    assert len(near) < len(state.features)


def test_the_inflated_search_leaves_the_state_exactly_as_it_was() -> None:
    world = np.array([[2.0, 0.0], [3.0, np.pi / 2], [1.5, np.pi]])
    state, obs = _mapped_state(world), _observed(world)
    p0, x0 = state.P.copy(), state.x.copy()
    extra = np.array([0.3**2, 0.3**2, np.deg2rad(5.0) ** 2])
    with pose_variance_added(state, extra):
        inside = compatibility(state, FeatureKind.LINE, obs.lines, obs.covariances)
    probe = state.copy()
    probe.P[:3, :3] += np.diag(extra)
    reference = compatibility(probe, FeatureKind.LINE, obs.lines, obs.covariances)
    np.testing.assert_array_equal(inside.d2, reference.d2)
    plain = compatibility(state, FeatureKind.LINE, obs.lines, obs.covariances)
    assert np.all(inside.d2 < plain.d2)  # the inflation took effect inside the block
    np.testing.assert_array_equal(state.P, p0)
    np.testing.assert_array_equal(state.x, x0)
    revisit_search(state, obs, [0, 1, 2], step=100, config=_config())
    np.testing.assert_array_equal(state.P, p0)


# -- verification of a hypothesis before it is applied -----------------------------------------

WORLD = np.array([[2.0, 0.0], [3.0, np.pi / 2], [1.5, np.pi]])


def _short_segments_off_the_extents(world: np.ndarray) -> LineObservations:
    """A false closure: short segments on the old walls' lines (so their (ρ, φ) agree under
    the inflated pose covariance) but 1.2 m beyond each wall's mapped extent, where the
    extent gate of the search (1 m + 2σ) still lets them pair."""
    obs = _observed(world)
    return LineObservations(
        stamp=obs.stamp,
        lines=obs.lines,
        covariances=obs.covariances,
        endpoints=np.array([_segment(w, 3.2, 3.6) for w in world]),
    )


def test_hypothesis_pose_recovers_the_pose_the_walls_imply() -> None:
    state, obs = _mapped_state(WORLD), _observed(WORLD)
    pose, chi2 = hypothesis_pose(state, obs, [(0, 0), (1, 1), (2, 2)])
    np.testing.assert_allclose(pose, TRUE_POSE, atol=1e-6)
    assert chi2 < 1e-6
    # A prior at the (wrong) current pose pulls it part of the way back.
    prior = hypothesis_pose(state, obs, [(0, 0), (1, 1), (2, 2)], np.diag([0.1, 0.1, 0.01]))[0]
    assert 0.0 < np.hypot(*prior[:2]) < np.hypot(*ERROR[:2])


def test_scan_support_wants_endpoints_on_the_line_and_the_segment_on_its_extent() -> None:
    state = _mapped_state(WORLD)
    on = _segment(WORLD[0], -1.0, 1.0)
    off_line = on + np.array([0.2, 0.0])  # 20 cm off the wall x = 2
    past_extent = _segment(WORLD[0], 3.0, 3.5)  # on the line, 1 m beyond its extent
    mask = scan_support(state, np.array([on, off_line, past_extent]), TRUE_POSE, 0.1, 0.5)
    assert mask.tolist() == [True, False, False]
    assert scan_support(state, np.array([on]), ERROR, 0.1, 0.5).tolist() == [False]


def test_a_true_closure_passes_the_verification() -> None:
    state, obs = _mapped_state(WORLD), _observed(WORLD)
    found = revisit_search(state, obs, [0, 1, 2], 100, _config(revisit_verify_gain_m=1.5))
    assert sorted(found.pairs) == [(0, 0), (1, 1), (2, 2)]
    assert found.verified


def test_a_false_closure_is_rejected_by_the_verification() -> None:
    state, obs = _mapped_state(WORLD), _short_segments_off_the_extents(WORLD)
    # Without the verification the search accepts it: the pairs are jointly compatible.
    plain = revisit_search(state, obs, [0, 1, 2], 100, _config())
    assert sorted(plain.pairs) == [(0, 0), (1, 1), (2, 2)] and plain.verified
    verify = _config(revisit_verify_gain_m=1.0, revisit_verify_gap_m=0.5)
    assert not revisit_search(state, obs, [0, 1, 2], 100, verify).verified
    # Placed 1.2 m beyond the extents is within a 1.5 m verification gap: accepted there.
    wide = _config(revisit_verify_gain_m=1.0, revisit_verify_gap_m=1.5)
    assert revisit_search(state, obs, [0, 1, 2], 100, wide).verified
    x0 = state.x.copy()
    assoc = Association(pairs=[], new=[0, 1, 2])
    assert close_loops(state, obs, assoc, 100, verify) == []
    np.testing.assert_array_equal(state.x, x0)  # nothing applied
    assert assoc.new == [0, 1, 2]  # mapped as new walls, as without the revisit search


def test_the_verification_gain_is_measured_in_metres_of_scan() -> None:
    state, obs = _mapped_state(WORLD), _observed(WORLD)  # 3 segments of 3 m on the old walls
    assert revisit_search(state, obs, [0, 1, 2], 100, _config(revisit_verify_gain_m=8.5)).verified
    assert not revisit_search(
        state, obs, [0, 1, 2], 100, _config(revisit_verify_gain_m=9.5)
    ).verified


# -- the pose σ scaled at revisit time (revisit_sigma_scale) -------------------------------------


def test_the_search_variances_scale_the_filters_own_sigma_on_top_of_the_fixed_one() -> None:
    state = _mapped_state(WORLD)
    fixed = search_pose_variances(state, _config())
    np.testing.assert_array_equal(fixed, [0.5**2, 0.5**2, np.deg2rad(5.0) ** 2])
    own = np.diag(state.pose_covariance)
    scaled = search_pose_variances(state, _config(revisit_sigma_scale=4.0))
    np.testing.assert_allclose(scaled, fixed + 15.0 * own, rtol=1e-12)
    # Only the fixed σ off: the robot's σ exactly ×4.
    bare = search_pose_variances(
        state,
        _config(revisit_sigma_scale=4.0, revisit_sigma_xy_m=0.0, revisit_sigma_theta_deg=0.0),
    )
    np.testing.assert_allclose(np.sqrt(own + bare), 4.0 * np.sqrt(own), rtol=1e-12)


def test_a_pose_error_beyond_the_fixed_sigma_is_found_with_the_filters_sigma_scaled() -> None:
    # The error (0.4, -0.3 m, 3°) is 8σ of the filter's 5 cm / 1°; the fixed σ is off.
    no_fixed = {"revisit_sigma_xy_m": 0.0, "revisit_sigma_theta_deg": 0.0}
    state, obs = _mapped_state(WORLD), _observed(WORLD)
    assert revisit_search(state, obs, [0, 1, 2], 100, _config(**no_fixed)).pairs == []
    found = revisit_search(
        state, obs, [0, 1, 2], 100, _config(revisit_sigma_scale=10.0, **no_fixed)
    )
    assert sorted(found.pairs) == [(0, 0), (1, 1), (2, 2)]
    # Verified with the same scaled prior: the implied pose puts the scan back on the walls.
    verified = revisit_search(
        state,
        obs,
        [0, 1, 2],
        100,
        _config(revisit_sigma_scale=10.0, revisit_verify_gain_m=8.5, **no_fixed),
    )
    assert verified.pairs and verified.verified


def test_scaling_the_sigma_does_not_make_parallel_walls_close_a_loop() -> None:
    world = np.array([[2.0, 0.0], [1.5, np.pi], [4.0, 0.0]])
    state, obs = _mapped_state(world), _observed(world)
    wide = _config(revisit_sigma_scale=10.0)
    assert revisit_search(state, obs, [0, 1, 2], step=100, config=wide).pairs == []


def test_walls_beyond_the_view_range_are_searched_within_the_revisit_radius() -> None:
    far = np.array([[11.0, 0.0], [12.0, np.pi / 2], [10.5, np.pi]])  # extents ≥ 10.5 m away
    state, obs = _mapped_state(far), _observed(far)
    assert old_lines_near(state, 100, 50, 8.0).size == 0
    assert revisit_search(state, obs, [0, 1, 2], 100, _config()).pairs == []  # view range 8 m
    found = revisit_search(state, obs, [0, 1, 2], 100, _config(revisit_radius_m=15.0))
    assert sorted(found.pairs) == [(0, 0), (1, 1), (2, 2)]
