"""The over-buildings benchmark's metrics on hand-made cases: RPE over distance, the share of
steps inside the NEES bound, duplicate walls (a known copy), loop closures (a known revisit)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lineslam.evaluate import (
    LineSightings,
    LoopClosureCounter,
    anchor_to_start,
    duplicate_fraction,
    duplicate_walls,
    nees_inside_fraction,
    path_lengths,
    reference_duplicates,
    rpe_over_distance,
)
from lineslam.features.base import FeatureKind
from lineslam.geometry import compose, inverse, transform_points
from lineslam.slam.telemetry import MapSnapshot


def _straight(n: int, step: float) -> np.ndarray:
    return np.column_stack([np.arange(n) * step, np.zeros(n), np.zeros(n)])


def _lines_map(values: list[tuple[float, float]], extents: list[tuple[float, float]], sigma: float):
    """Lines (ρ, φ) with observed extents given as (t0, t1) along each line's direction."""
    vals = np.array(values, dtype=float)
    ext = []
    for (rho, phi), (t0, t1) in zip(vals, extents, strict=True):
        n = np.array([np.cos(phi), np.sin(phi)])
        d = np.array([-np.sin(phi), np.cos(phi)])
        ext.append([rho * n + t0 * d, rho * n + t1 * d])
    k = len(values)
    return MapSnapshot(
        ids=np.arange(10, 10 + k),
        kinds=np.full(k, int(FeatureKind.LINE)),
        values=vals,
        covariances=np.tile(np.diag([sigma**2, (sigma / 5.0) ** 2]), (k, 1, 1)),
        extents=np.array(ext),
        observed=np.full(k, 3),
        truth_ids=np.full(k, -1),
    )


def test_path_lengths_accumulate_steps() -> None:
    np.testing.assert_allclose(path_lengths(_straight(4, 0.5)), [0.0, 0.5, 1.0, 1.5])


def test_rpe_is_zero_for_a_rigidly_moved_trajectory() -> None:
    ref = _straight(50, 0.5)
    moved = np.array([compose([3.0, -1.0, 0.7], p) for p in ref])
    out = rpe_over_distance(moved, ref, 10.0)
    assert out["rpe_trans_m"] == pytest.approx(0.0, abs=1e-9)
    assert out["pairs"] == 30  # pose i pairs with i + 20 (10 m at 0.5 m a step)


def test_rpe_of_a_scale_error_is_the_scale_times_the_distance() -> None:
    ref = _straight(50, 0.5)
    est = _straight(50, 0.5 * 1.02)  # 2 % too long: 0.2 m over every 10 m
    out = rpe_over_distance(est, ref, 10.0)
    assert out["rpe_trans_m"] == pytest.approx(0.2, rel=1e-6)
    assert out["rpe_rot_deg"] == pytest.approx(0.0, abs=1e-9)


def test_rpe_without_a_long_enough_path_has_no_pairs() -> None:
    out = rpe_over_distance(_straight(5, 0.5), _straight(5, 0.5), 10.0)
    assert out["pairs"] == 0 and np.isnan(out["rpe_trans_m"])


def test_nees_inside_fraction_counts_steps_under_the_bound() -> None:
    ref = np.zeros((4, 3))
    cov = np.tile(np.eye(3), (4, 1, 1))
    bound = chi2.ppf(0.99, 3)
    # NEES = |e|²: two steps inside the bound, one just outside, one far outside.
    est = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.sqrt(bound) + 0.01, 0, 0], [10, 0, 0]])
    out = nees_inside_fraction(est, cov, ref, 0.99)
    assert out["inside_fraction"] == pytest.approx(0.5)
    assert out["steps"] == 4


def test_anchor_to_start_moves_the_reference_onto_the_first_pose() -> None:
    ref = _straight(5, 1.0)
    start = np.array([2.0, 3.0, np.pi / 2])
    out = anchor_to_start(ref, start)
    np.testing.assert_allclose(out[0], start, atol=1e-12)
    np.testing.assert_allclose(out[-1], [2.0, 7.0, np.pi / 2], atol=1e-12)


