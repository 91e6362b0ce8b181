"""The results folder: whole files or none, and clear errors when it cannot be written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.errors import OutputError
from lineslam.evaluate import run_metrics
from lineslam.files import atomic_write, prepare_folder
from lineslam.jobs.runner import run
from lineslam.output import map_to_json, write_results
from lineslam.sim.source import SimulatedSource


@pytest.fixture(scope="module")
def short_result():
    config = load_config(None, {"sim": {"laps": 0.3}})
    return run(SimulatedSource(config.sim), config, source_kind="sim")


def test_map_json_holds_every_feature(short_result) -> None:
    data = map_to_json(short_result.map)
    assert len(data["features"]) == len(short_result.map)
    for entry, value in zip(data["features"], short_result.map.values, strict=True):
        assert entry["kind"] == "line"
        assert entry["rho_m"] == pytest.approx(value[0]) and entry["phi_rad"] == pytest.approx(
            value[1]
        )
        assert entry["observed"] >= 1
        ext = np.array(entry["extent"])
        # The observed extent lies on the feature's line.
        n = np.array([np.cos(value[1]), np.sin(value[1])])
        np.testing.assert_allclose(ext @ n, value[0], atol=1e-9)


def test_write_results_leaves_no_temporary_files(tmp_path: Path, short_result) -> None:
    files = write_results(short_result, tmp_path / "out", run_metrics(short_result), plots=False)
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == sorted(f.name for f in files)
    assert not any(name.startswith(".") for name in names)
    json.loads((tmp_path / "out" / "metrics.json").read_text())


def test_atomic_write_replaces_whole_file(tmp_path: Path) -> None:
    path = tmp_path / "a.txt"
    atomic_write(path, "first")
    atomic_write(path, b"second")
    assert path.read_text() == "second"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_unwritable_destinations_raise_output_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="file"):
        prepare_folder(blocker)
    with pytest.raises(OutputError, match="missing"):
        atomic_write(tmp_path / "missing" / "a.txt", "x")


def test_metrics_are_strict_json(tmp_path: Path, short_result) -> None:
    metrics = run_metrics(short_result)
    write_results(short_result, tmp_path, metrics, plots=False)
    text = (tmp_path / "metrics.json").read_text()
    assert "NaN" not in text and "Infinity" not in text


def test_written_files_are_not_private(tmp_path: Path) -> None:
    import os
    import stat

    path = atomic_write(tmp_path / "a.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
