"""Keyboard teleop for lineslam's ROS 2 simulator (or any robot): publishes geometry_msgs/Twist.

The keys are the ROS 1 teleop's (:mod:`lineslam.ros_common.teleop`). The command is
republished at ``rate`` Hz, since the simulator, like a real base, stops when commands stop.
Without a terminal there is no keyboard: the node says so and stays up without publishing,
so the simulator's autodrive (or another teleop) stays in charge.

This module is a user interface, so it prints to the terminal.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Sequence

from lineslam.errors import DependencyError
from lineslam.ros2 import ROS2_HINT

try:
    import rclpy
    from geometry_msgs.msg import Twist
    from rclpy.node import Node
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS2_HINT}") from err

from lineslam.ros_common.teleop import TeleopState, drive_from_keyboard, has_terminal


def twist(state: TeleopState) -> Twist:
    msg = Twist()
    msg.linear.x = float(state.v)
    msg.angular.z = float(state.omega)
    return msg


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros2.teleop [--ros-args -p rate:=10.0]``."""
    rclpy.init(args=list(sys.argv if argv is None else argv))
    node = Node("teleop")
    topic = str(node.declare_parameter("topic", "/cmd_vel").value)
    rate = float(node.declare_parameter("rate", 10.0).value)
    if not has_terminal():
        node.get_logger().warning(
            "teleop: no terminal on stdin, so no keyboard to read; publishing nothing. "
            "Run `python -m lineslam.ros2.teleop` in a terminal."
        )
        with contextlib.suppress(KeyboardInterrupt):
            while rclpy.ok():
                time.sleep(0.2)
        rclpy.try_shutdown()
        return 0
    pub = node.create_publisher(Twist, topic, 1)
    try:
        drive_from_keyboard(
            topic, rate, publish=lambda state: pub.publish(twist(state)), running=rclpy.ok
        )
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