def test_a_known_duplicate_is_found_and_distinct_walls_are_not() -> None:
    snap = _lines_map(
        [
            (2.0, 0.0),  # a wall ...
            (2.01, 0.0),  # ... its copy, 1 cm away, overlapping: a duplicate
            (2.01, 0.0),  # the same line, but a different stretch (no overlap): not one
            (3.0, 0.0),  # a parallel wall 1 m away: not one
            (2.0, np.pi / 2),  # a perpendicular wall: not one
        ],
        [(0.0, 4.0), (1.0, 3.0), (10.0, 12.0), (0.0, 4.0), (0.0, 4.0)],
        sigma=0.02,
    )
    assert duplicate_walls(snap, 2.0) == [(10, 11)]
    assert duplicate_fraction(snap, duplicate_walls(snap, 2.0)) == pytest.approx(1 / 5)


def test_a_duplicate_across_the_two_charts_of_a_line_is_found() -> None:
    # ρ ≈ 0: (0.01, 0) and (0.005, π) are the same line seen with opposite normals.
    snap = _lines_map([(0.01, 0.0), (0.005, np.pi)], [(0.0, 2.0), (-2.0, 0.0)], sigma=0.02)
    assert duplicate_walls(snap, 2.0) == [(10, 11)]


def test_an_overconfident_copy_shows_only_with_a_floor() -> None:
    snap = _lines_map([(2.0, 0.0), (2.08, 0.0)], [(0.0, 4.0), (0.0, 4.0)], sigma=0.005)
    assert duplicate_walls(snap, 2.0) == []
    assert duplicate_walls(snap, 2.0, floor=(0.1, np.deg2rad(2.0))) == [(10, 11)]


def _correlated(snap: MapSnapshot, shared_sigma: float, own_sigma: float) -> MapSnapshot:
    """The same lines, each with a shared error (one pose placed them all: σ ``shared_sigma``
    on ρ, a fifth of it on φ, fully correlated across lines) plus its own (``own_sigma``)."""
    k = len(snap)
    shared = np.diag([shared_sigma**2, (shared_sigma / 5.0) ** 2])
    own = np.diag([own_sigma**2, (own_sigma / 5.0) ** 2])
    joint = np.kron(np.ones((k, k)), shared) + np.kron(np.eye(k), own)
    return MapSnapshot(
        ids=snap.ids,
        kinds=snap.kinds,
        values=snap.values,
        covariances=np.tile(shared + own, (k, 1, 1)),
        extents=snap.extents,
        observed=snap.observed,
        truth_ids=snap.truth_ids,
        joint_covariance=joint,
    )


def test_two_parallel_walls_placed_by_one_uncertain_pose_are_not_a_duplicate_jointly() -> None:
    # A corridor's two faces of a recess 0.3 m apart, both 1 m uncertain (far from the
    # origin) through the same pose error, each known to 2 cm relative to the other's place.
    snap = _correlated(
        _lines_map([(20.0, 0.0), (20.3, 0.0)], [(0.0, 4.0), (0.0, 4.0)], sigma=0.0),
        shared_sigma=1.0,
        own_sigma=0.02,
    )
    assert duplicate_walls(snap, 2.0) == [(10, 11)]  # the marginals cannot tell them apart
    assert duplicate_walls(snap, 2.0, joint=True) == []  # 0.3 m is ~10σ of the separation


def test_a_known_duplicate_is_found_jointly_whatever_the_correlation() -> None:
    for shared in (0.0, 1.0):
        snap = _correlated(
            _lines_map([(20.0, 0.0), (20.02, 0.0)], [(0.0, 4.0), (1.0, 3.0)], sigma=0.0),
            shared_sigma=shared,
            own_sigma=0.02,
        )
        assert duplicate_walls(snap, 2.0, joint=True) == [(10, 11)]
        assert duplicate_walls(snap, 2.0) == [(10, 11)]


