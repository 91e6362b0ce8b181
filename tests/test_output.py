"""The results folder: whole files or none, and clear errors when it cannot be written."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lineslam.config import load_config
from lineslam.errors import OutputError
from lineslam.evaluate import run_metrics
from lineslam.files import atomic_write, prepare_folder
from lineslam.jobs.runner import run
from lineslam.output import MANIFEST, check_out_folder, map_to_json, write_json, write_results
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
    names = sorted(p.name for p in (tmp_path / "out").iterdir() if p.name != MANIFEST)
    assert names == sorted(f.name for f in files)
    assert not any(name.startswith(".") for name in names), "no staging or temporary files"
    json.loads((tmp_path / "out" / "metrics.json").read_text())


def test_reusing_a_folder_replaces_every_lineslam_file_and_keeps_the_users(
    tmp_path: Path, short_result
) -> None:
    """A sim run's truth.tum must not stay beside a later run's results (issue 12, item 4)."""
    out = tmp_path / "out"
    first = write_results(short_result, out, run_metrics(short_result), plots=False)
    assert (out / "truth.tum").is_file()
    (out / "notes.txt").write_text("mine")
    (out / "truth.tum").rename(out / "keep.tum")  # now a user's file
    (out / "nees.png").write_bytes(b"old run")  # a file an older run without manifest wrote
    manifest = (out / MANIFEST).read_text().split()
    manifest.append("nees.png")
    (out / MANIFEST).write_text("\n".join(manifest) + "\n")
    no_truth = dataclasses.replace(
        short_result,
        step_truth=np.full_like(short_result.step_truth, np.nan),
        truth_stamps=np.zeros(0),
        truth_poses=np.zeros((0, 3)),
    )
    second = write_results(no_truth, out, run_metrics(no_truth), plots=False)
    names = {p.name for p in out.iterdir()} - {MANIFEST}
    assert names == {p.name for p in second} | {"notes.txt", "keep.tum"}
    assert "truth.tum" not in names and "nees.png" not in names
    assert len(second) == len(first) - 1


def test_json_never_holds_nan(tmp_path: Path) -> None:
    path = write_json(
        tmp_path / "m.json",
        {
            "a": float("nan"),
            "b": [np.float64(np.inf), 1.0],
            "c": {"d": np.int64(3), "e": np.array([1.0, -np.inf])},
        },
    )
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [None, 1.0], "c": {"d": 3, "e": [1.0, None]}}


def test_out_folder_that_cannot_be_written_fails_before_the_run(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError) as err:
        check_out_folder(blocker)
    assert "\n" not in str(err.value) and str(blocker) in str(err.value)
    with pytest.raises(OutputError):
        check_out_folder(blocker / "sub")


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
