"""Point-to-line ICP: exact recovery of a known increment, a consistent covariance, detection
of poor and degenerate matches, the odometry prior, and its use as the filter's motion input."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.config import MotionConfig, load_config
from lineslam.frontend.icp import IcpParams, NearestIndex, icp, prepare_reference
from lineslam.frontend.line_extraction import LineExtractionParams, scan_points
from lineslam.geometry import between, compose, transform_points
from lineslam.records import LineObservations, OdometryRecord, ScanRecord, TruthRecord
from lineslam.sim import SimConfig, SimulatedSource, Wall, World, default_world
from lineslam.sim.robot import NoiseStreams, Sensors
from lineslam.slam.step import Slam

PARAMS = IcpParams()
EXTRACTION = LineExtractionParams()


def _scan_at(world: World, pose: np.ndarray, seed: int = 0, sigma: float = 0.01) -> np.ndarray:
    """Valid scan points (base frame) of the robot at ``pose`` in ``world``."""
    cfg = SimConfig(range_sigma_m=sigma, seed=seed)
    sensors = Sensors(world, cfg, NoiseStreams.from_seed(seed))
    scan = sensors.scan(sensors.cast(pose), 0.0)
    return scan_points(scan, EXTRACTION)[0]


def test_recovers_a_known_increment_from_a_poor_seed() -> None:
    world = default_world()
    a = np.array([1.0, 0.5, 0.2])
    u_true = np.array([0.35, -0.08, 0.12])
    b = compose(a, u_true)
    ref = prepare_reference(_scan_at(world, a, 1, sigma=0.0), PARAMS)
    seed = u_true + np.array([0.15, -0.1, np.deg2rad(5.0)])
    result = icp(ref, _scan_at(world, b, 2, sigma=0.0), seed, PARAMS)
    assert result.ok, result.reason
    np.testing.assert_allclose(result.delta, u_true, atol=2e-3)
    assert result.iterations <= PARAMS.max_iterations
    assert result.overlap > 0.8
    np.testing.assert_allclose(result.covariance, result.covariance.T)
    assert np.linalg.eigvalsh(result.covariance).min() > 0.0


def test_noise_free_points_give_an_exact_match() -> None:
    """The same point set moved rigidly: the residuals vanish and u is recovered."""
    world = default_world()
    pts = _scan_at(world, np.array([0.0, 0.0, 0.0]), sigma=0.0)
    u_true = np.array([0.2, 0.1, -0.05])
    moved = transform_points(between(u_true, np.zeros(3)), pts)  # the same points, seen from u
    result = icp(prepare_reference(pts, PARAMS), moved, np.zeros(3), PARAMS)
    assert result.ok, result.reason
    # Exact up to points near corners paired with the other wall's normal.
    np.testing.assert_allclose(result.delta, u_true, atol=1e-3)
    assert result.rms_m < 5e-3


def test_covariance_is_consistent_on_simulated_scans() -> None:
    """Across a simulated lap the increment errors against the truth stay inside the reported
    covariance: mean NEES (3 dof) below 3, and each component's error below 4σ."""
    cfg = SimConfig(observations=False, scans=True, laps=0.5, seed=3, range_sigma_m=0.02)
    odom, truth, scans = [], [], []
    for r in SimulatedSource(cfg):
        if isinstance(r, OdometryRecord):
            odom.append(r.pose)
        elif isinstance(r, TruthRecord):
            truth.append(r.pose)
        elif isinstance(r, ScanRecord):
            scans.append(r)
    motion = MotionConfig()
    nees, failures = [], 0
    for k in range(1, len(scans)):
        seed = between(odom[k - 1], odom[k])
        ref = prepare_reference(scan_points(scans[k - 1], EXTRACTION)[0], PARAMS)
        res = icp(ref, scan_points(scans[k], EXTRACTION)[0], seed, PARAMS, motion.covariance(seed))
        if not res.ok:
            failures += 1
            continue
        e = between(between(truth[k - 1], truth[k]), res.delta)
        assert np.all(np.abs(e) < 4.0 * np.sqrt(np.diag(res.covariance)))
        nees.append(float(e @ np.linalg.solve(res.covariance, e)))
    assert failures == 0
    assert np.mean(nees) < 3.0