def test_the_joint_test_uses_the_cross_terms_in_the_other_chart_too() -> None:
    # ρ ≈ 0: one line written (0.01, 0) and (0.005, π). Their shared error enters the two
    # charts with opposite signs on ρ, so the difference of ρ_a and −ρ_b doubles it.
    base = _lines_map([(0.01, 0.0), (0.005, np.pi)], [(0.0, 2.0), (-2.0, 0.0)], sigma=0.0)
    snap = _correlated(base, shared_sigma=1.0, own_sigma=0.002)
    assert duplicate_walls(snap, 2.0, joint=True) == [(10, 11)]
    far = _correlated(
        _lines_map([(0.01, 0.0), (0.2, np.pi)], [(0.0, 2.0), (-2.0, 0.0)], sigma=0.0),
        shared_sigma=0.05,
        own_sigma=0.002,
    )
    # 0.21 m apart (ρ_a + ρ_b) against a σ of the difference ≈ 2 × 0.05 m: 2.1σ, not a copy.
    assert duplicate_walls(far, 2.0, joint=True) == []


def test_the_joint_test_needs_the_joint_covariance() -> None:
    snap = _lines_map([(2.0, 0.0), (2.01, 0.0)], [(0.0, 4.0), (0.0, 4.0)], sigma=0.02)
    with pytest.raises(ValueError, match="joint_covariance"):
        duplicate_walls(snap, 2.0, joint=True)


def _seen_from(pose: np.ndarray, world_segment: np.ndarray) -> np.ndarray:
    """A world segment's end points in the frame of a robot at ``pose``."""
    return transform_points(inverse(pose)[0], np.asarray(world_segment, dtype=float))


#: Reference poses of three steps (the robot drives along and turns a little).
REF = np.array([[0.0, 0.0, 0.0], [2.0, 0.5, 0.1], [4.0, -0.3, -0.2]])


def test_a_copy_the_filter_placed_two_metres_from_its_twin_is_one_wall_by_the_reference() -> None:
    # One wall x = 6, y ∈ [0, 4], seen at steps 0 and 1 (feature 10) and at step 2 (feature
    # 11, a revisit not recognized: the filter put it 2 m away and is sure of both).
    wall = np.array([[6.0, 0.0], [6.0, 4.0]])
    snap = _lines_map([(6.0, 0.0), (8.0, 0.0)], [(0.0, 4.0), (0.5, 3.5)], sigma=0.02)
    sightings = {
        10: [(0, _seen_from(REF[0], wall)), (1, _seen_from(REF[1], wall))],
        11: [(2, _seen_from(REF[2], wall[:, :] + [[0.0, 0.5], [0.0, -0.5]]))],
    }
    assert duplicate_walls(snap, 2.0) == []  # the filter's map does not show it
    assert reference_duplicates(snap, sightings, REF) == [(10, 11)]


def test_two_parallel_walls_are_not_one_by_the_reference_however_uncertain_the_map() -> None:
    # Two walls 0.3 m apart (a recess), mapped far from the origin with σ 1 m each: the
    # marginal test counts them, the reference-placed sightings are 0.3 m apart.
    near, far = np.array([[6.0, 0.0], [6.0, 4.0]]), np.array([[6.3, 0.0], [6.3, 4.0]])
    snap = _lines_map([(6.0, 0.0), (6.3, 0.0)], [(0.0, 4.0), (0.0, 4.0)], sigma=1.0)
    sightings = {10: [(0, _seen_from(REF[0], near))], 11: [(1, _seen_from(REF[1], far))]}
    assert duplicate_walls(snap, 2.0) == [(10, 11)]
    assert reference_duplicates(snap, sightings, REF) == []
    # ... nor are collinear pieces side by side, or a wall and one 3° to it.
    beside = np.array([[6.0, 4.5], [6.0, 7.0]])
    sightings[11] = [(1, _seen_from(REF[1], beside))]
    assert reference_duplicates(snap, sightings, REF) == []
    turned = np.array([[6.0, 0.0], [6.0 + 4.0 * np.tan(np.deg2rad(3.0)), 4.0]])
    sightings[11] = [(1, _seen_from(REF[1], turned))]
    assert reference_duplicates(snap, sightings, REF) == []
    # A step without a reference pose places nothing.
    sightings[11] = [(1, _seen_from(REF[1], near))]
    assert reference_duplicates(snap, sightings, REF) == [(10, 11)]
    unknown = REF.copy()
    unknown[1] = np.nan
    assert reference_duplicates(snap, sightings, unknown) == []


