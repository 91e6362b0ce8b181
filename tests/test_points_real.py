"""Point-landmark SLAM and scan-matching odometry on the shared real datasets (skipped when the
data is absent; failures under LINESLAM_REQUIRE_DATA=1): UTIAS MRCLAM 6, Victoria Park, and ICP
odometry on the Intel Research Lab log against the benchmark relations."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lineslam.config import Config, load_config
from lineslam.evaluate import run_metrics
from lineslam.jobs.runner import reference_metrics, run_source
from lineslam.slam.telemetry import Result
from lineslam.sources.recommended import recommended_config
from tests.conftest import dataset


def _config(kind: str, **overrides: Any) -> Config:
    return load_config(None, overrides, base=recommended_config(kind))


def _run(path: Path, kind: str, **overrides: Any) -> tuple[Result, dict[str, Any]]:
    result = run_source(path, kind, _config(kind, **overrides))
    return result, run_metrics(result)


@pytest.fixture(scope="module")
def mrclam(data_dir: Path) -> Path:
    return dataset(data_dir, "mrclam/MRCLAM_Dataset6")


def test_mrclam_known_association_maps_every_landmark(mrclam: Path) -> None:
    """Robot 1, barcodes as ids: all 15 landmarks mapped once, every pairing correct, the path
    ~10× closer to Vicon than odometry, the map within 0.3 m of the survey."""
    result, m = _run(mrclam, "mrclam", association={"known": True})
    assert m["features"] == 15
    assert sorted(result.map.truth_ids.tolist()) == list(range(6, 21))
    assert m["associations"]["wrong"] == 0 and m["associations"]["duplicates"] == 0
    assert m["odometry_ate_rmse_m"] > 1.5  # 1.8 m with the calibrated commands (over 2 before)
    assert m["ate_rmse_m"] < 0.5
    assert m["ate_rmse_m"] < m["odometry_ate_rmse_m"] / 5.0
    assert m["map_rmse_m"] < 0.3


def test_mrclam_known_association_rejects_misread_barcodes(mrclam: Path) -> None:
    """Robot 3 reads a few barcodes wrong; the recommended outlier gate drops them (a dozen of
    4,300 sightings) and the filter stays on the Vicon path instead of diverging."""
    _, gated = _run(mrclam, "mrclam", association={"known": True}, source={"robot": 3})
    assert gated["ate_rmse_m"] < 0.5 < 2.0 < gated["odometry_ate_rmse_m"]
    assert gated["associations"]["missed"] < 30
    _, trusting = _run(
        mrclam,
        "mrclam",
        association={"known": True, "known_outlier_confidence": None},
        source={"robot": 3},
    )
    assert trusting["ate_rmse_m"] > 2.0 * gated["ate_rmse_m"]


def test_mrclam_odometry_only_is_consistent_against_vicon(mrclam: Path) -> None:
    """The recommended motion noise: dead reckoning's ANEES (3 dof) near 3, not ≫ 3."""
    _, m = _run(mrclam, "mrclam", stage="predict")
    assert 1.5 < m["anees"] < 6.0


@pytest.mark.parametrize("method", ["nn", "jcbb"])
def test_mrclam_unknown_association_beats_odometry(mrclam: Path, method: str) -> None:
    """Without the barcodes the 0.15–0.3 m landmark clusters are ambiguous (intra-cluster
    swaps are frequent), but the filter still tracks far better than dead reckoning."""
    _, m = _run(mrclam, "mrclam", association={"method": method})
    assert m["ate_rmse_m"] < 1.0 < m["odometry_ate_rmse_m"]
    assert m["map_rmse_m"] < 1.0
    assert 10 <= m["features"] <= 30


def test_victoria_park_runs_to_the_end_with_a_consistent_filter(data_dir: Path) -> None:
    path = dataset(data_dir, "victoria-park/victoria_park.txt")
    result, m = _run(path, "victoria")
    assert result.config.association.known  # recommended for this file
    poses_with_sightings = {
        int(line.split()[1])
        for line in path.read_text().splitlines()
        if line.startswith("LANDMARK")
    }
    assert m["steps"] == len(poses_with_sightings)
    assert m["features"] == 151
    assert not result.interrupted
    assert 0.5 < m["mean_normalized_nis"] < 2.0
    assert np.all(np.isfinite(result.poses))


