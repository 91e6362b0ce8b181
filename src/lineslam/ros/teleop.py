"""Keyboard teleop for lineslam's simulator (or any robot): publishes geometry_msgs/Twist.

    w / x   faster / slower forward (negative: backward)      s or space   stop
    a / d   turn more left / more right                       q / z        scale both up / down
    Ctrl-C  quit

The current command is republished at ``~rate`` Hz (default 10), because the simulator, like a
real base, stops when commands stop coming (its ``~cmd_timeout``). Without a terminal (roslaunch
in the background, CI) there is no keyboard to read: the node says so once and stays up without
publishing anything, so the simulator's autodrive (or another teleop) stays in charge and the
launch does not fail. Run it in a terminal with ``rosrun lineslam_ros lineslam_teleop`` or
launch it with ``teleop_prefix:='xterm -e'``.

This module is a user interface, so it prints to the terminal.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import tty
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from lineslam.errors import DependencyError
from lineslam.ros import ROS_HINT

try:
    import rospy
    from geometry_msgs.msg import Twist
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS_HINT}") from err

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

    def twist(self) -> Twist:
        msg = Twist()
        msg.linear.x = self.v
        msg.angular.z = self.omega
        return msg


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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros.teleop`` (params: ~rate, ~topic)."""
    rospy.init_node("lineslam_teleop", argv=list(sys.argv if argv is None else argv))
    topic = str(rospy.get_param("~topic", "/cmd_vel"))
    rate = float(rospy.get_param("~rate", 10.0))
    if not has_terminal():
        rospy.logwarn(
            "teleop: no terminal on stdin, so no keyboard to read; publishing nothing. "
            "Run `rosrun lineslam_ros lineslam_teleop` in a terminal, or launch with "
            "teleop_prefix:='xterm -e'."
        )
        rospy.spin()
        return 0
    pub = rospy.Publisher(topic, Twist, queue_size=1)
    state = TeleopState()
    print(f"lineslam teleop on {topic}\n{HELP}")
    period = 1.0 / rate if rate > 0 else 0.1
    try:
        with raw_terminal():
            while not rospy.is_shutdown():
                char = read_key(period)
                if char == "\x03":  # Ctrl-C in cbreak mode
                    break
                if char is not None and state.key(char.lower()):
                    print(f"\rv = {state.v:+.2f} m/s   ω = {state.omega:+.2f} rad/s   ", end="")
                    sys.stdout.flush()
                pub.publish(state.twist())
    except (KeyboardInterrupt, rospy.ROSInterruptException):
        pass
    finally:
        with contextlib.suppress(Exception):
            pub.publish(Twist())  # leave the robot stopped
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
