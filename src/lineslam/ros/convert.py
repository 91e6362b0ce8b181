"""ROS 1 bindings of :mod:`lineslam.ros_common.messages`: rospy's message classes and stamps.

The conversions themselves (LaserScan/Odometry → records, pose/path/map/tf messages) are
written once, for ROS 1 and ROS 2, in :mod:`lineslam.ros_common.messages`; this module binds
them to Debian's ROS 1 message classes and to ROS 1's ``secs``/``nsecs`` header stamps.
"""

from __future__ import annotations

from typing import Any

from lineslam.errors import DependencyError
from lineslam.ros import ROS_HINT

try:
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
    raise DependencyError(f"{err.name or err}: {ROS_HINT}") from err

from lineslam.records import FloatArray, OdometryRecord, ScanRecord
from lineslam.ros_common import messages
from lineslam.ros_common.messages import (  # noqa: F401  (re-exported: the ROS 1 API)
    PLANAR_INDICES,
    covariance_6x6,
    lateral_sigma,
    planar_covariance,
    pose_from_transform,
    world_segments,
    yaw_from_quaternion,
)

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

header = BUILD.header
quaternion_from_yaw = BUILD.quaternion_from_yaw
pose_msg = BUILD.pose_msg
pose_with_covariance = BUILD.pose_with_covariance
pose_stamped = BUILD.pose_stamped
path_msg = BUILD.path_msg
transform_msg = BUILD.transform_msg
odometry_msg = BUILD.odometry_msg
laser_scan_msg = BUILD.laser_scan_msg
map_markers = BUILD.map_markers
walls_marker = BUILD.walls_marker


def stamp_seconds(hdr: Any) -> float:
    """A ROS 1 header's stamp as float seconds."""
    return float(hdr.stamp.secs) + 1e-9 * float(hdr.stamp.nsecs)


def odometry_record(msg: Odometry) -> OdometryRecord:
    """The planar odometry pose of a nav_msgs/Odometry message."""
    return messages.odometry_record(msg, stamp_seconds(msg.header))


def scan_record(msg: LaserScan, laser_pose: FloatArray) -> ScanRecord:
    """A LaserScan as a ScanRecord (see :func:`lineslam.ros_common.messages.scan_record`)."""
    return messages.scan_record(msg, stamp_seconds(msg.header), laser_pose)
