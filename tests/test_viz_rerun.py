"""The Rerun recording is written and loads back with rerun's own reader."""

from __future__ import annotations

from pathlib import Path

import pytest

from lineslam.config import Config
from lineslam.jobs.runner import run
from lineslam.sim.source import SimulatedSource

rr = pytest.importorskip("rerun")


def _record(path: Path, max_steps: int = 15) -> int:
    from lineslam.viz.rerun_log import RerunRecorder

    base = Config()
    cfg = base.model_copy(
        update={"sim": base.sim.model_copy(update={"scans": True, "max_steps": max_steps})}
    )
    source = SimulatedSource(cfg.sim)
    recorder = RerunRecorder(path, source.truth_map)
    result = run(source, cfg, on_step=recorder.on_step)
    assert recorder.close() == path
    return result.steps


def test_recording_loads_back_with_one_row_per_step(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from lineslam.viz.rerun_log import recording_summary

    path = tmp_path / "run.rrd"
    steps = _record(path)
    assert path.stat().st_size > 0
    assert not list(tmp_path.glob(".*partial*"))
    rows = recording_summary(path)
    for entity in (
        "/world/scan",
        "/world/observations",
        "/world/associations",
        "/world/map/lines",
        "/world/map/uncertainty",
        "/world/robot/position",
        "/world/robot/ellipse_95",
        "/metrics/features",
        "/metrics/position_3sigma_m",
        "/timings/step",
        "/timings/update",
    ):
        assert rows[entity] == steps, entity
    assert rows["/world/truth/map"] == 1  # static
    reader = RrdReader(str(path))
    schema = reader.store().schema()
    timelines = {str(c) for c in schema.index_columns()}
    assert any("step" in t for t in timelines) and any("data_time" in t for t in timelines)
    assert reader.blueprints()  # the default layout travels with the file


def test_recording_without_rerun_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from lineslam.errors import DependencyError
    from lineslam.viz.rerun_log import RerunRecorder

    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(DependencyError, match=r"lineslam\[rerun\]"):
        RerunRecorder(Path("/tmp/never.rrd"))
