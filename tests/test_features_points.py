"""The point landmark model: h and g with Jacobians (central differences), round trips, a
mixed line + point state."""

from __future__ import annotations

import numpy as np

from lineslam.features import FeatureKind, model_for
from lineslam.features.lines import LINE_MODEL
from lineslam.features.points import POINT_MODEL, PointModel
from lineslam.slam.associate import compatibility
from lineslam.slam.state import JointState
from tests.jacobians import numerical_jacobian

RNG = np.random.default_rng(11)


def _random_pose() -> np.ndarray:
    return np.array([RNG.uniform(-4, 4), RNG.uniform(-4, 4), RNG.uniform(-np.pi, np.pi)])


def test_model_for_point_kind_is_the_point_model() -> None:
    assert isinstance(model_for(FeatureKind.POINT), PointModel)
    assert model_for(FeatureKind.POINT).kind == FeatureKind.POINT


def test_predict_jacobians_match_central_differences() -> None:
    for _ in range(40):
        pose = _random_pose()
        pts = pose[:2] + RNG.uniform(-6, 6, size=(5, 2))
        pred, h_r, h_f = POINT_MODEL.predict(pose, pts)
        for j in range(5):

            def of_pose(p: np.ndarray, j: int = j) -> np.ndarray:
                return POINT_MODEL.predict(p, pts[j : j + 1])[0][0]

            def of_feature(f: np.ndarray) -> np.ndarray:
                return POINT_MODEL.predict(pose, f[None])[0][0]

            np.testing.assert_allclose(h_r[j], numerical_jacobian(of_pose, pose, [1]), atol=1e-6)
            np.testing.assert_allclose(
                h_f[j], numerical_jacobian(of_feature, pts[j], [1]), atol=1e-6
            )
        assert np.all(pred[:, 0] > 0) and np.all(np.abs(pred[:, 1]) <= np.pi)


def test_jacobians_hold_at_the_bearing_wrap() -> None:
    """A landmark straight behind the robot: the bearing sits at ±π, the Jacobian is smooth."""
    pose = np.array([1.0, 2.0, 0.3])
    behind = pose[:2] - 3.0 * np.array([np.cos(0.3), np.sin(0.3)]) + [1e-9, 0.0]
    pred, h_r, h_f = POINT_MODEL.predict(pose, behind[None])
    assert abs(abs(pred[0, 1]) - np.pi) < 1e-6

    def of_pose(p: np.ndarray) -> np.ndarray:
        return POINT_MODEL.predict(p, behind[None])[0][0]

    def of_feature(f: np.ndarray) -> np.ndarray:
        return POINT_MODEL.predict(pose, f[None])[0][0]

    np.testing.assert_allclose(h_r[0], numerical_jacobian(of_pose, pose, [1]), atol=1e-6)
    np.testing.assert_allclose(h_f[0], numerical_jacobian(of_feature, behind, [1]), atol=1e-6)


def test_jacobians_near_the_landmark() -> None:
    """Close to r = 0 the bearing Jacobian grows as 1/r but stays exact (and finite at 0)."""
    pose = np.array([0.0, 0.0, 0.1])
    near = np.array([[0.02, -0.01]])
    _, _, h_f = POINT_MODEL.predict(pose, near)
    num = numerical_jacobian(lambda f: POINT_MODEL.predict(pose, f[None])[0][0], near[0], [1], 1e-8)
    np.testing.assert_allclose(h_f[0], num, rtol=1e-5)
    _, h_r0, h_f0 = POINT_MODEL.predict(pose, np.zeros((1, 2)))
    assert np.all(np.isfinite(h_r0)) and np.all(np.isfinite(h_f0))


def test_initialize_inverts_predict_with_exact_jacobians() -> None:
    for _ in range(40):
        pose = _random_pose()
        z = np.array([RNG.uniform(0.2, 10.0), RNG.uniform(-np.pi, np.pi)])
        f, g_r, g_z = POINT_MODEL.initialize(pose, z)
        back = POINT_MODEL.predict(pose, f[None])[0][0]
        np.testing.assert_allclose(back[0], z[0], atol=1e-12)
        assert abs(np.angle(np.exp(1j * (back[1] - z[1])))) < 1e-12
        np.testing.assert_allclose(
            g_r, numerical_jacobian(lambda p: POINT_MODEL.initialize(p, z)[0], pose), atol=1e-6
        )
        np.testing.assert_allclose(
            g_z, numerical_jacobian(lambda q: POINT_MODEL.initialize(pose, q)[0], z), atol=1e-6
        )


