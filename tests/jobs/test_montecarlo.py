"""Monte Carlo consistency on the seeded simulator (the core issue's consistency requirement):
ANEES over 20 runs inside its χ² band, P symmetric and PSD over 10⁴ steps, plots written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lineslam.config import Config
from lineslam.evaluate import chi2_band
from lineslam.jobs.montecarlo import MonteCarloSummary, evaluate_runs, trace_run, with_seed
from lineslam.jobs.parallel import ExecutorSpec


def one_lap(**sim: object) -> Config:
    base = Config()
    return base.model_copy(update={"sim": base.sim.model_copy(update={"laps": 1.0, **sim})})


@pytest.fixture(scope="module")
def twenty_runs() -> MonteCarloSummary:
    return evaluate_runs(one_lap(), range(20), label="standard")


def test_anees_of_twenty_runs_is_inside_the_band(twenty_runs: MonteCarloSummary) -> None:
    s = twenty_runs
    assert s.runs == 20
    assert s.nees_band == chi2_band(3, 20)
    lo, hi = s.nees_band
    assert lo <= s.anees <= hi, f"ANEES {s.anees:.2f} outside [{lo:.2f}, {hi:.2f}]"
    assert s.consistent
    # Most steps are inside the band too (95 % expected; steps are correlated in time).
    assert s.nees_fraction_in_band > 0.8


def test_normalized_nis_of_twenty_runs_is_consistent(twenty_runs: MonteCarloSummary) -> None:
    s = twenty_runs
    assert 0.9 < s.mean_normalized_nis < 1.1
    assert s.nis_fraction_in_band > 0.85


def test_accuracy_statistics_are_sane(twenty_runs: MonteCarloSummary) -> None:
    s = twenty_runs
    assert s.steps == len(s.time_s) == len(s.position_rmse_t)
    assert 0.0 < s.position_rmse_m < 0.1
    assert 0.0 < s.heading_rmse_deg < 3.0
    assert s.map_error()["map_rmse_rho_m"] < 0.05
    assert s.to_json()["runs"] == 20
    assert 2.0 < s.median_run_anees < 4.5


def test_runs_are_reproducible_and_seeds_differ() -> None:
    cfg = one_lap(laps=0.2)
    a, b = trace_run((cfg, 3)), trace_run((cfg, 3))
    np.testing.assert_array_equal(a.nees, b.nees)
    c = trace_run((cfg, 4))
    assert not np.array_equal(a.nees[1:], c.nees[1:])
    assert with_seed(cfg, 9).sim.seed == 9 and with_seed(cfg, 9).sim.laps == cfg.sim.laps


def test_summary_does_not_depend_on_the_executor() -> None:
    cfg = one_lap(laps=0.2)
    seq = evaluate_runs(cfg, range(4))
    par = evaluate_runs(cfg, range(4), executor=ExecutorSpec("process", workers=2, chunk_size=2))
    np.testing.assert_array_equal(seq.anees_t, par.anees_t)
    np.testing.assert_array_equal(seq.nis_t, par.nis_t)
    assert seq.seeds == par.seeds


def test_covariance_stays_symmetric_psd_for_ten_thousand_steps() -> None:
    from lineslam.sim import SimulatedSource
    from lineslam.slam.step import Slam
    from lineslam.slam.telemetry import StepOutput

    cfg = one_lap(laps=60.0, max_steps=10_000, seed=1)
    worst = {"asym": 0.0, "neg": 0.0, "steps": 0}
    slam: Slam

    def check(step: StepOutput) -> None:
        assert slam.state is not None
        p = slam.state.P
        scale = max(float(np.abs(p).max()), 1e-300)
        worst["asym"] = max(worst["asym"], float(np.abs(p - p.T).max()) / scale)
        worst["neg"] = max(worst["neg"], -float(np.linalg.eigvalsh(p)[0]) / scale)
        worst["steps"] += 1

    slam = Slam(cfg, on_step=check)
    for record in SimulatedSource(cfg.sim):
        slam.process(record)
    slam.flush()
    assert worst["steps"] >= 10_000
    assert worst["asym"] <= 1e-12
    assert worst["neg"] <= 1e-10
    nees = slam.result().nees
    assert np.isfinite(nees[1:]).all()


def test_plots_are_written(tmp_path: Path) -> None:
    from lineslam.jobs.montecarlo_plots import write_montecarlo_plots

    cfg = one_lap(laps=0.2)
    a = evaluate_runs(cfg, range(3), label="standard")
    files = write_montecarlo_plots([a], tmp_path / "plots")
    assert [f.name for f in files] == ["nees.png", "nis.png", "rmse.png"]
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
