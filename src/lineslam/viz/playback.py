"""Playback control shared by the live view, the video and the Rerun recording.

The lab's launch files run the filter at a chosen frequency and can start paused; ``Playback``
does the same for a lineslam run. It sits in the observer chain (see observers.py) and is
called twice per filter step:

* ``before(step)``: with ``rate`` R, sleeps until data time has advanced R× real time since
  the run (or the last pause) started;
* ``after(step)``: while paused, blocks until ``step()`` (one key press = one filter step) or
  ``toggle()``/``resume()``.

Keys come from the window (matplotlib key events, see view.py), from a terminal
(:class:`TerminalKeys`) or from code: ``step()``, ``toggle()``, ``stop()`` are thread-safe, and
``wait_for_block(n)`` lets a driver (a test, a GUI) wait until the run is blocked again.
``stop()`` makes the run end as if Ctrl-C had been pressed (the pipeline returns what it has).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self

#: Waits up to the given seconds while keeping a GUI responsive (default: a plain wait).
Pump = Callable[[float], None]

#: Longest single wait; keeps a window's event loop and stop() responsive.
_SLICE_S = 0.05


class Playback:
    """Rate limiting and run / pause / single-step control of a run."""

    def __init__(
        self,
        rate: float | None = None,
        paused: bool = False,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if rate is not None and not (rate > 0.0 and math.isfinite(rate)):
            raise ValueError(f"rate must be a positive number, got {rate}")
        self.rate = rate
        self._clock = clock
        self._cond = threading.Condition()
        self._paused = paused
        self._tokens = 0
        self._stopped = False
        self._blocks = 0
        self._blocked = False
        self._anchor: tuple[float, float] | None = None  # (real time, data time)
        self._pump: Pump | None = None

    # -- controls (any thread) ----------------------------------------------------------------

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def blocked(self) -> bool:
        """True while the run waits for a key."""
        return self._blocked

    @property
    def stopped(self) -> bool:
        return self._stopped

    def step(self) -> None:
        """Let exactly one more filter step through (pauses if running)."""
        with self._cond:
            self._paused = True
            self._tokens += 1
            self._cond.notify_all()

    def toggle(self) -> None:
        """Run ↔ pause."""
        with self._cond:
            self._paused = not self._paused
            self._tokens = 0
            self._anchor = None
            self._cond.notify_all()

    def pause(self) -> None:
        with self._cond:
            self._paused = True
            self._cond.notify_all()

    def resume(self) -> None:
        with self._cond:
            self._paused = False
            self._tokens = 0
            self._anchor = None
            self._cond.notify_all()

    def stop(self) -> None:
        """End the run at the next step boundary (like Ctrl-C)."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    def set_pump(self, pump: Pump | None) -> None:
        """Route waiting through ``pump`` (a window's event loop) instead of a plain wait."""
        self._pump = pump

    def wait_for_block(self, count: int, timeout: float = 10.0) -> bool:
        """Wait until the run has blocked ``count`` times in total (for drivers and tests)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._blocks < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    @property
    def blocks(self) -> int:
        """How many times the run has blocked waiting for a key."""
        return self._blocks

    # -- the run's side (the pipeline thread) ---------------------------------------------------

    def before(self, stamp: float) -> None:
        """Rate limiting: sleep until ``stamp`` is due (skipped while single-stepping)."""
        self._check_stop()
        if self.rate is None or self._paused:
            return
        now = self._clock()
        if self._anchor is None:
            self._anchor = (now, stamp)
            return
        real0, data0 = self._anchor
        due = real0 + (stamp - data0) / self.rate
        while not self._paused and not self._stopped:
            left = due - self._clock()
            if left <= 0:
                break
            self._wait(min(left, _SLICE_S))
        self._check_stop()

    def after(self, stamp: float) -> None:
        """Pause: block until one step is allowed or the run resumes."""
        with self._cond:
            if not self._paused or self._stopped:
                self._check_stop()
                return
            if self._tokens > 0:
                self._tokens -= 1
                self._check_stop()
                return
            self._blocks += 1
            self._blocked = True
            self._cond.notify_all()
        try:
            while True:
                with self._cond:
                    if self._stopped or not self._paused:
                        break
                    if self._tokens > 0:
                        self._tokens -= 1
                        break
                self._wait(_SLICE_S)
        finally:
            with self._cond:
                self._blocked = False
                self._anchor = (self._clock(), stamp)
        self._check_stop()

    def _wait(self, seconds: float) -> None:
        pump = self._pump
        if pump is not None:
            pump(seconds)
            return
        with self._cond:
            self._cond.wait(seconds)

    def _check_stop(self) -> None:
        if self._stopped:
            raise KeyboardInterrupt


class TerminalKeys:
    """Keys from a terminal when there is no window: n = one step, space = run/pause, q = stop.

    Puts the terminal in cbreak mode (keys arrive without Enter, nothing is echoed) for the
    lifetime of the object and restores it on ``close()``. Does nothing when stdin is not a
    terminal (pipes, tests, CI).
    """

    def __init__(self, playback: Playback) -> None:
        self.playback = playback
        self.active = False
        self._saved: list[Any] | None = None
        self._thread: threading.Thread | None = None
        self._quit = threading.Event()
        if not sys.stdin.isatty():
            return
        try:
            import termios
            import tty
        except ImportError:  # Windows
            return
        fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self.active = True
        self._thread = threading.Thread(target=self._read, name="lineslam-keys", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        import select

        fd = sys.stdin.fileno()
        while not self._quit.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if not ready:
                continue
            key = sys.stdin.read(1)
            if not key:
                return
            handle_key(self.playback, key)

    def close(self) -> None:
        self._quit.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._saved)
            self._saved = None
        self.active = False

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


#: Key names (matplotlib's and a terminal's) and what they do.
STEP_KEYS = frozenset({"n", "right"})
TOGGLE_KEYS = frozenset({" ", "space"})
QUIT_KEYS = frozenset({"q", "escape"})


def handle_key(playback: Playback, key: str | None) -> bool:
    """Apply one key press to ``playback``; True if the key meant something."""
    if key in STEP_KEYS:
        playback.step()
    elif key in TOGGLE_KEYS:
        playback.toggle()
    elif key in QUIT_KEYS:
        playback.stop()
    else:
        return False
    return True
