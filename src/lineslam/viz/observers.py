"""Observers of a run: objects called with every ``StepOutput``, composed into one ``on_step``.

The view, the video and the Rerun recording are independent observers; ``Observers`` chains
the ones asked for, with one :class:`~lineslam.viz.playback.Playback` in front (rate) and
behind (pause) them, so the same controls pace all of them. Nothing heavy is imported here:
matplotlib, imageio and rerun are imported by the observer that needs them, when it is built,
and with nothing asked for :func:`observing` yields None, so the filter's hot path is exactly
what it is without this module.

>>> options = ObserverOptions(video=Path("run.mp4"), rate=5.0)          # doctest: +SKIP
>>> with observing(options, None, config, Path("results")) as on_step:   # doctest: +SKIP
...     run_and_write(None, "sim", config, Path("results"), on_step=on_step)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, Self

from lineslam.errors import ConfigError
from lineslam.viz.playback import Playback, TerminalKeys

if TYPE_CHECKING:
    from lineslam.config import Config
    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import StepOutput


class StepObserver(Protocol):
    """What the chain calls. ``close`` finishes (returns the file written, if any); ``abort``
    drops unfinished files after an error."""

    def on_step(self, step: StepOutput) -> None: ...

    def close(self) -> Path | None: ...

    def abort(self) -> None: ...

    def describe(self) -> str: ...


@dataclass(frozen=True)
class ObserverOptions:
    """What to watch or record, and the playback controls (the ``lineslam run`` options)."""

    view: bool = False
    video: Path | None = None
    video_every: int = 1
    video_fps: float = 20.0
    rerun: Path | None = None
    rate: float | None = None
    pause: bool = False
    hold: bool = True  # keep the window open at the end until the user closes it
    title: str = ""

    def __post_init__(self) -> None:
        if self.rate is not None and not self.rate > 0:
            raise ConfigError(f"--rate must be positive, got {self.rate}")
        if self.video_every < 1:
            raise ConfigError(f"--video-every must be ≥ 1, got {self.video_every}")
        if not self.video_fps > 0:
            raise ConfigError(f"--video-fps must be positive, got {self.video_fps}")

    @property
    def records(self) -> bool:
        """Whether anything draws or records (as opposed to only pacing the run)."""
        return self.view or self.video is not None or self.rerun is not None

    @property
    def any(self) -> bool:
        return self.records or self.rate is not None or self.pause


@dataclass
class Observers:
    """The chain passed to the pipeline as ``on_step``."""

    observers: list[tuple[str, StepObserver]] = field(default_factory=list)
    playback: Playback | None = None
    keys: TerminalKeys | None = None
    reports: list[tuple[str, Path | None, str]] = field(default_factory=list)
    steps: int = 0

    def __call__(self, step: StepOutput) -> None:
        self.steps += 1
        if self.playback is not None:
            self.playback.before(step.stamp)
        for _, observer in self.observers:
            observer.on_step(step)
        if self.playback is not None:
            self.playback.after(step.stamp)

    def close(self) -> list[tuple[str, Path | None, str]]:
        """Close every observer (all of them, even if one fails); returns (name, file, note)."""
        error: BaseException | None = None
        for name, observer in self.observers:
            try:
                written = observer.close()
                self.reports.append((name, written, observer.describe()))
            except Exception as err:  # close the others, then re-raise the first failure
                error = error or err
        self.observers = []
        if self.keys is not None:
            self.keys.close()
        if error is not None:
            raise error
        return self.reports

    def abort(self) -> None:
        for _, observer in self.observers:
            with contextlib.suppress(Exception):
                observer.abort()
        self.observers = []
        if self.keys is not None:
            self.keys.close()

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


def build_observers(
    options: ObserverOptions,
    truth_map: TruthMap | None = None,
    *,
    out_dir: Path | None = None,
    scan_params: LineExtractionParams | None = None,
    terminal_keys: bool = True,
) -> Observers:
    """The observers ``options`` ask for, sharing one Playback."""
    playback = Playback(options.rate, options.pause) if options.rate or options.pause else None
    chain = Observers(playback=playback)
    try:
        if options.view:
            from lineslam.viz.view import LiveView

            view = LiveView(
                truth_map,
                playback,
                snapshot=None if out_dir is None else Path(out_dir) / "view.png",
                hold=options.hold,
                title=options.title,
                scan_params=scan_params,
            )
            chain.observers.append(("view", view))
        if options.video is not None:
            from lineslam.viz.video import VideoRecorder

            video = VideoRecorder(
                options.video,
                truth_map,
                every=options.video_every,
                fps=options.video_fps,
                rate=options.rate,
                title=options.title,
                scan_params=scan_params,
            )
            chain.observers.append(("video", video))
        if options.rerun is not None:
            from lineslam.viz.rerun_log import RerunRecorder

            chain.observers.append(
                ("rerun", RerunRecorder(options.rerun, truth_map, scan_params=scan_params))
            )
    except BaseException:
        chain.abort()
        raise
    window = any(name == "view" and _is_window(obs) for name, obs in chain.observers)
    if playback is not None and options.pause and terminal_keys and not window:
        chain.keys = TerminalKeys(playback)
        if not chain.keys.active:
            chain.abort()
            raise ConfigError(
                "--pause needs keys: a view window (--view on a desktop) or a terminal on stdin"
            )
    return chain


def _is_window(observer: StepObserver) -> bool:
    from lineslam.viz.view import LiveView

    return isinstance(observer, LiveView) and observer.window


def source_truth_map(source_path: Path | None, config: Config) -> TruthMap | None:
    """The known map of a source (the simulator's walls, MRCLAM's landmarks), or None.

    Opening a source only reads its header, so this is cheap; it runs only when something is
    drawn or recorded.
    """
    from lineslam.sources import open_source

    with open_source(source_path, config.source, config.sim) as source:
        return source.truth_map


def run_title(config: Config, source_path: Path | None) -> str:
    """A one-line description of a run for frame titles."""
    name = source_path.name if source_path is not None else "simulated world"
    parts = [name, f"stage {config.stage}"]
    if config.stage == "slam":
        parts.append(f"min_observations {config.map.min_observations}")
        parts.append(f"{config.association.method.upper()} at {config.association.confidence:g}")
    if source_path is None and config.sim.clutter_rate > 0:
        parts.append(f"clutter {config.sim.clutter_rate:g}/scan")
    return " — ".join(parts)


@contextlib.contextmanager
def observing(
    options: ObserverOptions,
    source_path: Path | None,
    config: Config,
    out_dir: Path | None = None,
) -> Iterator[Observers | None]:
    """The observer chain for a run (None when nothing is asked for); closed on exit.

    An exception in the run drops unfinished videos and recordings; Ctrl-C (which the
    pipeline turns into the end of the run) closes them, so what was written stays playable.
    """
    if not options.any:
        yield None
        return
    truth_map = source_truth_map(source_path, config) if options.records else None
    title = options.title or run_title(config, source_path)
    if title != options.title:
        from dataclasses import replace

        options = replace(options, title=title)
    if options.view and out_dir is not None:
        from lineslam.files import prepare_folder

        prepare_folder(out_dir)  # the off-screen view writes its snapshots there
    chain = build_observers(options, truth_map, out_dir=out_dir, scan_params=config.extraction)
    with chain:
        yield chain
