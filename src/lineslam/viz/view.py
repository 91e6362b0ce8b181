"""The live view of a run (``lineslam run --view``): lineslam's rviz.

On a desktop it is a matplotlib window showing the same :class:`~lineslam.viz.scene.Frame` as
the videos, redrawn at most ``max_fps`` times a second by blitting. Keys in the window:
``n`` / → one filter step, space run/pause, ``q`` stop the run (results are still written).
Without a display (or without an interactive matplotlib backend) the frame is rendered
off-screen and written to ``view.png`` in the results folder about once a second, so the run
can be watched with any image viewer; key events can still be fed programmatically.
"""

from __future__ import annotations

import io
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lineslam.viz.playback import Playback, handle_key

if TYPE_CHECKING:
    from matplotlib.backend_bases import KeyEvent
    from matplotlib.figure import Figure

    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import StepOutput


def has_display() -> bool:
    """Whether a window could be shown (macOS and Windows always; X11/Wayland by variable)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _window_figure(size: tuple[int, int], dpi: int) -> Figure | None:
    """A pyplot figure on an interactive backend, or None if there is none to be had."""
    if not has_display():
        return None
    try:
        import matplotlib.pyplot as plt
        from matplotlib.backends import BackendFilter, backend_registry

        interactive = backend_registry.list_builtin(BackendFilter.INTERACTIVE)
        if plt.get_backend().lower() not in interactive:
            return None
        fig = plt.figure("lineslam", figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
        # matplotlib's default keys (g: grid, l: log scale, ...) would change the axes behind
        # the cached background; the view's own keys replace them.
        manager = fig.canvas.manager
        if manager is not None and manager.key_press_handler_id is not None:
            fig.canvas.mpl_disconnect(manager.key_press_handler_id)
        plt.show(block=False)
    except (ImportError, RuntimeError):
        return None
    return fig


class LiveView:
    """The view observer: a window when possible, else off-screen snapshots."""

    def __init__(
        self,
        truth_map: TruthMap | None = None,
        playback: Playback | None = None,
        *,
        window: bool | None = None,
        snapshot: Path | None = None,
        snapshot_every_s: float = 1.0,
        max_fps: float = 20.0,
        hold: bool = False,
        title: str = "",
        scan_params: LineExtractionParams | None = None,
        size: tuple[int, int] | None = None,
    ) -> None:
        from lineslam.viz.scene import DEFAULT_SIZE, DPI, Frame

        size = size or DEFAULT_SIZE
        fig = _window_figure(size, DPI) if window is not False else None
        self.window = fig is not None
        self.frame = Frame(truth_map, size=size, title=title, scan_params=scan_params, figure=fig)
        self.playback = playback
        self.snapshot = snapshot
        self.snapshot_every_s = snapshot_every_s
        self.min_interval_s = 1.0 / max_fps if max_fps > 0 else 0.0
        self.hold = hold
        self.drawn = 0
        self.steps = 0
        self._closed_by_user = False
        self._last_draw = -float("inf")
        self._last_snapshot = -float("inf")
        self._last: StepOutput | None = None
        self._dirty = False
        canvas: Any = self.frame.figure.canvas
        canvas.mpl_connect("key_press_event", self.on_key)
        if self.window:
            canvas.mpl_connect("close_event", self._on_close)
            canvas.mpl_connect("resize_event", self._on_resize)
            if playback is not None:
                playback.set_pump(self._pump)

    # -- events ---------------------------------------------------------------------------------

    def on_key(self, event: KeyEvent) -> None:
        """Window key → playback (n / → step, space toggle, q stop)."""
        if self.playback is not None:
            handle_key(self.playback, event.key)

    def _on_close(self, _event: Any) -> None:
        # The run goes on without a view; a paused run must not wait for a window that is gone.
        self._closed_by_user = True
        if self.playback is not None:
            self.playback.set_pump(None)
            self.playback.resume()

    def _on_resize(self, _event: Any) -> None:
        self.frame.scene.apply_bounds()
        self.frame.invalidate()

    def _pump(self, seconds: float) -> None:
        """Wait while the window keeps handling events (pause, rate limiting)."""
        if self._closed_by_user:
            time.sleep(seconds)
            return
        if self._dirty and self._last is not None:
            self._draw(self._last)
        self.frame.figure.canvas.start_event_loop(seconds)

    # -- steps ----------------------------------------------------------------------------------

    def on_step(self, step: StepOutput) -> None:
        self.frame.record(step)
        self.steps += 1
        self._last = step
        self._dirty = True
        if self._closed_by_user:
            return
        now = time.monotonic()
        paused = self.playback is not None and self.playback.paused
        if paused or now - self._last_draw >= self.min_interval_s:
            self._draw(step, force_snapshot=paused)

    def _draw(self, step: StepOutput, force_snapshot: bool = False) -> None:
        self.frame.show(step)
        self.drawn += 1
        self._dirty = False
        self._last_draw = time.monotonic()
        if self.window:
            self.frame.draw()
            canvas: Any = self.frame.figure.canvas
            canvas.blit(self.frame.figure.bbox)
            canvas.flush_events()
        elif self.snapshot is not None and (
            force_snapshot or self._last_draw - self._last_snapshot >= self.snapshot_every_s
        ):
            self._write_snapshot()

    def render(self) -> Any:
        """The picture the view shows now, as (h, w, 3) uint8."""
        return self.frame.render()

    def _write_snapshot(self) -> Path | None:
        if self.snapshot is None:
            return None
        from PIL import Image

        from lineslam.files import atomic_write

        buf = io.BytesIO()
        Image.fromarray(self.frame.render()).save(buf, format="PNG", compress_level=1)
        self._last_snapshot = time.monotonic()
        return atomic_write(self.snapshot, buf.getvalue())

    def close(self) -> Path | None:
        """Show the final step; in a window, wait for the user to close it if ``hold``."""
        if self._last is not None and self._dirty and not self._closed_by_user:
            self._draw(self._last)
        if self.window:
            if self.hold and not self._closed_by_user:
                import matplotlib.pyplot as plt

                if self.playback is not None:
                    self.playback.set_pump(None)
                plt.show(block=True)
            return None
        if self._last is not None:
            return self._write_snapshot()
        return None

    def abort(self) -> None:
        self.hold = False
        self.close()

    def describe(self) -> str:
        where = "in a window" if self.window else "off-screen"
        return f"{self.drawn} of {self.steps} steps drawn {where}"
