"""The `stages` job: four videos, each showing what its stage must show."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as iio
import numpy as np
import pytest
from typer.testing import CliRunner

from lineslam.cli import app
from lineslam.config import Config
from lineslam.jobs.stages import (
    STAGE_VIDEOS,
    StagesOptions,
    StagesSummary,
    run_stages,
    stage_configs,
)
from lineslam.viz.video import ffmpeg_available

MAX_STEPS = 12  # → 13 filter steps
SIZE = (480, 270)

pytestmark = pytest.mark.skipif(not ffmpeg_available(), reason="no ffmpeg binary")


def _short() -> Config:
    base = Config()
    return base.model_copy(update={"sim": base.sim.model_copy(update={"max_steps": MAX_STEPS})})


@pytest.fixture(scope="module")
def summary(tmp_path_factory: pytest.TempPathFactory) -> StagesSummary:
    out = tmp_path_factory.mktemp("stages")
    options = StagesOptions(size=SIZE, results=False, clutter_rate=3.0)
    return run_stages(None, "sim", _short(), out, options)


def _frames(path: str) -> tuple[int, tuple[int, ...]]:
    reader = iio.get_reader(path, format="FFMPEG")  # type: ignore[arg-type]
    try:
        frames = [f for f in reader]
    finally:
        reader.close()
    return len(frames), frames[0].shape


def test_four_videos_decode_with_one_frame_per_step(summary: StagesSummary) -> None:
    assert [v.name for v in summary.videos] == list(STAGE_VIDEOS)
    for v in summary.videos:
        assert Path(v.path).name == f"{v.name}.mp4"
        count, shape = _frames(v.path)
        assert count == v.frames == MAX_STEPS + 1
        assert shape == (SIZE[1], SIZE[0], 3) and (v.width, v.height) == SIZE
        assert v.duration_s == pytest.approx(v.frames / v.fps)
        assert v.bytes == Path(v.path).stat().st_size
    stored = json.loads((summary.out_dir / "stages.json").read_text())
    assert [v["name"] for v in stored["videos"]] == list(STAGE_VIDEOS)


def test_each_video_shows_its_stage(summary: StagesSummary) -> None:
    facts = {v.name: v.facts for v in summary.videos}
    pred, aug, slam, opt = (facts[name] for name in STAGE_VIDEOS)
    # Prediction: no map, and the uncertainty only grows.
    assert pred["features_final"] == 0
    assert pred["sigma3_last_m"] > 3 * pred["sigma3_first_m"]
    assert pred["det_p_nondecreasing_fraction"] == 1.0
    # Augmentation: every step adds features; nothing is ever matched.
    assert aug["state_never_shrinks"] and aug["steps_state_grew_fraction"] >= 0.95
    assert aug["features_final"] > 5 * aug["truth_features"]
    # SLAM: the map stays the size of the world and the pose stays certain.
    assert slam["features_final"] <= slam["truth_features"] + 2
    assert slam["sigma3_max_m"] < pred["sigma3_last_m"]
    # Optional part: clutter enters the map with min_observations 1, not with 3.
    one, three = opt["min_observations_1"], opt["min_observations_3"]
    assert one["spurious_final"] > 5 and three["spurious_final"] <= 1
    assert one["features_final"] > three["features_final"]


def test_a_reference_trajectory_adds_an_aligned_ate(tmp_path: Path) -> None:
    from lineslam.sim.source import SimulatedSource
    from lineslam.sources.tum import write_tum

    cfg = _short()
    source = SimulatedSource(cfg.sim)
    stamps = cfg.sim.start_stamp + cfg.sim.dt_s * np.arange(len(source.trajectory))
    reference = write_tum(tmp_path / "truth.tum", stamps, source.trajectory)
    options = StagesOptions(size=SIZE, results=False)
    summary = run_stages(None, "sim", cfg, tmp_path, options, ("slam",), reference=reference)
    facts = summary.videos[0].facts
    # The reference is the truth, so aligned ATE is at most the unaligned one.
    assert facts["reference_ate_rmse_m"] <= facts["ate_rmse_m"] + 1e-9
    assert "ATE vs reference" in summary.videos[0].shows


def test_stage_configurations() -> None:
    configs = stage_configs(_short(), "sim", StagesOptions(min_observations=4))
    assert configs["prediction"][0].stage == "predict"
    assert configs["state_augmentation"][0].stage == "augment"
    slam = configs["slam"][0]
    assert slam.stage == "slam" and slam.map.min_observations == 1 and slam.sim.clutter_rate == 0
    a, b = configs["slam_with_optional_part"]
    assert (a.map.min_observations, b.map.min_observations) == (1, 4)
    assert a.sim.clutter_rate > 0 and a.sim.clutter_rate == b.sim.clutter_rate
    assert all(c.sim.scans for cs in configs.values() for c in cs)  # scans are drawn
    real = stage_configs(Config(), "carmen", StagesOptions(augment_max_scans=50))
    assert real["state_augmentation"][0].source.max_scans == 50
    assert real["slam"][0].source.max_scans is None


def test_cli_stages_subset(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app,
        [
            "stages",
            "--out",
            str(tmp_path),
            "--laps",
            "0.05",
            "--only",
            "prediction",
            "--no-results",
        ],
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "prediction.mp4").stat().st_size > 0
    assert not (tmp_path / "slam.mp4").exists()
    bad = CliRunner().invoke(app, ["stages", "--only", "nope", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "unknown" in bad.output
