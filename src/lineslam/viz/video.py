"""Videos of a run: H.264 MP4 through imageio's ffmpeg plugin, or a GIF when ffmpeg is missing.

``VideoWriter`` is the file: frames go to a hidden partial file next to the target and are
renamed onto it on ``close()``, so a video is there whole or not at all. Ctrl-C is held back
while a frame or the trailer is being written, and the pipeline turns Ctrl-C into a normal end
of the run, so an interrupted run still closes its video properly and what was written plays.
``VideoRecorder`` is the observer: it draws a :class:`~lineslam.viz.scene.Frame` for the steps
it keeps (every K-th step, or with a playback rate: one frame per rate/fps of data time).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from lineslam.errors import OutputError

if TYPE_CHECKING:
    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import StepOutput

VIDEO_SUFFIXES = frozenset({".mp4", ".mkv", ".mov", ".avi", ".webm"})
#: GIF frames are halved above this width: a GIF keeps every frame in memory until closed.
GIF_MAX_WIDTH = 640


def ffmpeg_available() -> bool:
    """True when imageio-ffmpeg can give an ffmpeg binary (its own or the system's)."""
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError, OSError):
        return False
    return True


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """Hold Ctrl-C back until the block is done (a frame half written would corrupt the file).

    Only possible in the main thread; elsewhere the block runs unprotected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def remember(signum: int, _frame: FrameType | None) -> None:
        caught.append(signum)

    previous = signal.signal(signal.SIGINT, remember)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


class VideoWriter:
    """Frames (h, w, 3) uint8 into ``path``: MP4 via ffmpeg, else a GIF (whole or nothing).

    When ffmpeg is not available and ``path`` is not a .gif, the video is written as a GIF next
    to it (``path`` with the suffix .gif); ``path`` always tells where the file goes.
    """

    def __init__(self, path: str | Path, fps: float = 20.0, *, use_ffmpeg: bool | None = None):
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        target = Path(path)
        suffix = target.suffix.lower()
        if suffix != ".gif" and suffix not in VIDEO_SUFFIXES:
            raise OutputError(
                f"{target}: unknown video type {suffix or '(none)'!r}; use .mp4 (or .gif)"
            )
        if use_ffmpeg is None:
            use_ffmpeg = suffix != ".gif" and ffmpeg_available()
        self.fell_back = suffix != ".gif" and not use_ffmpeg
        self.format = "ffmpeg" if use_ffmpeg else "gif"
        self.path = target if use_ffmpeg or suffix == ".gif" else target.with_suffix(".gif")
        if not self.path.parent.is_dir():
            raise OutputError(f"{self.path}: folder {self.path.parent} does not exist")
        self.fps = float(fps)
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (width, height) of the frames
        self._partial = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self._writer: Any = None
        self._gif_frames: list[Any] = []
        self._closed = False

    def append(self, frame: np.ndarray) -> None:
        """Add one frame; every frame must have the size of the first."""
        if self._closed:
            raise OutputError(f"{self.path}: video already closed")
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frames must be (h, w, 3) uint8, got {frame.shape} {frame.dtype}")
        h, w = frame.shape[:2]
        if self.size is None:
            if self.format == "ffmpeg" and (w % 2 or h % 2):
                raise ValueError(f"H.264 needs even frame sizes, got {w}×{h}")
            self.size = (w, h)
        elif self.size != (w, h):
            raise ValueError(f"frame size changed from {self.size} to {(w, h)}")
        with _sigint_held():
            if self.format == "ffmpeg":
                self._ffmpeg_append(frame)
            else:
                self._gif_append(frame)
            self.frames += 1

    def _ffmpeg_append(self, frame: np.ndarray) -> None:
        if self._writer is None:
            import imageio.v2 as iio

            try:
                self._writer = iio.get_writer(
                    self._partial,
                    format="FFMPEG",
                    mode="I",
                    fps=self.fps,
                    codec="libx264",
                    pixelformat="yuv420p",
                    macro_block_size=2,
                    quality=None,
                    output_params=["-crf", "23", "-preset", "veryfast"],
                    ffmpeg_log_level="error",
                )
            except (OSError, RuntimeError) as err:
                raise OutputError(f"{self.path}: cannot start ffmpeg: {err}") from err
        self._writer.append_data(frame)

    def _gif_append(self, frame: np.ndarray) -> None:
        from PIL import Image

        image = Image.fromarray(frame)
        if image.width > GIF_MAX_WIDTH:
            image = image.resize((image.width // 2, image.height // 2), Image.Resampling.BILINEAR)
        # Palette images hold one byte per pixel: the frames kept until close stay small.
        self._gif_frames.append(image.quantize(colors=128, dither=Image.Dither.NONE))

    @property
    def duration_s(self) -> float:
        return self.frames / self.fps

    def close(self) -> Path | None:
        """Finish the file and move it into place; None (and no file) if no frame came."""
        if self._closed:
            return self.path if self.frames else None
        self._closed = True
        try:
            with _sigint_held():
                if self.format == "ffmpeg":
                    if self._writer is not None:
                        self._writer.close()
                elif self._gif_frames:
                    first, *rest = self._gif_frames
                    first.save(
                        self._partial,
                        format="GIF",
                        save_all=True,
                        append_images=rest,
                        duration=max(20, round(1000.0 / self.fps)),
                        loop=0,
                    )
                    self._gif_frames = []
                if self.frames == 0:
                    self._partial.unlink(missing_ok=True)
                    return None
                os.replace(self._partial, self.path)
        except OSError as err:
            self._partial.unlink(missing_ok=True)
            raise OutputError(f"{self.path}: cannot write the video: {err}") from err
        return self.path

    def abort(self) -> None:
        """Drop the video (after an error): no file is left behind."""
        self._closed = True
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
        self._gif_frames = []
        self._partial.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()
        else:
            self.abort()


class FramePicker:
    """Which steps become video frames, and how many times each is shown.

    Without a rate: every ``every``-th step, once. With a rate R: the video runs at R× data
    time, so a frame is due every R / fps seconds of data time; a step after a long gap is
    repeated (at most ``max_hold_s`` of video) so the video's clock follows the data's.
    """

    def __init__(
        self, every: int = 1, fps: float = 20.0, rate: float | None = None, max_hold_s: float = 2.0
    ) -> None:
        if every < 1:
            raise ValueError(f"every must be ≥ 1, got {every}")
        self.every = every
        self.interval = None if rate is None else rate / fps
        self.max_repeat = max(1, round(max_hold_s * fps))
        self._seen = 0
        self._next_due: float | None = None

    def copies(self, stamp: float) -> int:
        """How many frames the step at ``stamp`` becomes (0: skipped)."""
        seen = self._seen
        self._seen += 1
        if self.interval is None:
            return 1 if seen % self.every == 0 else 0
        if self._next_due is None:
            self._next_due = stamp + self.interval
            return 1
        if stamp < self._next_due:
            return 0
        n = int((stamp - self._next_due) // self.interval) + 1
        self._next_due += n * self.interval
        return min(n, self.max_repeat)


class VideoRecorder:
    """The video observer: one :class:`Frame` drawn into a :class:`VideoWriter`.

    The last step is always drawn on close, so a video ends on the final map.
    """

    def __init__(
        self,
        path: str | Path,
        truth_map: TruthMap | None = None,
        *,
        every: int = 1,
        fps: float = 20.0,
        rate: float | None = None,
        size: tuple[int, int] | None = None,
        title: str = "",
        scan_params: LineExtractionParams | None = None,
        use_ffmpeg: bool | None = None,
    ) -> None:
        from lineslam.viz.scene import DEFAULT_SIZE, Frame

        self.writer = VideoWriter(path, fps, use_ffmpeg=use_ffmpeg)
        self.frame = Frame(
            truth_map, size=size or DEFAULT_SIZE, title=title, scan_params=scan_params
        )
        self.picker = FramePicker(every, fps, rate)
        self._last: StepOutput | None = None
        self._last_drawn = True
        self.steps = 0

    @property
    def path(self) -> Path:
        return self.writer.path

    def on_step(self, step: StepOutput) -> None:
        self.frame.record(step)
        self.steps += 1
        copies = self.picker.copies(step.stamp)
        self._last, self._last_drawn = step, copies > 0
        if copies:
            self.frame.show(step)
            image = self.frame.render()
            for _ in range(copies):
                self.writer.append(image)

    def close(self) -> Path | None:
        try:
            if self._last is not None and not self._last_drawn:
                self.frame.show(self._last)
                self.writer.append(self.frame.render())
                self._last_drawn = True
        finally:
            written = self.writer.close()
        return written

    def abort(self) -> None:
        self.writer.abort()

    def describe(self) -> str:
        w, h = self.writer.size or (0, 0)
        kind = "GIF (ffmpeg not found)" if self.writer.fell_back else self.writer.format
        return (
            f"{self.writer.frames} frames, {self.writer.duration_s:.1f} s at "
            f"{self.writer.fps:g} fps, {w}×{h}, {kind}"
        )