@pytest.mark.slow
def test_victoria_park_without_ids_maps_the_trees_once_and_follows_the_known_run(
    data_dir: Path,
) -> None:
    # The source's profile for runs without ids (sources/recommended.py), nothing else set.
    from lineslam.configure import layered_config
    from lineslam.evaluate import ate_rmse_aligned

    path = dataset(data_dir, "victoria-park/victoria_park.txt")
    known = run_source(path, "victoria", layered_config("victoria"))
    unknown_config = layered_config("victoria", overrides={"association": {"known": False}})
    unknown = run_source(path, "victoria", unknown_config)
    features = len(unknown.map)
    assert 100 <= features <= 180  # 151 trees: neither tripled nor mostly lost
    assert ate_rmse_aligned(unknown.poses, known.poses) < 3.0
    assert ate_rmse_aligned(unknown.odometry_poses, known.poses) > 50.0  # the drift it removed


def test_icp_odometry_beats_raw_odometry_on_intel(data_dir: Path) -> None:
    """The motion input alone (stage predict): ICP between consecutive scans, seeded by the raw
    odometry, against Kümmerle et al.'s relations (90 of them among the 910 scans)."""
    log = dataset(data_dir, "intel-lab/intel-raw.clf")
    relations = dataset(data_dir, "intel-lab/intel.relations")
    out = {}
    for model in ("odometry", "icp"):
        result = run_source(
            log, "carmen", _config("carmen", stage="predict", motion={"model": model})
        )
        out[model] = reference_metrics(result, None, relations)["relations"]
    odo, icp = out["odometry"], out["icp"]
    assert odo["count"] == icp["count"] == 90
    assert icp["trans_mean_m"] < 0.25 * odo["trans_mean_m"]
    assert icp["rot_mean_deg"] < 0.25 * odo["rot_mean_deg"]
    assert icp["trans_std_m"] < odo["trans_std_m"]


def test_mrclam_without_ids_profile_keeps_robot_2_near_its_known_run(mrclam: Path) -> None:
    """The source's profile for runs without ids (sources/recommended.py): on robot 2, where
    one lone pairing after a 48 s gap used to turn the filter by 120° (6 m ATE, 17× the known
    run's), the lone pairings it holds back, the split of contested points and the
    re-localization window keep the path within 2× the known run's ATE and the pairings
    mostly right (0.39 m, 1.1× the known run before its calibrated noise, 1.6× the 0.24 m it
    now reaches; 18% wrong, 15% by majority, when written; with the calibrated noise in both
    modes, 0.40 m, 1.7×, 21% wrong, 6% by majority). The ambiguous sightings blended over
    their candidates (points.ambiguous_update) bring it within the issue's 1.2× (0.20 m,
    0.84×; the same profile without them: 0.40 m)."""
    from lineslam.configure import layered_config

    robot = {"source": {"robot": 2}}
    known = run_metrics(
        run_source(
            mrclam,
            "mrclam",
            layered_config("mrclam", overrides={**robot, "association": {"known": True}}),
        )
    )
    config = layered_config("mrclam", overrides=robot)
    assert config.points.lone_pairing_rival_confidence is not None  # the profile applies
    assert config.points.split_contested and config.points.relocalize_heading_sigma_deg
    result = run_source(mrclam, "mrclam", config)
    m = run_metrics(result)
    assert m["ate_rmse_m"] < 2.0 * known["ate_rmse_m"]
    counts = result.associations
    assert counts.wrong < 0.25 * (counts.correct + counts.wrong)
    assert counts.wrong_by_majority < 0.2 * (counts.correct + counts.wrong)
    assert config.points.ambiguous_update != "off" and counts.blended > 0
    assert m["ate_rmse_m"] < 1.2 * known["ate_rmse_m"]
    off = layered_config("mrclam", overrides={**robot, "points": {"ambiguous_update": "off"}})
    without = run_source(mrclam, "mrclam", off)
    assert without.associations.blended == 0
    assert run_metrics(without)["ate_rmse_m"] > 1.2 * known["ate_rmse_m"]


def test_mrclam_known_association_is_consistent_on_a_robot_left_out_of_the_calibration(
    mrclam: Path,
) -> None:
    """The noise model was calibrated on robots 1–3 (sources/recommended.py); on robot 4 the
    run with ids has a pose ANEES near 3 (3 dof), and without the sightings' time correlation
    (a burst of sightings counted as independent) it is overconfident."""
    robot = {"robot": 4}
    _, m = _run(mrclam, "mrclam", association={"known": True}, source=robot)
    assert 1.5 < m["anees"] < 6.0
    assert m["ate_rmse_m"] < 0.25
    independent = {"repeat_range_correlation": 0.0, "repeat_bearing_correlation": 0.0}
    _, naive = _run(mrclam, "mrclam", association={"known": True}, source=robot, points=independent)
    assert naive["anees"] > 1.5 * m["anees"]
