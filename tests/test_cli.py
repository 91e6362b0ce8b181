"""The command line: the results folder, the printed config, and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from typer.testing import CliRunner

from lineslam.cli import app
from lineslam.config import load_config
from lineslam.sources.tum import read_tum

runner = CliRunner()


def test_run_writes_the_results_folder(tmp_path: Path) -> None:
    out = tmp_path / "res"
    result = runner.invoke(app, ["run", "--out", str(out), "--laps", "0.5", "--quiet"])
    assert result.exit_code == 0, result.output
    for name in (
        "trajectory.tum",
        "odometry.tum",
        "truth.tum",
        "map.json",
        "config.yaml",
        "metrics.json",
        "map.png",
    ):
        assert (out / name).is_file(), name
    stamps, poses = read_tum(out / "trajectory.tum")
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(stamps) == metrics["steps"] == poses.shape[0]
    assert np.all(np.diff(stamps) > 0)
    features = json.loads((out / "map.json").read_text())["features"]
    assert len(features) == metrics["features"]
    for f in features:
        assert f["rho_m"] >= 0 and -np.pi < f["phi_rad"] <= np.pi
        assert np.linalg.eigvalsh(np.array(f["covariance"])).min() > 0
    config = load_config(out / "config.yaml")
    assert config.sim.laps == 0.5
    for key in (
        "steps",
        "features",
        "max_features",
        "truth_features",
        "ate_rmse_m",
        "odometry_ate_rmse_m",
        "map_rmse_rho_m",
        "map_rmse_phi_deg",
        "associations",
        "anees",
        "runtime_s",
        "realtime_factor",
    ):
        assert key in metrics, key


def test_stage_and_min_observations_options(tmp_path: Path) -> None:
    out = tmp_path / "p"
    result = runner.invoke(
        app, ["run", "--out", str(out), "--stage", "predict", "--laps", "0.2", "-q", "--no-plots"]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["stage"] == "predict" and metrics["features"] == 0
    assert not (out / "map.png").exists()


def test_bad_options_give_one_line_and_exit_2(tmp_path: Path) -> None:
    for args, needle in [
        (["--stage", "mapping"], "stage"),
        (["--confidence", "1.5"], "association.confidence"),
        (["--odom-sigma-xy", "-1"], "motion.sigma_xy_m"),
    ]:
        result = runner.invoke(app, ["run", "--out", str(tmp_path / "x"), *args])
        assert result.exit_code == 2
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and needle in lines[0], result.output
    assert not (tmp_path / "x").exists()


def test_missing_source_is_a_clear_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["run", str(tmp_path / "nope.clf"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "nope.clf" in result.output


def test_config_command_prints_the_effective_config() -> None:
    result = runner.invoke(app, ["config", "--min-observations", "4", "--set", "sim.laps=2"])
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(result.stdout)
    assert data["map"]["min_observations"] == 4
    assert data["sim"]["laps"] == 2
    assert data["association"]["confidence"] == 0.999


def test_options_and_set_values_merge_section_by_section() -> None:
    from lineslam.configure import build_config

    config, kind = build_config(
        None, None, {"source.max_scans": 7}, ["source.robot=2", "map.min_observations=2"]
    )
    assert kind == "sim"
    assert config.source.max_scans == 7 and config.source.robot == 2
    assert config.map.min_observations == 2


def test_set_null_turns_off_an_option_the_source_profile_turns_on() -> None:
    from lineslam.configure import build_config

    carmen = {"source.kind": "carmen"}  # the laser profile sets revisit_verify_gain_m
    profiled, _ = build_config(None, None, carmen, [])
    assert profiled.association.revisit_verify_gain_m is not None
    config, _ = build_config(None, None, carmen, ["association.revisit_verify_gain_m=null"])
    assert config.association.revisit_verify_gain_m is None
    # An option left out on the command line (None) still means "not given".
    left_out = {**carmen, "association.revisit_verify_gain_m": None}
    kept, _ = build_config(None, None, left_out, [])
    assert kept.association.revisit_verify_gain_m == profiled.association.revisit_verify_gain_m


def test_a_bad_reference_fails_before_the_run(tmp_path: Path) -> None:
    bad = tmp_path / "ref.tum"
    bad.write_text("1 2 3\n")
    out = tmp_path / "o"
    result = runner.invoke(app, ["run", "--out", str(out), "--reference", str(bad), "-q"])
    assert result.exit_code == 2 and "ref.tum" in result.output
    assert not out.exists()
