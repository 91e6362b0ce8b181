"""The command line at its edges (issue 12): each reproduction gives the wanted behaviour."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from lineslam.cli import app
from tests.conftest import REPO_ROOT, dataset

runner = CliRunner()
INTEL = "intel-lab/intel-raw.clf"
INTEL_REF = "intel-lab/intel-reference.tum"
INTEL_REL = "intel-lab/intel.relations"
LONG_LOG = "radish/infinite-corridor-drift.clf"
SENA = "mrpt-sena/sena.bag"


def invoke(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, list(args))
    return result.exit_code, result.output


def shell(*args: str) -> subprocess.CompletedProcess[str]:
    """The real entry point (lineslam.cli:main), as a user runs it."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT / "src"), COLUMNS="120")
    return subprocess.run(
        [sys.executable, "-c", "from lineslam.cli import main; main()", *args],
        env=env, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


def one_error_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, output
    assert "Traceback" not in output
    return errors[0]


# -- 1: references with no stamps in common --------------------------------------------------


def test_reference_with_no_common_stamps_fails_before_the_run(
    data_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    started = time.perf_counter()
    code, output = invoke(
        "run", str(dataset(data_dir, SENA)), "--reference", str(dataset(data_dir, INTEL_REF)),
        "--out", str(out), "--quiet",
    )  # fmt: skip
    assert code == 2
    line = one_error_line(output)
    assert "intel-reference.tum" in line and "reference pose within" in line
    assert not (out / "metrics.json").exists()
    assert time.perf_counter() - started < 60  # no whole run first


def test_reference_rounded_to_milliseconds_still_matches(data_dir: Path, tmp_path: Path) -> None:
    rows = [
        r.split()
        for r in dataset(data_dir, INTEL_REF).read_text().splitlines()
        if r.strip() and not r.startswith("#")
    ]
    rounded = tmp_path / "rounded.tum"
    rounded.write_text("".join(f"{float(r[0]):.3f} {' '.join(r[1:])}\n" for r in rows))
    out = tmp_path / "out"
    code, output = invoke(
        "run", str(dataset(data_dir, INTEL)), "--reference", str(rounded), "--max-scans", "80",
        "--out", str(out), "--quiet", "--no-plots",
    )  # fmt: skip
    assert code == 0, output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reference_matched_poses"] == metrics["steps"] == 80
    assert isinstance(metrics["reference_ate_rmse_m"], float)


def test_relations_in_a_window_without_relations_give_a_clean_result(
    data_dir: Path, tmp_path: Path
) -> None:
    """Intel's first 60 scans hold no whole relation: count 0 and nulls, not a NaN crash."""
    out = tmp_path / "out"
    code, output = invoke(
        "run", str(dataset(data_dir, INTEL)), "--relations", str(dataset(data_dir, INTEL_REL)),
        "--max-scans", "60", "--out", str(out), "--quiet", "--no-plots",
    )  # fmt: skip
    assert code == 0, output
    text = (out / "metrics.json").read_text()
    assert "NaN" not in text
    metrics = json.loads(text)
    assert metrics["relations"]["count"] == 0
    assert metrics["relations"]["trans_mean_m"] is None


def test_relations_of_another_log_fail_before_the_run(data_dir: Path, tmp_path: Path) -> None:
    code, output = invoke(
        "run", str(dataset(data_dir, SENA)), "--relations", str(dataset(data_dir, INTEL_REL)),
        "--out", str(tmp_path / "out"), "--quiet",
    )  # fmt: skip
    assert code == 2
    assert "intel.relations" in one_error_line(output)


# -- 2: a log cut short -----------------------------------------------------------------------


def test_log_cut_short_runs_on_what_it_has(data_dir: Path, tmp_path: Path) -> None:
    """`head -c -500 intel-raw.clf` used to lose the whole run."""
    data = dataset(data_dir, INTEL).read_bytes()
    lines = data.splitlines(keepends=True)
    cut = tmp_path / "intel-cut.clf"
    cut.write_bytes(b"".join(lines[:60]) + lines[60][:-500])
    out = tmp_path / "out"
    code, output = invoke("run", str(cut), "--out", str(out), "--quiet", "--no-plots")
    assert code == 0, output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == sum(1 for ln in lines[:60] if ln.startswith(b"FLASER"))


# -- 3, 4: the results folder ----------------------------------------------------------------


def test_unwritable_out_is_found_before_the_run(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    started = time.perf_counter()
    code, output = invoke("run", "--laps", "3", "--out", str(blocker / "out"), "--quiet")
    assert code == 2
    assert "a-file" in one_error_line(output)
    assert time.perf_counter() - started < 20


def test_sigterm_keeps_the_steps_done_so_far(data_dir: Path, tmp_path: Path) -> None:
    """`timeout -s TERM 4 lineslam run intel-raw.clf --out X` used to leave no X at all.

    Intel now runs whole in under 4 s, so the run is a longer log of the same kind (CARMEN,
    laser default): the Infinite Corridor, about 15 s of work."""
    log = dataset(data_dir, LONG_LOG)
    scans = sum(1 for line in log.read_bytes().splitlines() if line.startswith(b"FLASER"))
    out = tmp_path / "X"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT / "src"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "lineslam.cli", "run", str(log),
         "--out", str(out), "--quiet", "--no-plots"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not (out / ".lineslam-probe").exists() and time.monotonic() < deadline:
        if out.is_dir():  # the folder is checked (created) before the run starts
            break
        time.sleep(0.1)
    time.sleep(4.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err.decode()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True
    assert 0 < metrics["steps"] < scans
    assert (out / "trajectory.tum").is_file()


def test_failed_run_says_the_earlier_results_are_kept(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert invoke("run", "--laps", "0.2", "--out", str(out), "--quiet", "--no-plots")[0] == 0
    code, output = invoke("run", str(tmp_path / "missing.clf"), "--out", str(out), "--quiet")
    assert code == 2
    assert "earlier results" in one_error_line(output)
    assert (out / "truth.tum").is_file()


# -- 5: the user's text is never markup --------------------------------------------------------


@pytest.mark.parametrize("name", ["x[m].clf", "x[/].clf", "x[bold].clf"])
def test_paths_with_brackets_are_named_exactly(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    code, output = invoke("run", str(path), "--out", str(tmp_path / "o"), "--quiet")
    assert code == 2
    assert name in one_error_line(output)


def test_set_key_with_markup_is_a_clean_error() -> None:
    code, output = invoke("config", "--set", "motion.x[/]=1")
    assert code == 2
    assert "motion.x[/]" in one_error_line(output)


def test_install_hints_keep_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from lineslam import errors

    def missing(module: str) -> object:
        raise ImportError(module)

    monkeypatch.setattr("importlib.import_module", missing)
    with pytest.raises(errors.DependencyError) as err:
        errors.require("rerun", "rerun")
    from lineslam.cli import console

    with console.capture() as captured:
        console.print(f"error: {__import__('rich.markup').markup.escape(str(err.value))}")
    assert "pip install 'lineslam[rerun]'" in captured.get()


def test_help_shows_units_and_no_bool_hints() -> None:
    done = shell("run", "-h")
    code, output = done.returncode, done.stdout
    assert code == 0, done.stderr
    flat = " ".join(output.split())
    assert "Odometry σ per step (m)" in flat
    assert "<bool>" not in output
    assert "lineslam config SOURCE" in flat  # source-dependent defaults point there


# -- 7, 10: honest metadata and options --------------------------------------------------------


def test_config_yaml_repeats_a_run_on_a_real_log(data_dir: Path, tmp_path: Path) -> None:
    first = tmp_path / "first"
    code, output = invoke(
        "run", str(dataset(data_dir, INTEL)), "--reference", str(dataset(data_dir, INTEL_REF)),
        "--max-scans", "30", "--out", str(first), "--quiet", "--no-plots",
    )  # fmt: skip
    assert code == 0, output
    recorded = yaml.safe_load((first / "config.yaml").read_text())
    assert recorded["source"]["path"].endswith("intel-raw.clf")
    assert recorded["evaluation"]["reference"].endswith("intel-reference.tum")
    again = tmp_path / "again"
    code, output = invoke("run", "-c", str(first / "config.yaml"), "--out", str(again), "-q")
    assert code == 0, output
    a = json.loads((first / "metrics.json").read_text())
    b = json.loads((again / "metrics.json").read_text())
    for key in ("source", "steps", "features", "reference_ate_rmse_m"):
        assert a[key] == b[key], key


def test_metrics_say_which_ate_is_aligned(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert invoke("run", "--laps", "0.2", "--out", str(out), "-q", "--no-plots")[0] == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["schema"].startswith("lineslam.metrics/")
    assert "NOT aligned" in metrics["descriptions"]["ate_rmse_m"]
    assert metrics["interrupted"] is False
    map_json = json.loads((out / "map.json").read_text())
    assert map_json["schema"].startswith("lineslam.map/") and map_json["source"]
    assert "rad" in map_json["conventions"]["covariance"]
    assert "extent" in map_json["conventions"]


def test_version_and_short_help() -> None:
    done = shell("--version")
    assert done.returncode == 0 and done.stdout.startswith("lineslam ")
    done = shell("-h")
    assert done.returncode == 0 and "<bool>" not in done.stdout


def test_unknown_set_key_suggests_the_right_one() -> None:
    code, output = invoke("config", "--set", "motion.sigma_xy=0.1")
    assert code == 2
    line = one_error_line(output)
    assert "unknown key" in line and "did you mean 'sigma_xy_m'" in line


def test_flag_given_a_value_is_explained() -> None:
    code, output = invoke("run", "--plots", "false")
    assert code == 2
    assert "flags take no value" in one_error_line(output)


# -- 6: honest outputs -------------------------------------------------------------------------


def test_odometry_tum_is_the_wheel_odometry_and_icp_has_its_own_file(
    data_dir: Path, tmp_path: Path
) -> None:
    from lineslam.geometry import between
    from lineslam.records import OdometryRecord
    from lineslam.sources import open_source, read_tum

    out = tmp_path / "out"
    code, output = invoke(
        "run", str(dataset(data_dir, INTEL)), "--max-scans", "60", "--motion", "icp",
        "--out", str(out), "--quiet", "--no-plots",
    )  # fmt: skip
    assert code == 0, output
    stamps, wheel = read_tum(out / "odometry.tum")
    _, icp = read_tum(out / "icp_dead_reckoning.tum")
    with open_source(dataset(data_dir, INTEL)) as source:
        raw = {r.stamp: r.pose for r in source if isinstance(r, OdometryRecord)}
    expected = between(raw[stamps[0]], raw[stamps[-1]])
    np.testing.assert_allclose(between(wheel[0], wheel[-1]), expected, atol=1e-6)
    assert np.max(np.abs(icp[:, :2] - wheel[:, :2])) > 0.05  # two different paths
    code, output = invoke("run", "--laps", "0.2", "--out", str(out), "-q", "--no-plots")
    assert code == 0
    assert not (out / "icp_dead_reckoning.tum").exists()  # the sim: one odometry path


def test_dead_reckoning_metrics_are_named_after_what_they_measure(
    data_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    code, output = invoke(
        "run", str(dataset(data_dir, INTEL)), "--max-scans", "60",
        "--reference", str(dataset(data_dir, INTEL_REF)), "--out", str(out), "--quiet",
    )  # fmt: skip
    assert code == 0, output
    metrics = json.loads((out / "metrics.json").read_text())
    wheel = metrics["odometry_reference_ate_rmse_m"]
    icp = metrics["icp_dead_reckoning_reference_ate_rmse_m"]
    assert wheel != icp
    assert "wheel odometry" in metrics["descriptions"]["odometry_reference_ate_rmse_m"]
    assert "icp" in metrics["descriptions"]["icp_dead_reckoning_reference_ate_rmse_m"]
    assert (out / "map.png").stat().st_size > 10_000