def test_line_sightings_keep_updates_creations_and_tentative_sightings_by_feature() -> None:
    from types import SimpleNamespace

    from lineslam.records import LineObservations

    ends = np.arange(3 * 4, dtype=float).reshape(3, 2, 2)
    lines = LineObservations(0.0, np.zeros((3, 2)), np.zeros((3, 2, 2)), ends)
    log = LineSightings()
    # Observation 3 is a point (lines come first in the associations): not a line sighting.
    log.add(
        SimpleNamespace(
            observations=lines,
            associations=np.array([[0, 7], [3, 9]]),
            line_sightings=np.array([[1, 8], [2, 7]]),
        )
    )
    log.add(SimpleNamespace(observations=None, associations=np.zeros((0, 2), dtype=int)))
    log.add(
        SimpleNamespace(
            observations=lines,
            associations=np.array([[2, 8]]),
            line_sightings=np.zeros((0, 2), dtype=int),
        )
    )
    assert sorted(log.by_feature) == [7, 8]
    assert [(k, e.tolist()) for k, e in log.by_feature[7]] == [
        (0, ends[0].tolist()),
        (0, ends[2].tolist()),
    ]
    assert [k for k, _ in log.by_feature[8]] == [0, 2]
    assert log.steps == 3


def test_every_sighting_of_a_simulated_run_is_kept_and_it_maps_each_wall_once() -> None:
    from lineslam.config import load_config
    from lineslam.evaluate import truth_at_steps
    from lineslam.jobs.runner import run
    from lineslam.sim import SimulatedSource

    cfg = load_config(None, {"sim": {"laps": 1.0}, "map": {"min_observations": 3}})
    log = LineSightings()
    result = run(SimulatedSource(cfg.sim), cfg, source_kind="sim", on_step=log.add)
    lines = result.map.kinds == FeatureKind.LINE
    assert lines.sum() > 10 and log.steps == result.steps
    # Each confirmed line's sightings — the tentative ones included — are all there.
    kept = [len(log.by_feature.get(int(i), [])) for i in result.map.ids[lines]]
    assert kept == result.map.observed[lines].tolist()
    assert reference_duplicates(result.map, log.by_feature, truth_at_steps(result)) == []
    # Two features standing for one true wall would be found: give one's sightings to another.
    a, b = (int(i) for i in result.map.ids[lines][:2])
    log.by_feature[b] = log.by_feature[a]
    assert (a, b) in reference_duplicates(result.map, log.by_feature, truth_at_steps(result))


def test_a_group_of_three_copies_counts_two_redundant_lines() -> None:
    snap = _lines_map([(2.0, 0.0)] * 3 + [(5.0, 0.0)], [(0.0, 4.0)] * 4, sigma=0.02)
    pairs = duplicate_walls(snap, 2.0)
    assert len(pairs) == 3
    assert duplicate_fraction(snap, pairs) == pytest.approx(2 / 4)


def test_a_known_loop_closure_is_counted_once() -> None:
    counter = LoopClosureCounter(gap_s=30.0)
    assert counter.add(0.0, [1, 2]) == 0
    for t in np.arange(1.0, 40.0):  # feature 2 stays in view, feature 1 leaves
        assert counter.add(float(t), [2]) == 0
    assert counter.add(45.0, [1, 2]) == 1  # feature 1 last seen 45 s ago: a revisit
    assert counter.add(46.0, [1]) == 0  # seen 1 s ago: no longer a revisit
    assert (counter.closures, counter.steps) == (1, 1)
