"""What the ROS 1 and ROS 2 keyboard teleops share: the keys and the terminal (no ROS).

w / x   faster / slower forward (negative: backward)      s or space   stop
a / d   turn more left / more right                       q / z        scale both up / down
Ctrl-C  quit
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass

HELP = __doc__.split("\n\n")[1] if __doc__ else ""


@dataclass
class TeleopState:
    """The command being sent, and how keys change it (pure; unit-testable without a keyboard)."""

    v: float = 0.0
    omega: float = 0.0
    v_step: float = 0.1
    omega_step: float = 0.2
    v_max: float = 1.0
    omega_max: float = 2.0

    def key(self, char: str) -> bool:
        """Apply one key; False when the key means nothing."""
        if char == "w":
            self.v = min(self.v + self.v_step, self.v_max)
        elif char == "x":
            self.v = max(self.v - self.v_step, -self.v_max)
        elif char == "a":
            self.omega = min(self.omega + self.omega_step, self.omega_max)
        elif char == "d":
            self.omega = max(self.omega - self.omega_step, -self.omega_max)
        elif char in ("s", " "):
            self.v = self.omega = 0.0
        elif char in ("q", "z"):
            factor = 1.1 if char == "q" else 0.9
            self.v_step *= factor
            self.omega_step *= factor
            self.v = max(-self.v_max, min(self.v_max, self.v * factor))
            self.omega = max(-self.omega_max, min(self.omega_max, self.omega * factor))
        else:
            return False
        self.v = round(self.v, 6)
        self.omega = round(self.omega, 6)
        return True


def has_terminal() -> bool:
    """Whether stdin is a terminal we can read single keys from."""
    try:
        return os.isatty(sys.stdin.fileno())
    except (AttributeError, ValueError, OSError):
        return False


@contextlib.contextmanager
def raw_terminal() -> Iterator[None]:
    """Put stdin in cbreak mode (keys without Enter) and always restore it."""
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def read_key(timeout: float) -> str | None:
    """One key from stdin, or None after ``timeout`` seconds."""
    ready, _, _ = select.select([sys.stdin], [], [], timeout)
    if not ready:
        return None
    return sys.stdin.read(1)


def drive_from_keyboard(
    topic: str,
    rate: float,
    publish: Callable[[TeleopState], None],
    running: Callable[[], bool],
    interrupts: tuple[type[BaseException], ...] = (KeyboardInterrupt,),
) -> None:
    """Read keys until Ctrl-C (or ``running()`` turns false), publishing the command at ``rate`` Hz.

    The command is republished even without a key, since the simulator, like a real base, stops
    when commands stop coming. On the way out a stop is published, so the robot is left still.
    """
    state = TeleopState()
    print(f"lineslam teleop on {topic}\n{HELP}")
    period = 1.0 / rate if rate > 0 else 0.1
    try:
        with raw_terminal():
            while running():
                char = read_key(period)
                if char == "\x03":  # Ctrl-C in cbreak mode
                    break
                if char is not None and state.key(char.lower()):
                    print(f"\rv = {state.v:+.2f} m/s   ω = {state.omega:+.2f} rad/s   ", end="")
                    sys.stdout.flush()
                publish(state)
    except interrupts:
        pass
    finally:
        with contextlib.suppress(Exception):
            publish(TeleopState())  # leave the robot stopped
        print()
