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

import sys
from collections.abc import Sequence

from lineslam.errors import DependencyError
from lineslam.ros import ROS_HINT

try:
    import rospy
    from geometry_msgs.msg import Twist
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS_HINT}") from err

from lineslam.ros_common.teleop import TeleopState, drive_from_keyboard, has_terminal


def twist(state: TeleopState) -> Twist:
    msg = Twist()
    msg.linear.x = state.v
    msg.angular.z = state.omega
    return msg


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
    drive_from_keyboard(
        topic,
        rate,
        publish=lambda state: pub.publish(twist(state)),
        running=lambda: not rospy.is_shutdown(),
        interrupts=(KeyboardInterrupt, rospy.ROSInterruptException),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