def test_both_nearest_neighbour_backends_find_the_same_points() -> None:
    """small_gicp's tree and scipy's cKDTree: the same nearest point, the same gate decision
    and the same k nearest distances on random clouds (no ties among random doubles)."""
    pytest.importorskip("small_gicp")
    rng = np.random.default_rng(4)
    for size in (1, 5, 300):
        pts = rng.uniform(-5.0, 5.0, (size, 2))
        queries = np.zeros((400, 3))
        queries[:, :2] = rng.uniform(-6.0, 6.0, (400, 2))
        fast, slow = NearestIndex(pts), NearestIndex(pts, use_small_gicp=False)
        idx_f, in_f = fast.nearest(queries, 0.7)
        idx_s, in_s = slow.nearest(queries, 0.7)
        assert 0 < in_s.sum() < 400
        np.testing.assert_array_equal(in_f, in_s)
        np.testing.assert_array_equal(idx_f[in_f], idx_s[in_s])
        k = min(4, size)
        d_f, i_f = fast.k_nearest(queries[:, :2], k)
        d_s, i_s = slow.k_nearest(queries[:, :2], k)
        np.testing.assert_array_equal(i_f, i_s)
        np.testing.assert_allclose(d_f, d_s, rtol=1e-15)


def test_icp_gives_the_same_match_with_either_backend() -> None:
    """The backend is an implementation detail: on noisy simulated scans (no exact distance
    ties among neighbours) the match, its covariance and its statistics agree."""
    pytest.importorskip("small_gicp")
    world = default_world()
    a = np.array([1.0, 0.5, 0.2])
    u_true = np.array([0.3, 0.05, 0.08])
    pts_a, pts_b = _scan_at(world, a, 1), _scan_at(world, compose(a, u_true), 2)
    seed = u_true + np.array([0.1, -0.05, np.deg2rad(3.0)])
    q = MotionConfig().covariance(seed)
    for prior in (None, q):
        fast = icp(prepare_reference(pts_a, PARAMS), pts_b, seed, PARAMS, prior)
        slow = icp(
            prepare_reference(pts_a, PARAMS, use_small_gicp=False), pts_b, seed, PARAMS, prior
        )
        assert fast.ok and slow.ok
        assert (fast.iterations, fast.correspondences) == (slow.iterations, slow.correspondences)
        np.testing.assert_allclose(fast.delta, slow.delta, atol=1e-12)
        np.testing.assert_allclose(fast.covariance, slow.covariance, rtol=1e-9, atol=1e-15)


def test_random_points_are_a_poor_match() -> None:
    rng = np.random.default_rng(0)
    ref = prepare_reference(rng.uniform(-5, 5, (300, 2)), PARAMS)
    result = icp(ref, rng.uniform(-5, 5, (300, 2)), np.zeros(3), PARAMS)
    assert not result.ok
    assert result.reason
    assert np.all(np.isnan(result.covariance))


def test_too_few_points_are_a_poor_match_without_raising() -> None:
    ref = prepare_reference(np.zeros((2, 2)), PARAMS)
    result = icp(ref, np.zeros((0, 2)), None, PARAMS)
    assert not result.ok and result.reason == "too few points"
    np.testing.assert_allclose(result.delta, 0.0)


def test_a_single_straight_wall_without_prior_is_singular_and_does_not_raise() -> None:
    # Points exactly on y = 1: every normal is (∓0, 1), so nothing constrains x at all (an
    # exactly zero row of the normal equations, not merely a small eigenvalue).
    wall = np.column_stack([np.arange(-2.0, 2.0, 0.05), np.ones(80)])
    result = icp(prepare_reference(wall, PARAMS), wall, np.zeros(3), PARAMS)
    assert not result.ok and result.reason == "singular normal equations"
    assert result.iterations == 1 and np.all(np.isnan(result.covariance))
    # With the odometry's prior the same scans match (x then comes from the prior).
    prior = np.diag([0.1**2, 0.1**2, np.deg2rad(2.0) ** 2])
    fused = icp(prepare_reference(wall, PARAMS), wall, np.zeros(3), PARAMS, prior)
    assert fused.ok, fused.reason
    np.testing.assert_allclose(fused.delta, 0.0, atol=1e-9)


def _corridor() -> World:
    """Two long parallel walls: nothing constrains motion along x."""
    return World([Wall((-30.0, -1.0), (30.0, -1.0), "s"), Wall((-30.0, 1.0), (30.0, 1.0), "n")])


