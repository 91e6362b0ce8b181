"""ROS 2 bindings of :mod:`lineslam.ros_common.messages`: rclpy's message classes and stamps.

The conversions are written once for ROS 1 and ROS 2 (:mod:`lineslam.ros_common.messages`);
this module binds them to the ROS 2 message classes and ``builtin_interfaces/Time`` stamps
(``sec``/``nanosec``), and adds what only the ROS 2 side needs: copying messages read from a
bag by rosbags into rclpy messages for the player.
"""

from __future__ import annotations

import array
from typing import Any

import numpy as np

from lineslam.errors import DependencyError
from lineslam.ros2 import ROS2_HINT

try:
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import (
        Point,
        Pose,
        PoseStamped,
        PoseWithCovarianceStamped,
        Quaternion,
        TransformStamped,
    )
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import ColorRGBA, Header
    from visualization_msgs.msg import Marker, MarkerArray
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS2_HINT}") from err

from lineslam.ros_common import messages
from lineslam.ros_common.core import Stamps

TYPES = messages.MessageTypes(
    Point=Point,
    Pose=Pose,
    PoseStamped=PoseStamped,
    PoseWithCovarianceStamped=PoseWithCovarianceStamped,
    Quaternion=Quaternion,
    TransformStamped=TransformStamped,
    Odometry=Odometry,
    Path=Path,
    LaserScan=LaserScan,
    ColorRGBA=ColorRGBA,
    Header=Header,
    Marker=Marker,
    MarkerArray=MarkerArray,
)
BUILD = messages.MessageBuilder(TYPES)


def stamp_seconds(stamp: Any) -> float:
    """A builtin_interfaces/Time (or rosbags' equivalent) as float seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def time_msg(stamp: float) -> Time:
    """Float seconds as builtin_interfaces/Time."""
    sec, nanosec = messages.split_stamp(stamp)
    return Time(sec=sec, nanosec=nanosec)


STAMPS = Stamps(to_seconds=stamp_seconds, from_seconds=time_msg)


def _float32s(values: Any) -> array.array[float]:
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out


def _header(raw: Any) -> Header:
    return Header(
        stamp=Time(sec=int(raw.stamp.sec), nanosec=int(raw.stamp.nanosec)),
        frame_id=str(raw.frame_id),
    )


def laser_scan_from_bag(raw: Any) -> LaserScan:
    """A LaserScan read by rosbags (ROS 1 or ROS 2) as an rclpy message, every field as is."""
    return LaserScan(
        header=_header(raw.header),
        angle_min=float(raw.angle_min),
        angle_max=float(raw.angle_max),
        angle_increment=float(raw.angle_increment),
        time_increment=float(raw.time_increment),
        scan_time=float(raw.scan_time),
        range_min=float(raw.range_min),
        range_max=float(raw.range_max),
        ranges=_float32s(raw.ranges),
        intensities=_float32s(raw.intensities),
    )


def _copy_xyz(dst: Any, src: Any) -> None:
    dst.x, dst.y, dst.z = float(src.x), float(src.y), float(src.z)


def _copy_quaternion(dst: Any, src: Any) -> None:
    dst.x, dst.y, dst.z, dst.w = float(src.x), float(src.y), float(src.z), float(src.w)


def odometry_from_bag(raw: Any) -> Odometry:
    """A nav_msgs/Odometry read by rosbags as an rclpy message."""
    msg = Odometry(header=_header(raw.header), child_frame_id=str(raw.child_frame_id))
    _copy_xyz(msg.pose.pose.position, raw.pose.pose.position)
    _copy_quaternion(msg.pose.pose.orientation, raw.pose.pose.orientation)
    msg.pose.covariance = np.asarray(raw.pose.covariance, dtype=np.float64)
    _copy_xyz(msg.twist.twist.linear, raw.twist.twist.linear)
    _copy_xyz(msg.twist.twist.angular, raw.twist.twist.angular)
    msg.twist.covariance = np.asarray(raw.twist.covariance, dtype=np.float64)
    return msg


def transform_from_bag(raw: Any) -> TransformStamped:
    """A geometry_msgs/TransformStamped read by rosbags as an rclpy message."""
    msg = TransformStamped(header=_header(raw.header), child_frame_id=str(raw.child_frame_id))
    _copy_xyz(msg.transform.translation, raw.transform.translation)
    _copy_quaternion(msg.transform.rotation, raw.transform.rotation)
    return msg


def tf_message_type() -> Any | None:
    """tf2_msgs/TFMessage when installed (a ROS 2 distribution has it; the wheels do not)."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage
