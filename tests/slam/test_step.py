"""The pipeline on the simulated world: the lab's stages and the properties each must show."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from lineslam.config import Config, load_config
from lineslam.evaluate import run_metrics
from lineslam.jobs.runner import run
from lineslam.records import LineObservations, OdometryRecord
from lineslam.sim.source import SimulatedSource
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import Result, StepOutput


def simulate(overrides: dict[str, Any] | None = None, **kw: Any) -> tuple[Result, dict[str, Any]]:
    config = load_config(None, overrides or {})
    result = run(SimulatedSource(config.sim), config, source_kind="sim", **kw)
    return result, run_metrics(result)


@pytest.fixture(scope="module")
def default_run() -> tuple[Result, dict[str, Any]]:
    return simulate()


def test_predict_stage_uncertainty_grows_without_bound() -> None:
    """det P_r grows at every step: det(J1 P J1ᵀ) = det P (det J1 = 1) and adding the full-rank
    G Q Gᵀ increases it strictly. The trace does not grow at every step: in turns, the
    heading–position correlation makes J1 P J1ᵀ lose trace (this test once assumed it)."""
    result, metrics = simulate({"stage": "predict", "sim": {"laps": 1}})
    volumes = np.linalg.det(result.covariances[1:])
    assert np.all(np.diff(volumes) > 0)
    traces = np.trace(result.covariances, axis1=1, axis2=2)
    assert np.all(traces[1:] > 0) and traces[-1] > 100 * traces[1]
    # On straight stretches (no rotation between steps) the trace grows too.
    straight = np.abs(np.diff(result.odometry_poses[:, 2])) < 1e-3
    assert np.all(np.diff(traces)[straight[:]] > 0)
    assert metrics["features"] == 0
    # Without observations the estimate is dead reckoning.
    np.testing.assert_allclose(result.poses, result.odometry_poses, atol=1e-9)


def test_augment_stage_grows_by_two_per_observation() -> None:
    config = load_config(None, {"stage": "augment", "sim": {"laps": 0.3}})
    seen: list[tuple[int, int]] = []

    def on_step(step: StepOutput) -> None:
        n_obs = 0 if step.observations is None else len(step.observations)
        seen.append((n_obs, len(step.map)))

    run(SimulatedSource(config.sim), config, source_kind="sim", on_step=on_step)
    counts = np.array([n for n, _ in seen])
    sizes = np.array([s for _, s in seen])
    np.testing.assert_array_equal(sizes, np.cumsum(counts))
    assert counts.min() > 0  # the state grows at every step


def test_slam_stage_map_is_bounded_and_correct(default_run: tuple[Result, dict[str, Any]]) -> None:
    result, m = default_run
    assert abs(m["features"] - m["truth_features"]) <= 3
    assert m["max_features"] <= m["truth_features"] + 3
    assert m["ate_rmse_m"] < 0.1 * m["odometry_ate_rmse_m"]
    assert m["associations"]["wrong"] <= 0.002 * m["associations"]["correct"]
    assert m["map_rmse_rho_m"] < 0.05 and m["map_rmse_phi_deg"] < 1.0
    # Each feature is created once per true wall (no duplicates piling up over laps).
    created_from = result.map.truth_ids[result.map.truth_ids >= 0]
    assert len(created_from) - len(set(created_from.tolist())) <= 3


def test_covariance_stays_symmetric_psd(default_run: tuple[Result, dict[str, Any]]) -> None:
    result, _ = default_run
    for cov in result.covariances[1:]:
        np.testing.assert_array_equal(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() > 0


def test_min_observations_keeps_clutter_out_of_the_map() -> None:
    clutter = {"sim": {"laps": 1, "clutter_rate": 1.0}}
    _, base = simulate(clutter)
    _, tentative = simulate({**clutter, "map": {"min_observations": 3}})
    assert base["spurious"] >= 5
    assert tentative["spurious"] <= base["spurious"] // 5
    assert abs(tentative["features"] - tentative["truth_features"]) <= 3


def test_interrupted_run_keeps_the_steps_done() -> None:
    def stop_after_ten(step: StepOutput) -> None:
        if step.index == 9:
            raise KeyboardInterrupt

    result, _ = simulate({"sim": {"laps": 1}}, on_step=stop_after_ten)
    assert result.interrupted
    assert result.steps == 10


def observation(stamp: float) -> LineObservations:
    return LineObservations(
        stamp=stamp,
        lines=np.array([[2.0, 0.0]]),
        covariances=np.array([np.diag([1e-4, 1e-4])]),
        endpoints=np.array([[[2.0, -1.0], [2.0, 1.0]]]),
    )


def test_odometry_is_interpolated_at_the_observation_time() -> None:
    slam = Slam(Config(), frontend="lines")
    slam.process(OdometryRecord(0.0, np.zeros(3)))
    slam.process(observation(0.0))
    slam.process(observation(0.5))  # waits for odometry that brackets t = 0.5
    assert slam.latest is not None and slam.latest.index == 0
    out = slam.process(OdometryRecord(1.0, np.array([1.0, 0.0, 0.2])))
    assert out is not None and out.stamp == 0.5
    np.testing.assert_allclose(out.odometry_pose[2], 0.1, atol=1e-12)
    assert 0.4 < out.odometry_pose[0] < 0.6


def test_out_of_order_observations_are_dropped() -> None:
    slam = Slam(Config(), frontend="lines")
    slam.process(OdometryRecord(0.0, np.zeros(3)))
    slam.process(OdometryRecord(2.0, np.zeros(3)))
    slam.process(observation(1.0))
    assert slam.process(observation(0.5)) is None
    assert slam.result().steps == 1


def test_runs_are_deterministic() -> None:
    a, _ = simulate({"sim": {"laps": 0.5, "seed": 3}})
    b, _ = simulate({"sim": {"laps": 0.5, "seed": 3}})
    np.testing.assert_array_equal(a.poses, b.poses)
    c, _ = simulate({"sim": {"laps": 0.5, "seed": 4}})
    assert not np.array_equal(a.poses, c.poses)


def test_a_run_without_a_step_callback_gives_the_same_result() -> None:
    """Without on_step no one sees the steps' maps, so the runner skips them: the Result (map
    counts included) is the one of a run that built them all."""
    maps: list[int] = []
    watched, _ = simulate(
        {"sim": {"laps": 0.5, "seed": 3}}, on_step=lambda o: maps.append(len(o.map))
    )
    plain, _ = simulate({"sim": {"laps": 0.5, "seed": 3}})
    np.testing.assert_array_equal(watched.poses, plain.poses)
    np.testing.assert_array_equal(watched.covariances, plain.covariances)
    np.testing.assert_array_equal(watched.n_features, plain.n_features)
    np.testing.assert_array_equal(watched.n_features, maps)
    np.testing.assert_array_equal(watched.map.values, plain.map.values)
    assert max(maps) > 0


def test_tentative_lines_keep_the_map_anchored() -> None:
    """min_observations > 1 must not cost accuracy on clean data: tentative lines enter x and P
    at their first sighting (keeping its correlation with the robot) but stay out of the map."""
    _, base = simulate({"sim": {"laps": 1}})
    _, tent = simulate({"sim": {"laps": 1}, "map": {"min_observations": 3}})
    assert tent["ate_rmse_m"] < 3 * base["ate_rmse_m"] + 0.005
    assert tent["anees"] < 6.0
    assert tent["associations"]["wrong"] == 0


def test_tentative_features_are_in_the_state_but_not_the_map() -> None:
    config = load_config(None, {"sim": {"laps": 0.3}, "map": {"min_observations": 4}})
    slam = Slam(config, frontend="lines")
    seen_tentative = False
    for record in SimulatedSource(config.sim):
        out = slam.process(record)
        if out is None or slam.state is None:
            continue
        confirmed = [f for f in slam.state.features if f.confirmed]
        tentative = [f for f in slam.state.features if not f.confirmed]
        assert len(out.map) == len(confirmed)
        assert len(out.map.tentative) == len(tentative)
        assert all(f.observed >= 4 for f in confirmed)
        # Only confirmed features are paired with observations.
        confirmed_ids = {f.id for f in confirmed}
        assert set(out.associations[:, 1].tolist()) <= confirmed_ids
        seen_tentative |= bool(tentative)
    assert seen_tentative
