<?xml version="1.0"?>
<package format="2">
  <name>lineslam_ros</name>
  <version>0.1.0</version>
  <description>
    ROS 1 shell of lineslam (feature-based EKF-SLAM with line maps for 2D wheeled robots):
    the lineslam node, the simulated world as a node, keyboard teleop, ekf_slam.launch and an
    rviz view. The nodes run the lineslam Python package; put this folder's parent on
    ROS_PACKAGE_PATH (see docs/ros.md). Nothing to build.
  </description>
  <maintainer email="maintainers@users.noreply.github.com">lineslam maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>rosbag</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rviz</exec_depend>
</package>
