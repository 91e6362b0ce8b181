"""Frames of the live view and the videos render without a display, and blitting is exact."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lineslam.config import Config
from lineslam.jobs.runner import run
from lineslam.records import TruthMap
from lineslam.sim.source import SimulatedSource
from lineslam.slam.telemetry import StepOutput
from lineslam.viz.scene import ComparisonFrame, Frame


def _sim_steps(
    max_steps: int = 30, clutter: float = 0.0, min_obs: int = 1
) -> tuple[list[StepOutput], TruthMap | None]:
    base = Config()
    cfg = base.model_copy(
        update={
            "sim": base.sim.model_copy(
                update={"scans": True, "max_steps": max_steps, "clutter_rate": clutter}
            ),
            "map": base.map.model_copy(update={"min_observations": min_obs}),
        }
    )
    source = SimulatedSource(cfg.sim)
    steps: list[StepOutput] = []
    run(source, cfg, on_step=steps.append)
    return steps, source.truth_map


@pytest.fixture(scope="module")
def cluttered() -> tuple[list[StepOutput], TruthMap | None]:
    return _sim_steps(20, clutter=2.0)


def _has_colour(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> bool:
    return bool(np.any(np.all(np.abs(img.astype(int) - np.array(rgb)) <= tol, axis=-1)))


def test_frames_render_with_no_display(
    monkeypatch: pytest.MonkeyPatch, cluttered: tuple[list[StepOutput], TruthMap | None]
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    steps, truth = cluttered
    frame = Frame(truth, size=(640, 360), title="test")
    images = []
    for step in steps:
        frame.update(step)
        images.append(frame.render())
    img = images[-1]
    assert img.shape == (360, 640, 3) and img.dtype == np.uint8
    assert _has_colour(img, (31, 119, 180))  # the line map (tab:blue)
    assert _has_colour(img, (214, 39, 40))  # the robot and its path (tab:red)
    assert _has_colour(img, (255, 0, 255))  # clutter that entered the map (min_observations 1)
    assert not np.array_equal(images[0], images[-1])  # the picture follows the run
    # Blitting: the background was drawn once per layout change, not once per frame.
    assert frame.full_draws < len(steps) // 2


def test_cached_background_gives_the_same_picture_as_a_full_redraw(
    cluttered: tuple[list[StepOutput], TruthMap | None],
) -> None:
    steps, truth = cluttered
    frame = Frame(truth, size=(480, 270))
    for step in steps:
        frame.update(step)
        blitted = frame.render()
    frame.invalidate()
    full = frame.render()
    assert np.array_equal(blitted, full)


def test_odd_or_tiny_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="even"):
        Frame(None, size=(641, 360))
    with pytest.raises(ValueError, match="at least"):
        Frame(None, size=(100, 100))


def test_comparison_frame_shows_both_runs_in_one_view() -> None:
    a, truth = _sim_steps(12, clutter=2.0, min_obs=1)
    b, _ = _sim_steps(12, clutter=2.0, min_obs=3)
    assert [s.stamp for s in a] == [s.stamp for s in b]
    frame = ComparisonFrame(truth, ("min 1", "min 3"), size=(640, 360))
    for pair in zip(a, b, strict=True):
        frame.record(pair)
        frame.show(pair)
        img = frame.render()
    assert img.shape == (360, 640, 3)
    left, right = (scene.ax for scene in frame.scenes)
    np.testing.assert_allclose(left.get_xlim(), right.get_xlim(), rtol=1e-9)
    np.testing.assert_allclose(left.get_ylim(), right.get_ylim(), rtol=1e-9)
    spurious = [trail.series.values[-1, 5] for trail in frame.trails]
    assert spurious[0] > spurious[1]


def test_nothing_heavy_is_imported_unless_asked() -> None:
    code = (
        "import sys; import lineslam.cli, lineslam.jobs.runner, lineslam.slam.step, "
        "lineslam.viz.observers, lineslam.jobs.stages; "
        "heavy = [m for m in ('matplotlib', 'imageio', 'rerun', 'PIL') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == ""
