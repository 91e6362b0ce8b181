"""The plots written with every run: which ones, and that they are real PNGs."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio3
import numpy as np
import pytest

from lineslam.config import Config
from lineslam.jobs.runner import run
from lineslam.sim.source import SimulatedSource
from lineslam.slam.telemetry import Result
from lineslam.viz.plots import write_run_plots


@pytest.fixture(scope="module")
def result() -> Result:
    base = Config()
    cfg = base.model_copy(update={"sim": base.sim.model_copy(update={"max_steps": 40})})
    return run(SimulatedSource(cfg.sim), cfg)


def test_every_plot_is_written_when_truth_is_known(result: Result, tmp_path: Path) -> None:
    files = write_run_plots(result, tmp_path)
    assert [f.name for f in files] == [
        "map.png",
        "pose_error.png",
        "nees.png",
        "map_size.png",
        "step_time.png",
    ]
    for f in files:
        image = iio3.imread(f)
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 600
        assert image[..., :3].std() > 5  # something was drawn


def test_truth_plots_are_skipped_without_truth(result: Result, tmp_path: Path) -> None:
    no_truth = dataclasses.replace(
        result,
        step_truth=np.full_like(result.step_truth, np.nan),
        truth_stamps=np.zeros(0),
        truth_poses=np.zeros((0, 3)),
        truth_map=None,
    )
    names = [f.name for f in write_run_plots(no_truth, tmp_path)]
    assert names == ["map.png", "map_size.png", "step_time.png"]


def test_plotting_never_switches_the_process_backend(tmp_path: Path) -> None:
    # A live-view window needs an interactive backend: importing and using the plots must
    # leave the process-wide backend alone (it used to force Agg at import).
    code = (
        "import matplotlib; matplotlib.use('svg'); "
        "from lineslam.viz import plots; "
        "print(matplotlib.get_backend())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "svg"


def test_map_legend_names_the_paths_and_the_map_kind() -> None:
    import numpy as np

    from lineslam.evaluate import PathTrack
    from lineslam.features.base import FeatureKind
    from lineslam.viz.plots import _map_label, running_mean

    assert _map_label(np.array([int(FeatureKind.POINT)] * 3)).startswith("point map (3 point")
    assert _map_label(np.array([int(FeatureKind.LINE)] * 2)).startswith("line map (2 lines")
    # The running mean of a constant stays constant up to both ends (no zero padding).
    np.testing.assert_allclose(running_mean(np.full(40, 3.0), 11), 3.0)
    assert PathTrack("odometry", "wheel odometry", np.zeros((1, 3))).label == "wheel odometry"


def test_a_real_logs_own_poses_are_drawn_as_a_reference_not_as_truth() -> None:
    from lineslam.viz.plots import truth_label

    assert truth_label("sim") == "true path"
    assert "Vicon" in truth_label("mrclam")
    for kind in ("carmen", "rosbag"):
        label = truth_label(kind)
        assert label.startswith("reference") and "true" not in label