def test_innovations_wrap_the_bearing_and_keep_r() -> None:
    z = np.array([[2.0, np.pi - 0.01], [1.0, 0.0]])
    r = np.array([np.diag([0.01, 0.001]), np.diag([0.04, 0.002])])
    pred = np.array([[2.1, -np.pi + 0.01]])
    v, r_aligned = POINT_MODEL.innovations(z, r, pred)
    assert v.shape == (2, 1, 2) and r_aligned.shape == (2, 1, 2, 2)
    np.testing.assert_allclose(v[0, 0], [-0.1, -0.02], atol=1e-12)
    np.testing.assert_allclose(r_aligned[:, 0], r)


def test_normalize_and_canonical_are_identities() -> None:
    f, d = POINT_MODEL.normalize(np.array([-3.0, 7.0]))
    np.testing.assert_allclose(f, [-3.0, 7.0])
    np.testing.assert_allclose(d, np.eye(2))
    out, negate = POINT_MODEL.canonical(np.array([[-1.0, -2.0], [3.0, 4.0]]))
    np.testing.assert_allclose(out, [[-1.0, -2.0], [3.0, 4.0]])
    assert not negate.any()


def test_one_state_holds_lines_and_points_and_updates_both() -> None:
    """Augment lines and points into one state; a batched update of both reduces the robot
    covariance, keeps P symmetric positive definite, and each kind's compatibility only sees
    its own features."""
    truth = np.array([0.4, -0.2, 0.1])
    start = truth + np.array([0.05, -0.04, 0.02])
    state = JointState(start, covariance=np.diag([0.01, 0.01, 0.003]))
    lines_w = np.array([[3.0, 0.0], [2.0, np.pi / 2], [4.0, np.pi]])
    points_w = np.array([[2.0, 1.0], [-1.0, 2.5]])
    z_l = LINE_MODEL.canonical(LINE_MODEL.predict(truth, lines_w)[0])[0]  # as observed: ρ ≥ 0
    z_p = POINT_MODEL.predict(truth, points_w)[0]
    r_l = np.tile(np.diag([1e-4, 1e-5]), (3, 1, 1))
    r_p = np.tile(np.diag([1e-3, 1e-4]), (2, 1, 1))
    state.augment(z_l, r_l, FeatureKind.LINE)
    state.augment(z_p, r_p, FeatureKind.POINT)
    assert state.n_features == 5
    assert list(state.indices_of_kind(FeatureKind.POINT)) == [3, 4]
    state.predict(np.array([0.3, 0.0, 0.05]), np.diag([1e-3, 1e-3, 1e-4]))
    truth2 = np.array([truth[0] + 0.3 * np.cos(truth[2]), truth[1] + 0.3 * np.sin(truth[2]), 0.15])
    before = np.trace(state.pose_covariance)
    feats, v, h_r, h_f, r = [], [], [], [], []
    for kind, z, rr in (
        (FeatureKind.LINE, LINE_MODEL.canonical(LINE_MODEL.predict(truth2, lines_w)[0])[0], r_l),
        (FeatureKind.POINT, POINT_MODEL.predict(truth2, points_w)[0], r_p),
    ):
        c = compatibility(state, kind, z, rr)
        assert c.shape == (len(z), len(z))
        diag = np.arange(len(z))
        feats += list(c.feature_indices[diag])
        v += list(c.innovations[diag, diag])
        h_r += list(c.h_r[diag])
        h_f += list(c.h_f[diag])
        r += list(c.observation_covariances[diag, diag])
    state.update(feats, np.array(v), np.array(h_r), np.array(h_f), np.array(r))
    assert np.trace(state.pose_covariance) < before
    np.testing.assert_allclose(state.P, state.P.T, atol=1e-15)
    assert np.linalg.eigvalsh(state.P).min() > 0
    np.testing.assert_allclose(state.feature_values([3, 4]), points_w, atol=0.2)