def test_corridor_is_degenerate_without_prior_and_follows_the_seed_with_it() -> None:
    """Dense beams, normals from 15 neighbours (so their noise does not fake an x constraint)."""
    params = IcpParams(normal_neighbours=15)
    world = _corridor()
    a = np.array([0.0, 0.2, 0.0])
    u_true = np.array([0.5, -0.1, 0.03])
    pts_a = _scan_at(world, a, 1)
    pts_b = _scan_at(world, compose(a, u_true), 2)
    ref = prepare_reference(pts_a, params)
    seed = u_true + np.array([0.2, 0.05, 0.02])  # odometry 20 cm long, 5 cm and 1° off
    alone = icp(ref, pts_b, seed, params)
    assert not alone.ok and alone.reason == "degenerate geometry"
    q = MotionConfig(sigma_xy_m=0.1, sigma_theta_deg=2.0).covariance(seed)
    fused = icp(ref, pts_b, seed, params, q)
    assert fused.ok, fused.reason
    # Lateral offset and heading come from the walls; along the corridor the weak prior and
    # the scans' weak constraint meet between the odometry and the truth.
    assert abs(fused.delta[1] - u_true[1]) < 0.01
    assert abs(fused.delta[2] - u_true[2]) < np.deg2rad(0.3)
    assert u_true[0] - 0.02 < fused.delta[0] < seed[0] + 0.02
    sd = np.sqrt(np.diag(fused.covariance))
    assert sd[0] > 5.0 * sd[1]  # and the covariance says which is which


def test_pipeline_uses_icp_as_the_motion_input() -> None:
    """Simulated scans with poor odometry (10 cm, 5° per step): with motion.model = icp the
    dead-reckoned path (the motion input integrated) stays near the truth, and every step after
    the first takes its motion from ICP."""
    overrides = {
        "stage": "predict",
        "frontend": "scan",
        "sim": {
            "observations": False,
            "scans": True,
            "laps": 0.5,
            "odom_sigma_xy_m": 0.1,
            "odom_sigma_theta_deg": 5.0,
        },
        "motion": {"sigma_xy_m": 0.1, "sigma_theta_deg": 5.0},
    }
    errors = {}
    for model in ("odometry", "icp"):
        cfg = load_config(None, {**overrides, "motion": {**overrides["motion"], "model": model}})
        source = SimulatedSource(cfg.sim)
        sources: list[str] = []
        slam = Slam(
            cfg, source.truth_map, "scan", on_step=lambda s: sources.append(s.motion_source)
        )
        for record in source:
            slam.process(record)
        slam.flush()
        result = slam.result()
        errors[model] = float(np.max(np.hypot(*(result.poses - result.step_truth)[:, :2].T)))
        if model == "icp":
            assert set(sources[1:]) == {"icp"}
            assert slam.icp_counts["icp"] == len(sources) - 1
    assert errors["icp"] < 0.1 < errors["odometry"]


def test_step_without_a_scan_falls_back_to_odometry() -> None:
    """No scan at a step: the motion is the odometry's, and the next scan is not matched across
    the gap (its reference is gone)."""
    cfg = load_config(None, {"stage": "predict", "motion": {"model": "icp"}})
    slam = Slam(cfg, None, "lines")
    world = default_world()
    sensors = Sensors(world, SimConfig(), NoiseStreams.from_seed(0))
    poses = [np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.0, 0.0]), np.array([0.6, 0.0, 0.05])]
    out = []
    for k, pose in enumerate(poses):
        slam.process(OdometryRecord(float(k), pose))
        if k != 1:
            slam.process(sensors.scan(sensors.cast(pose), float(k)))
        empty = LineObservations(
            float(k), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2))
        )
        step = slam.process(empty)
        assert step is not None
        out.append(step.motion_source)
    assert out == ["odometry", "odometry", "odometry"]
    assert slam.icp_counts["no scan"] == 2


def test_row_sums_equal_numpys_bit_for_bit() -> None:
    from lineslam.frontend.icp import _row_sums

    rng = np.random.default_rng(5)
    for k in range(1, 13):
        for scale in (1e-3, 1.0, 1e4):
            real = rng.normal(size=(300, k)) * scale * 10.0 ** rng.integers(-3, 4, (300, k))
            both = real + 1j * rng.normal(size=(300, k)) * scale
            for values in (real, both, both * 0.0):
                assert np.array_equal(_row_sums(values), values.sum(axis=1))
