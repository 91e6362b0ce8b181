"""Composing observers: nothing when nothing is asked; view + video + Rerun; errors; the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from lineslam.cli import app
from lineslam.config import Config
from lineslam.errors import ConfigError
from lineslam.jobs.runner import run
from lineslam.sim.source import SimulatedSource
from lineslam.slam.telemetry import StepOutput
from lineslam.viz.observers import ObserverOptions, build_observers, observing


def _config(max_steps: int = 8) -> Config:
    base = Config()
    return base.model_copy(
        update={"sim": base.sim.model_copy(update={"scans": True, "max_steps": max_steps})}
    )


def test_nothing_asked_means_no_observer_at_all() -> None:
    with observing(ObserverOptions(), None, Config()) as chain:
        assert chain is None


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"rate": 0.0}, "rate"), ({"video_every": 0}, "every"), ({"video_fps": -1.0}, "fps")],
)
def test_bad_options_are_config_errors(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ObserverOptions(**kwargs)  # type: ignore[arg-type]


def test_view_video_and_recording_together(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    cfg = _config()
    options = ObserverOptions(
        view=True, video=tmp_path / "run.gif", rerun=tmp_path / "run.rrd", hold=False
    )
    with observing(options, None, cfg, tmp_path) as chain:
        assert chain is not None
        assert [name for name, _ in chain.observers] == ["view", "video", "rerun"]
        result = run(SimulatedSource(cfg.sim), cfg, on_step=chain)
    assert chain.steps == result.steps == 9
    written = {name: path for name, path, _ in chain.reports}
    assert written == {
        "view": tmp_path / "view.png",  # no display here: the view renders off-screen
        "video": tmp_path / "run.gif",
        "rerun": tmp_path / "run.rrd",
    }
    assert all(p is not None and p.stat().st_size > 0 for p in written.values())


def test_a_failing_run_leaves_no_half_written_files(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    cfg = _config()
    options = ObserverOptions(video=tmp_path / "bad.gif", rerun=tmp_path / "bad.rrd")
    chain = build_observers(options)

    def on_step(step: StepOutput) -> None:
        chain(step)
        if step.index == 3:
            raise RuntimeError("a bug")

    with pytest.raises(RuntimeError), chain:
        run(SimulatedSource(cfg.sim), cfg, on_step=on_step)
    assert list(tmp_path.iterdir()) == []


def test_cli_run_with_video_recording_and_view(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    out = tmp_path / "out"
    video, rrd = tmp_path / "run.mp4", tmp_path / "run.rrd"
    res = CliRunner().invoke(
        app,
        [
            "run",
            "--laps",
            "0.05",
            "-q",
            "--out",
            str(out),
            "--view",
            "--video",
            str(video),
            "--video-every",
            "2",
            "--rerun",
            str(rrd),
        ],
    )
    assert res.exit_code == 0, res.output
    assert video.stat().st_size > 0 and rrd.stat().st_size > 0
    assert (out / "view.png").is_file() and (out / "pose_error.png").is_file()
    assert "video:" in res.output and "rerun:" in res.output
    bad = CliRunner().invoke(app, ["run", "--laps", "0.05", "-q", "--rate", "-1"])
    assert bad.exit_code == 2 and "rate" in bad.output


def test_pause_without_any_way_to_press_a_key_is_refused() -> None:
    # No window (no display) and stdin is not a terminal (pytest): the run would wait forever.
    with pytest.raises(ConfigError, match="--pause needs keys"):
        build_observers(ObserverOptions(pause=True))
    chain = build_observers(ObserverOptions(pause=True), terminal_keys=False)  # keys from code
    assert chain.playback is not None and chain.playback.paused
    chain.close()
