"""End-to-end SLAM on the shared real logs with the configuration `lineslam run` uses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lineslam.configure import build_config
from lineslam.evaluate import run_metrics
from lineslam.jobs.runner import reference_metrics, run_source
from tests.conftest import dataset


def run_real(path: Path):
    config, kind = build_config(None, path, {})
    result = run_source(path, kind, config)
    return config, result


@pytest.fixture(scope="module")
def intel_run(data_dir: Path):
    """Intel with the default configuration, and its metrics against GMapping's trajectory
    and Kümmerle's relations (run once for the tests below)."""
    log = dataset(data_dir, "intel-lab/intel-raw.clf")
    _, result = run_real(log)
    metrics = reference_metrics(
        result,
        dataset(data_dir, "intel-lab/intel-reference.tum"),
        dataset(data_dir, "intel-lab/intel.relations"),
    )
    return result, metrics


def test_intel_relation_error_far_below_raw_odometry(intel_run) -> None:
    result, metrics = intel_run
    slam, raw = metrics["relations"], metrics["odometry_relations"]
    assert slam["count"] == raw["count"] == 90
    # Kümmerle's raw odometry error on these 90 relations is 3.3 ± 7.4 m (the data README);
    # the filter's motion input here is scan matching seeded with that odometry.
    # Issue 11's bound: GMapping's own grid result on the same 90 relations is 0.0363 m.
    assert slam["trans_mean_m"] <= 0.036
    assert slam["rot_mean_deg"] <= 1.0
    assert slam["trans_mean_m"] < 0.5 * raw["trans_mean_m"]
    assert result.steps == 910
    assert len(result.map) < 600
    # The map's lines are confident and canonical.
    assert np.all(result.map.values[:, 0] >= 0)
    assert np.all(np.linalg.eigvalsh(result.map.covariances)[:, 0] > 0)


@pytest.mark.parametrize(
    ("relative", "scans"), [("mrpt-sena/sena.bag", 225), ("mines/exp1.bag", 756)]
)
def test_bags_run_to_the_end_with_a_bounded_map(data_dir: Path, relative: str, scans: int) -> None:
    path = dataset(data_dir, relative)
    config, kind = build_config(None, path, {})
    observed = []
    result = run_source(
        path, kind, config, on_step=lambda s: observed.append(len(s.observations or ()))
    )
    metrics = run_metrics(result)
    assert metrics["steps"] == scans
    # Bounded: a small fraction of the lines observed become features, with no late blow-up.
    assert metrics["features"] < 0.1 * sum(observed)
    growth = result.n_features[-1] - result.n_features[len(result.n_features) // 2]
    assert growth < 0.6 * result.n_features[-1]
    assert np.all(np.isfinite(result.poses))
    for cov in result.covariances[1:]:
        assert np.linalg.eigvalsh(cov).min() > 0


def test_freiburg_corrected_log_with_added_odometry_noise(data_dir: Path) -> None:
    """The corrected log's odometry is the reference: SLAM on noisy odometry stays close to it."""
    log = dataset(data_dir, "freiburg-079/freiburg-079-corrected.log.gz")
    noise = {"sigma_xy_m": 0.02, "sigma_theta_deg": 1.0, "seed": 0}
    config, kind = build_config(
        None, log, {"source.max_scans": 800, "source.add_odometry_noise": noise}
    )
    result = run_source(log, kind, config)
    metrics = run_metrics(result)
    assert metrics["steps"] == 800
    assert metrics["ate_rmse_m"] < 0.5 * metrics["odometry_ate_rmse_m"]
    assert metrics["features"] < 0.5 * metrics["steps"]


def test_intel_slam_beats_its_motion_input_against_the_reference(intel_run) -> None:
    # Issue 11: the global bend (aligned ATE 0.58 m against the motion input's 0.52 m) was
    # false revisit closures (step 764 moved SLAM 0.84 m off); verified on the scan before
    # they are applied (slam/revisit.py verify_revisit) they no longer bend it.
    _, metrics = intel_run
    assert metrics["reference_ate_rmse_m"] < metrics["odometry_reference_ate_rmse_m"]
