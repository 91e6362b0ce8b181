"""Duplicate-line fusion (slam/fuse.py) on hand-made maps: which pairs are fused, and what the
fusion does to x, P and the survivor's bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.config import Config
from lineslam.features.base import FeatureKind
from lineslam.geometry import observe_line, wrap_angle
from lineslam.slam.fuse import (
    Duplicate,
    FuseSettings,
    find_duplicates,
    fuse,
    fuse_duplicates,
    jointly_compatible,
    pair_distances,
)
from lineslam.slam.state import JointState, constrain_features

WALL_R = np.diag([0.02**2, np.deg2rad(0.5) ** 2])


def _segment(line: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """World endpoints of the part t ∈ [t0, t1] of a line (t along its direction)."""
    rho, phi = line
    n, d = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    return np.array([rho * n + t0 * d, rho * n + t1 * d])


def _add(state: JointState, z: np.ndarray, extent: tuple[float, float], step: int = 0) -> int:
    """Augment one line observed as z from the current pose; its extent along the new line."""
    (fid,) = state.augment(np.array([z]), np.array([WALL_R]), FeatureKind.LINE, step)
    j = state.index_of(fid)
    state.features[j].extent = _segment(state.feature_values([j])[0], *extent)
    return fid


def drifted_copy(
    offset_rho: float = 0.0, drift: tuple[float, float] = (0.2, 2.0), error_scale: float = 1.0
) -> tuple[JointState, np.ndarray]:
    """A wall mapped at the start, then seen again after 6 m of motion with σ ``drift`` (m, °)
    whose real error (0.1 m, 1° times ``error_scale``) that covariance covers: the second
    sighting becomes a copy. ``offset_rho`` moves the second wall (a distinct parallel wall
    instead of a copy)."""
    wall = np.array([4.0, 0.4])
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([1e-4, 1e-4, 1e-6]))
    _add(state, observe_line(state.pose, wall)[0], (-1.0, 3.0))
    q = np.diag([drift[0] ** 2, drift[0] ** 2, np.deg2rad(drift[1]) ** 2])
    state.predict(np.array([6.0, 0.0, 0.3]), q)
    true_pose = state.pose + error_scale * np.array([0.1, -0.05, np.deg2rad(1.0)])
    seen = observe_line(true_pose, wall + np.array([offset_rho, 0.0]))[0]
    _add(state, seen, (0.0, 4.0), step=40)
    return state, wall


def independent_lines(rhos: list[float], phi: float = 0.5, sigma_rho: float = 0.05) -> JointState:
    """Lines (ρ_i, φ) with independent covariances diag(σ_ρ², (0.2°)²), overlapping extents."""
    state = JointState([0.0, 0.0, 0.0])  # a perfectly known pose: the lines are independent
    r = np.diag([sigma_rho**2, np.deg2rad(0.2) ** 2])
    for i, rho in enumerate(rhos):
        (fid,) = state.augment(np.array([[rho, phi]]), np.array([r]), FeatureKind.LINE, i)
        state.features[state.index_of(fid)].extent = _segment(np.array([rho, phi]), 0.0, 2.0)
    return state


def _is_symmetric_psd(p: np.ndarray) -> bool:
    return bool(np.allclose(p, p.T, atol=1e-12) and np.linalg.eigvalsh(p).min() > -1e-12)


def test_a_copy_made_after_drift_is_fused_into_the_older_line() -> None:
    state, wall = drifted_copy()
    before = state.feature_covariances([0])[0]
    found = find_duplicates(state, FuseSettings())
    assert [(d.a, d.b) for d in found] == [(0, 1)]
    older, observed = state.features[0].id, state.features[0].observed
    fused = fuse(state, jointly_compatible(state, found, FuseSettings()))
    assert fused == [1]
    assert [f.id for f in state.features] == [older]
    assert state.features[0].observed == observed + 1
    assert state.features[0].last_seen_step == 40
    assert _is_symmetric_psd(state.P)
    # Conditioning never enlarges a covariance: before − after is PSD.
    after = state.feature_covariances([0])[0]
    assert np.linalg.eigvalsh(before - after).min() > -1e-12
    # The survivor's extent covers both copies' (along the wall: 3 m and 4 m, overlapping).
    ends = np.asarray(state.features[0].extent)
    assert np.linalg.norm(ends[1] - ends[0]) > 4.0
    assert np.allclose(state.feature_values([0])[0], wall, atol=0.05)


def test_fusion_moves_the_robot_too_since_the_copy_was_tied_to_it() -> None:
    """The copy is correlated with the current pose: fusing it corrects the drift (a loop
    closure), and the pose covariance shrinks."""
    state, _ = drifted_copy()
    pose, cov = state.pose, state.pose_covariance
    fuse(state, find_duplicates(state, FuseSettings()))
    assert not np.allclose(state.pose, pose)
    assert np.trace(state.pose_covariance) < np.trace(cov)


def test_constraint_update_equals_the_dense_kalman_formula() -> None:
    state, _ = drifted_copy()
    x, p = state.x.copy(), state.P.copy()
    d2, sign = pair_distances(state, np.array([0]), np.array([1]))
    h = np.zeros((2, state.dim))
    h[:, 3:5] = np.eye(2)
    h[:, 5:7] = -np.diag([sign[0], 1.0])
    r = np.diag([1e-4, 2e-4])
    v = -(h @ x)
    s = h @ p @ h.T + r
    gain = p @ h.T @ np.linalg.inv(s)
    assert d2[0] == pytest.approx(float(v @ np.linalg.solve(h @ p @ h.T, v)))
    report = constrain_features(
        state, ([0], [1]), v[None], np.stack([h[:, 3:5][None], h[:, 5:7][None]]), r[None]
    )
    assert np.allclose(state.x, x + gain @ v, atol=1e-12)
    assert np.allclose(state.P, p - gain @ s @ gain.T, atol=1e-12)
    assert report.dof == 2 and report.nis == pytest.approx(float(v @ np.linalg.solve(s, v)))


def test_two_parallel_walls_half_a_metre_apart_are_not_fused() -> None:
    """With the robot localized to 5 cm / 0.5°, a wall 0.5 m beside the mapped one is another
    wall (a copy made with that pose error still is one)."""
    drift, error = (0.05, 0.5), 0.3
    copy, _ = drifted_copy(drift=drift, error_scale=error)
    assert len(find_duplicates(copy, FuseSettings())) == 1
    state, _ = drifted_copy(offset_rho=0.5, drift=drift, error_scale=error)
    assert find_duplicates(state, FuseSettings()) == []
    assert fuse_duplicates(state, 0, _config(), closed=True) == []
    assert state.n_features == 2
    # Nor two parallel walls with independent, well-known lines (a corridor's two sides).
    assert find_duplicates(independent_lines([5.0, 5.5], sigma_rho=0.05), FuseSettings()) == []


def test_collinear_walls_with_a_gap_between_their_extents_are_not_fused() -> None:
    state = independent_lines([5.0, 5.01])
    state.features[1].extent = _segment(state.feature_values([1])[0], 3.0, 5.0)  # 1 m gap
    assert find_duplicates(state, FuseSettings(max_gap_m=0.5)) == []
    assert len(find_duplicates(state, FuseSettings(max_gap_m=1.5))) == 1


@pytest.mark.parametrize(
    ("first", "second"),
    [
        # A wall through the origin: the copy's ρ came out negative, so it is written the
        # other way (ρ ≥ 0, φ + π).
        ((0.01, 0.3), (0.02, float(wrap_angle(0.3 + np.pi + 0.005)))),
        # A wall whose normal points along ±π: φ wraps between the copies.
        ((5.0, np.pi - 0.004), (5.02, -np.pi + 0.004)),
    ],
)
def test_copies_across_the_sign_and_wrap_of_the_line_chart_are_fused(
    first: tuple[float, float], second: tuple[float, float]
) -> None:
    state = JointState([0.0, 0.0, 0.0], covariance=np.diag([0.01, 0.01, 1e-4]))
    for step, z in enumerate((first, second)):
        (fid,) = state.augment(np.array([z]), np.array([WALL_R]), FeatureKind.LINE, step)
        state.features[state.index_of(fid)].extent = _segment(np.array(z), -1.0, 1.0)
    found = find_duplicates(state, FuseSettings())
    assert len(found) == 1
    assert fuse(state, found) == [1]
    rho, phi = state.feature_values([0])[0]
    assert rho >= 0.0 and -np.pi < phi <= np.pi
    # The survivor is close to each copy, compared in that copy's chart.
    for z in (first, second):
        dphi = float(wrap_angle(phi - z[1]))
        flip = abs(dphi) > np.pi / 2
        signed, dphi = (-rho, float(wrap_angle(dphi - np.pi))) if flip else (rho, dphi)
        assert abs(signed - z[0]) < 0.03 and abs(dphi) < 0.01
    assert _is_symmetric_psd(state.P)


def test_lines_last_seen_at_the_same_step_are_two_walls() -> None:
    state = independent_lines([5.0, 5.01])
    state.features[1].seen(state.features[0].last_seen_step)
    assert find_duplicates(state, FuseSettings()) == []
    assert len(find_duplicates(state, FuseSettings(skip_seen_together=False))) == 1


def test_three_copies_of_one_wall_become_one_line() -> None:
    state = independent_lines([5.0, 5.03, 5.06])
    fused = fuse_duplicates(state, 0, _config(), closed=False)
    assert sorted(fused) == [1, 2]
    assert [f.id for f in state.features] == [0]
    assert state.feature_values([0])[0][0] == pytest.approx(5.03, abs=1e-3)
    assert state.feature_covariances([0])[0][0, 0] == pytest.approx(0.05**2 / 3, rel=1e-3)


def test_a_chain_of_pairwise_compatible_lines_is_not_fused_when_jointly_incompatible() -> None:
    """5.0 ~ 5.2 and 5.2 ~ 5.4 each pass (D² = 8 < 9.21), but 5.0, 5.2, 5.4 as one line do not
    (joint D² = 32 > χ²₄(0.99) = 13.3): only one of the two pairs is fused."""
    state = independent_lines([5.0, 5.2, 5.4])
    settings = FuseSettings(confidence=0.99)
    found = find_duplicates(state, settings)
    assert sorted((d.a, d.b) for d in found) == [(0, 1), (1, 2)]
    kept = jointly_compatible(state, found, settings)
    assert len(kept) == 1
    fuse(state, kept)
    assert state.n_features == 2


def test_fusion_runs_when_enabled_every_k_steps_and_after_a_closure() -> None:
    off = Config()
    assert fuse_duplicates(independent_lines([5.0, 5.01]), 0, off, closed=True) == []
    config = _config(every=10)
    assert fuse_duplicates(independent_lines([5.0, 5.01]), 7, config, closed=False) == []
    assert fuse_duplicates(independent_lines([5.0, 5.01]), 7, config, closed=True) == [1]
    assert fuse_duplicates(independent_lines([5.0, 5.01]), 20, config, closed=False) == [1]


def test_pairs_given_out_of_age_order_keep_the_oldest_line() -> None:
    state = independent_lines([5.0, 5.01])
    assert fuse(state, [Duplicate(1, 0, 1.0, 0.0)]) == [1]
    assert state.features[0].id == 0


def _config(every: int = 10) -> Config:
    return Config.model_validate({"association": {"fuse": True, "fuse_every_steps": every}})


def test_on_the_simulated_world_fusion_joins_only_copies_of_one_true_wall() -> None:
    """The simulator labels each line with its true wall: the default run keeps 2 duplicate
    lines; with fusion every line stands for a different wall, and the filter is as good."""
    from lineslam.evaluate import run_metrics
    from lineslam.jobs.runner import run
    from lineslam.sim.source import SimulatedSource
    from lineslam.slam.telemetry import Result

    def run_sim(fuse_on: bool) -> tuple[Result, list[int]]:
        config = Config.model_validate({"association": {"fuse": fuse_on}})
        fused: list[int] = []
        result = run(
            SimulatedSource(config.sim),
            config,
            source_kind="sim",
            on_step=lambda step: fused.extend(step.fused_feature_ids),
        )
        return result, fused

    plain, none = run_sim(False)
    fusing, fused = run_sim(True)
    assert none == []
    plain_truth = plain.map.truth_ids[plain.map.kinds == FeatureKind.LINE]
    truth = fusing.map.truth_ids[fusing.map.kinds == FeatureKind.LINE]
    assert len(set(plain_truth.tolist())) < plain_truth.size  # the plain run keeps copies
    assert fused and len(set(truth.tolist())) == truth.size  # one line per true wall
    assert set(truth.tolist()) == set(plain_truth.tolist())  # no wall lost
    before, after = run_metrics(plain), run_metrics(fusing)
    assert after["ate_rmse_m"] <= 1.05 * before["ate_rmse_m"]


def test_axis_neighbours_hold_every_pair_the_per_axis_gate_can_pass() -> None:
    from lineslam.slam.fuse import axis_neighbours, chart_differences

    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(2, 60))
        # normals crowded near the chart's seams (0, ±π/2, π) and a few lines of large σ
        phi = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], n) + rng.normal(0.0, 0.05, n)
        phi = np.pi - np.mod(np.pi - phi, 2 * np.pi)
        reach = np.abs(rng.normal(0.0, 0.02, n)) * (1.0 + 30.0 * (rng.random(n) < 0.1))
        floor = 0.01 * (trial % 2)
        ia, ib = np.triu_indices(n, 1)
        d, _ = chart_differences(
            np.column_stack([np.ones(n), phi])[ia], np.column_stack([np.ones(n), phi])[ib]
        )
        wanted = np.abs(d[:, 1]) <= reach[ia] + reach[ib] + floor
        fa, fb = axis_neighbours(phi, reach, floor)
        found = set(zip(fa.tolist(), fb.tolist(), strict=True))
        assert {(a, b) for a, b in zip(ia[wanted], ib[wanted], strict=True)} <= found
        assert len(found) == fa.size and np.all(fa < fb)  # no pair twice, a < b
        assert np.all(np.diff(fa * n + fb) > 0)  # np.triu_indices order
        if trial == 0:
            assert fa.size < ia.size  # it does prune


def test_axis_neighbours_fall_back_to_all_pairs_on_non_finite_input() -> None:
    from lineslam.slam.fuse import axis_neighbours

    fa, fb = axis_neighbours(np.array([0.1, np.nan, 0.2]), np.full(3, 0.01), 0.0)
    ia, ib = np.triu_indices(3, 1)
    assert np.array_equal(fa, ia) and np.array_equal(fb, ib)


@pytest.mark.parametrize("offset_rho", [0.0, 1.0])
def test_the_benchmarks_joint_duplicate_test_is_the_fusions_on_the_final_map(
    offset_rho: float,
) -> None:
    # The final map's joint covariance (snapshot(joint=True)) gives the benchmark's joint
    # test the same D² as the filter's own pair test: a copy is one, a wall 1 m away (the
    # drift is 0.2 m) is not.
    from lineslam.evaluate import duplicate_walls
    from lineslam.slam.telemetry import snapshot

    state, _ = drifted_copy(offset_rho=offset_rho)
    snap = snapshot(state, joint=True)
    assert snap.joint_covariance is not None
    np.testing.assert_allclose(
        snap.joint_covariance[2:4, 2:4], snap.covariances[1], rtol=1e-12, atol=1e-15
    )
    d2, _ = pair_distances(state, np.array([0]), np.array([1]))
    found = duplicate_walls(snap, 2.0, joint=True)
    assert (found == [tuple(int(i) for i in snap.ids)]) == bool(d2[0] <= 4.0)
    assert bool(d2[0] <= 4.0) == (offset_rho == 0.0)
    assert snapshot(state).joint_covariance is None
