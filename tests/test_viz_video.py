"""Videos decode to the expected frames and size; GIF fallback; whole-or-nothing; Ctrl-C."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as iio
import imageio.v3 as iio3
import numpy as np
import pytest

from lineslam.config import Config
from lineslam.errors import OutputError
from lineslam.jobs.runner import run
from lineslam.sim.source import SimulatedSource
from lineslam.slam.telemetry import StepOutput
from lineslam.viz.video import FramePicker, VideoRecorder, VideoWriter, ffmpeg_available

SIZE = (640, 360)

needs_ffmpeg = pytest.mark.skipif(not ffmpeg_available(), reason="no ffmpeg binary")


def _config(max_steps: int) -> Config:
    base = Config()
    return base.model_copy(
        update={"sim": base.sim.model_copy(update={"scans": True, "max_steps": max_steps})}
    )


def _decode_mp4(path: Path) -> tuple[int, tuple[int, ...]]:
    reader = iio.get_reader(path, format="FFMPEG")  # type: ignore[arg-type]
    try:
        frames = [frame for frame in reader]
    finally:
        reader.close()
    return len(frames), frames[0].shape


def _record(
    path: Path,
    steps: int,
    every: int = 1,
    size: tuple[int, int] = SIZE,
    use_ffmpeg: bool | None = None,
) -> VideoRecorder:
    cfg = _config(steps)
    source = SimulatedSource(cfg.sim)
    rec = VideoRecorder(
        path, source.truth_map, every=every, size=size, fps=10, use_ffmpeg=use_ffmpeg
    )
    result = run(source, cfg, on_step=rec.on_step)
    assert result.steps == steps + 1
    rec.close()
    return rec


@needs_ffmpeg
def test_short_video_decodes_to_the_expected_frames_and_size(tmp_path: Path) -> None:
    path = tmp_path / "run.mp4"
    rec = _record(path, 11)  # 12 filter steps
    count, shape = _decode_mp4(path)
    assert count == rec.writer.frames == 12
    assert shape == (SIZE[1], SIZE[0], 3)
    assert rec.writer.duration_s == pytest.approx(1.2)
    assert not list(tmp_path.glob(".*partial*"))  # the partial file was renamed


@needs_ffmpeg
def test_every_kth_step_and_always_the_last(tmp_path: Path) -> None:
    path = tmp_path / "every.mp4"
    _record(path, 10, every=4)  # steps 0..10: frames at 0, 4, 8 and the final step 10
    count, _ = _decode_mp4(path)
    assert count == 4


def test_gif_fallback_when_ffmpeg_is_missing(tmp_path: Path) -> None:
    path = tmp_path / "run.mp4"
    rec = _record(path, 7, size=(960, 540), use_ffmpeg=False)
    assert rec.path == tmp_path / "run.gif" and rec.writer.fell_back
    assert not path.exists()
    frames = iio3.imread(rec.path, index=None)
    assert frames.shape[0] == 8
    assert frames.shape[1:3] == (270, 480)  # halved above 640 wide: GIFs stay in memory


@needs_ffmpeg
def test_ctrl_c_closes_the_video_and_keeps_what_was_written(tmp_path: Path) -> None:
    cfg = _config(40)
    source = SimulatedSource(cfg.sim)
    path = tmp_path / "stopped.mp4"
    rec = VideoRecorder(path, source.truth_map, size=SIZE)

    def on_step(step: StepOutput) -> None:
        rec.on_step(step)
        if step.index == 5:
            raise KeyboardInterrupt

    result = run(source, cfg, on_step=on_step)
    assert result.interrupted and result.steps == 6
    rec.close()
    count, _ = _decode_mp4(path)
    assert count == 6


def test_abort_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "x.gif"
    writer = VideoWriter(path, 10)
    writer.append(np.zeros((240, 320, 3), dtype=np.uint8))
    writer.abort()
    assert not path.exists() and not list(tmp_path.iterdir())
    empty = VideoWriter(tmp_path / "none.gif", 10)
    assert empty.close() is None and not list(tmp_path.iterdir())


def test_frames_must_keep_their_size_and_paths_must_be_sane(tmp_path: Path) -> None:
    writer = VideoWriter(tmp_path / "x.gif", 10)
    writer.append(np.zeros((240, 320, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="size changed"):
        writer.append(np.zeros((240, 322, 3), dtype=np.uint8))
    writer.abort()
    with pytest.raises(OutputError, match="unknown video type"):
        VideoWriter(tmp_path / "x.txt")
    with pytest.raises(OutputError, match="does not exist"):
        VideoWriter(tmp_path / "missing" / "x.mp4")


def test_frame_picker_follows_data_time_with_a_rate() -> None:
    # Rate 2 at 10 fps: one frame per 0.2 s of data time.
    picker = FramePicker(fps=10.0, rate=2.0)
    stamps = np.arange(0.0, 2.0 + 1e-9, 0.1)  # 21 steps over 2 s of data
    copies = [picker.copies(float(t)) for t in stamps]
    assert sum(copies) == 11  # 2 s of data at 2× → 1 s of video at 10 fps, + the first frame
    gap = FramePicker(fps=10.0, rate=1.0)
    assert [gap.copies(t) for t in (0.0, 0.1, 0.65)] == [1, 1, 5]  # a gap is held, not skipped
    every = FramePicker(every=3)
    assert [every.copies(float(t)) for t in range(7)] == [1, 0, 0, 1, 0, 0, 1]