# -- point landmarks in the simulated world ---------------------------------------------------


def test_simulated_point_sensor_is_the_filters_model() -> None:
    """Ids are landmark indices; only landmarks in range, field of view and line of sight are
    reported; the residuals against h(truth) are N(0, R) (normalized squares average ≈ 2)."""
    from lineslam.sim import NoiseStreams, SimConfig, default_world
    from lineslam.sim.robot import Sensors

    world = default_world()
    cfg = SimConfig(points=True, point_fov_deg=180.0, point_max_range_m=6.0)
    sensors = Sensors(world, cfg, NoiseStreams.from_seed(4))
    pose = np.array([3.0, -0.5, 0.0])
    d2 = []
    for _ in range(200):
        obs = sensors.points(pose, 0.0)
        assert obs.ids is not None and len(obs) == len(obs.ids)
        h = POINT_MODEL.predict(pose, world.points[obs.ids])[0]
        assert np.all(h[:, 0] <= 6.0) and np.all(np.abs(h[:, 1]) <= np.pi / 2)
        v, _ = POINT_MODEL.innovations(obs.measurements, obs.covariances, h)
        diag = v[np.arange(len(obs)), np.arange(len(obs))]
        d2 += list(np.einsum("ki,ij,kj->k", diag, np.linalg.inv(cfg.point_covariance), diag))
    assert 1.8 < np.mean(d2) < 2.2
    seen = set(sensors.points(pose, 0.0).ids.tolist())
    # Landmark 1 (2, −1) is within 6 m but behind the robot; 10 (6.9, 1) is ahead and visible;
    # 2 (4.8, −1.2) is ahead but hidden by partition_low (x = 4, y < −0.7).
    assert 1 not in seen and 10 in seen and 2 not in seen
    cast = world.cast_rays(pose[:2], [np.arctan2(-0.7, 1.8)])[0][0]
    assert cast < np.hypot(1.8, 0.7)


def test_points_are_off_by_default_and_leave_the_line_world_unchanged() -> None:
    from lineslam.records import PointObservations
    from lineslam.sim import SimConfig, SimulatedSource

    plain = SimulatedSource(SimConfig(laps=0.2))
    assert plain.truth_map is not None and plain.truth_map.points.size == 0
    assert not any(isinstance(r, PointObservations) for r in plain)
    with_points = SimulatedSource(SimConfig(laps=0.2, points=True))
    assert with_points.truth_map is not None and with_points.truth_map.points.shape == (12, 2)
    lines_a = [r for r in plain if not isinstance(r, PointObservations)]
    lines_b = [r for r in with_points if not isinstance(r, PointObservations)]
    # The points' noise has its own stream: every other record is bit-identical.
    assert len(lines_a) == len(lines_b)
    for a, b in zip(lines_a, lines_b, strict=True):
        assert type(a) is type(b) and a.stamp == b.stamp
        for name in ("pose", "lines", "covariances"):
            if hasattr(a, name):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_mixed_line_and_point_world_maps_both_without_wrong_associations() -> None:
    """One state with the walls and the posts: every association correct, both maps accurate,
    and the robot at least as well localized as with lines alone."""
    from lineslam.config import load_config
    from lineslam.evaluate import run_metrics
    from lineslam.jobs.runner import run
    from lineslam.sim import SimulatedSource

    metrics = {}
    for points in (False, True):
        cfg = load_config(None, {"sim": {"points": points, "laps": 1.0}})
        result = run(SimulatedSource(cfg.sim), cfg, source_kind="sim")
        metrics[points] = run_metrics(result)
        kinds = result.map.kinds
        if points:
            assert (kinds == FeatureKind.POINT).sum() == 12
            pts = result.map.truth_ids[kinds == FeatureKind.POINT]
            assert sorted(pts.tolist()) == list(range(12))
    mixed, lines = metrics[True], metrics[False]
    assert mixed["associations"]["wrong"] == 0
    assert mixed["map_rmse_m"] < 0.03
    assert mixed["map_rmse_rho_m"] < 0.03
    assert mixed["ate_rmse_m"] <= 1.05 * lines["ate_rmse_m"]
    assert mixed["features"] == lines["features"] + 12
