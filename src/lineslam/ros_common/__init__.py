"""What lineslam's ROS 1 and ROS 2 nodes share, written once and free of any ROS import.

Both nodes are thin shells: each subscribes with its own client library (rospy in
:mod:`lineslam.ros`, rclpy in :mod:`lineslam.ros2`) and hands the messages to the code here,
which works on the messages' fields alone (the two ROS versions' message classes have the same
field names; only the header stamp differs, ``secs/nsecs`` vs ``sec/nanosec``, so each side
passes its own stamp reader and message classes in).

- :mod:`lineslam.ros_common.merge` — the time-ordering buffer for odometry and scans.
- :mod:`lineslam.ros_common.messages` — message fields ↔ lineslam records and results.
- :mod:`lineslam.ros_common.profiles` — the node's filter config (profile ← file ← overrides).
- :mod:`lineslam.ros_common.core` — the node's engine: merger, filter, drops, stamps, path.
"""
