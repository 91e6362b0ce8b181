"""Playback: in pause mode each key advances exactly one filter step; rate; stop."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from matplotlib.backend_bases import KeyEvent

from lineslam.config import Config
from lineslam.jobs.runner import run
from lineslam.sim.source import SimulatedSource
from lineslam.slam.telemetry import Result, StepOutput
from lineslam.viz.observers import Observers, StepObserver
from lineslam.viz.playback import Playback, TerminalKeys, handle_key

MAX_STEPS = 12  # → 13 filter steps


class _Counter:
    """A minimal observer that remembers the steps it saw."""

    def __init__(self) -> None:
        self.indices: list[int] = []

    def on_step(self, step: StepOutput) -> None:
        self.indices.append(step.index)

    def close(self) -> Path | None:
        return None

    def abort(self) -> None:
        return None

    def describe(self) -> str:
        return f"{len(self.indices)} steps"


def _start(chain: Observers) -> tuple[threading.Thread, list[Result]]:
    base = Config()
    cfg = base.model_copy(
        update={"sim": base.sim.model_copy(update={"max_steps": MAX_STEPS, "scans": True})}
    )
    source = SimulatedSource(cfg.sim)
    out: list[Result] = []
    thread = threading.Thread(target=lambda: out.append(run(source, cfg, on_step=chain)))
    thread.start()
    return thread, out


def test_each_step_key_advances_exactly_one_step() -> None:
    playback = Playback(paused=True)
    counter = _Counter()
    observers: list[tuple[str, StepObserver]] = [("count", counter)]
    thread, out = _start(Observers(observers, playback))
    try:
        assert playback.wait_for_block(1)
        assert counter.indices == [0]  # started paused: the first step is shown, then waits
        for k in range(1, 6):
            playback.step()
            assert playback.wait_for_block(k + 1)
            assert counter.indices == list(range(k + 1))
        playback.toggle()  # run to the end
        thread.join(timeout=30)
        assert not thread.is_alive()
        assert counter.indices == list(range(MAX_STEPS + 1))
        assert out[0].steps == MAX_STEPS + 1 and not out[0].interrupted
    finally:
        playback.stop()
        thread.join(timeout=30)


def test_window_keys_drive_the_playback_without_a_display() -> None:
    from lineslam.viz.view import LiveView

    playback = Playback(paused=True)
    view = LiveView(None, playback, window=False, size=(640, 360))
    canvas = view.frame.figure.canvas
    thread, out = _start(Observers([("view", view)], playback))

    def press(key: str) -> None:
        event = KeyEvent("key_press_event", canvas, key)
        canvas.callbacks.process("key_press_event", event)

    try:
        assert playback.wait_for_block(1)
        assert view.steps == 1
        press("n")
        assert playback.wait_for_block(2)
        assert view.steps == 2
        press("right")
        assert playback.wait_for_block(3)
        assert view.steps == 3
        press("x")  # not a key of ours: nothing moves
        time.sleep(0.2)
        assert view.steps == 3 and playback.blocked
        press("q")  # stop: the run ends as after Ctrl-C, with the steps done so far
        thread.join(timeout=30)
        assert not thread.is_alive()
        assert out[0].interrupted and out[0].steps == 3
        assert view.drawn == 3  # paused: every step shown is drawn
    finally:
        playback.stop()
        thread.join(timeout=30)


def test_space_toggles_run_and_pause() -> None:
    playback = Playback(paused=False)
    assert handle_key(playback, " ") and playback.paused
    assert handle_key(playback, "space") and not playback.paused
    assert not handle_key(playback, "z")


def test_rate_makes_data_time_run_at_r_times_real_time() -> None:
    playback = Playback(rate=4.0)
    stamps = [100.0 + 0.1 * k for k in range(11)]  # 1 s of data
    start = time.monotonic()
    for stamp in stamps:
        playback.before(stamp)
        playback.after(stamp)
    elapsed = time.monotonic() - start
    assert 0.24 <= elapsed < 2.0  # 1 s of data at 4× ≈ 0.25 s


def test_single_steps_are_not_rate_limited_and_rate_must_be_positive() -> None:
    playback = Playback(rate=0.01, paused=True)  # at this rate a step would take 10 s
    playback.step()
    start = time.monotonic()
    playback.before(0.0)
    playback.after(0.0)
    playback.step()
    playback.before(0.1)
    playback.after(0.1)
    assert time.monotonic() - start < 1.0
    with pytest.raises(ValueError):
        Playback(rate=0.0)


def test_terminal_keys_do_nothing_without_a_terminal() -> None:
    # pytest's stdin is not a terminal: no thread, the terminal mode is left alone.
    with TerminalKeys(Playback()) as keys:
        assert not keys.active
