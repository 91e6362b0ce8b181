"""`lineslam export-bag`: the simulated world as a ROS 1 bag that reads back whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from lineslam.cli import app
from lineslam.records import OdometryRecord, ScanRecord, TruthRecord
from lineslam.sim.robot import SimConfig
from lineslam.sim.source import SimulatedSource
from lineslam.sources import SourceOptions, open_source

runner = CliRunner()


def test_simulated_world_round_trips_through_a_bag(tmp_path: Path) -> None:
    bag = tmp_path / "sim.bag"
    result = runner.invoke(app, ["export-bag", "--out", str(bag), "--laps", "0.2"])
    assert result.exit_code == 0, result.output
    expected = [r for r in SimulatedSource(SimConfig(laps=0.2, scans=True))]
    options = SourceOptions(truth_topic="/lineslam/truth")
    with open_source(bag, options) as source:
        got = list(source)
    for kind in (ScanRecord, OdometryRecord, TruthRecord):
        a = [r for r in expected if isinstance(r, kind)]
        b = [r for r in got if isinstance(r, kind)]
        assert len(a) == len(b) > 0, kind
        np.testing.assert_allclose([r.stamp for r in b], [r.stamp for r in a], atol=1e-9)
    scans = [r for r in got if isinstance(r, ScanRecord)]
    sim_scans = [r for r in expected if isinstance(r, ScanRecord)]
    np.testing.assert_allclose(scans[3].ranges, sim_scans[3].ranges, rtol=1e-6)
    truth = [r.pose for r in got if isinstance(r, TruthRecord)]
    sim_truth = [r.pose for r in expected if isinstance(r, TruthRecord)]
    np.testing.assert_allclose(truth, sim_truth, atol=1e-6)


def test_export_needs_an_output(tmp_path: Path) -> None:
    result = runner.invoke(app, ["export-bag"])
    assert result.exit_code == 2 and "--out" in result.output
