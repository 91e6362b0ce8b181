"""lineslam on ROS 1: the SLAM node, the simulated world as a node, and a keyboard teleop.

The only part of lineslam that imports rospy. It uses Debian's ROS 1 packages (``python3-rospy``
and friends, see docs/ros.md) from a venv created with ``--system-site-packages``; nothing is
imported here at package level, so ``import lineslam.ros`` works without ROS and the modules
that need it fail with an install hint when they are run.

- :mod:`lineslam.ros.node` — odometry + scans in; map, pose, path and map→odom out.
- :mod:`lineslam.ros.sim_node` — :class:`lineslam.sim.robot.SimulatedRobot` driven by /cmd_vel.
- :mod:`lineslam.ros.teleop` — keyboard teleop publishing /cmd_vel.
- :mod:`lineslam.ros_common` — what the ROS 1 and ROS 2 nodes share (no ROS import).
- ``package/lineslam_ros`` — the ROS package: package.xml, launch/ekf_slam.launch, rviz config.
"""

from __future__ import annotations

from pathlib import Path

#: What to do when rospy or the message packages are missing.
ROS_HINT = (
    "ROS 1 is not installed or not visible from this Python. On Debian: "
    "sudo bash .ci/install-ros.sh (or apt-get install ros-core python3-rospy python3-tf2-ros "
    "python3-sensor-msgs python3-nav-msgs python3-visualization-msgs), and use a venv made with "
    "/usr/bin/python3 -m venv --system-site-packages (see docs/ros.md)"
)

#: The folder to put on ROS_PACKAGE_PATH so that roslaunch finds the ``lineslam_ros`` package.
PACKAGE_PATH = Path(__file__).resolve().parent / "package"
