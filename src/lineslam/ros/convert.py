"""Conversions between ROS 1 messages and lineslam's records and results.

Incoming: sensor_msgs/LaserScan → :class:`~lineslam.records.ScanRecord`, nav_msgs/Odometry →
:class:`~lineslam.records.OdometryRecord`. Outgoing: the filter's pose, path, map and the
map→odom transform as the standard message types rviz and other nodes understand.

Only planar quantities are used: a quaternion's yaw (roll and pitch of a wheeled robot's
odometry are zero), and in covariances the x, y and yaw rows (6×6 row-major indices 0, 1, 5).
The z, roll and pitch entries of published covariances are zero: they are fixed by the planar
model, not unknown.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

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

from lineslam.geometry import transform_points
from lineslam.records import FloatArray, OdometryRecord, ScanRecord
from lineslam.sources.rosbag import laser_scan_fields, scan_from_message

#: Indices of x, y and yaw in a ROS 6×6 covariance (x, y, z, roll, pitch, yaw), row-major.
PLANAR_INDICES = (0, 1, 5)


# ---------------------------------------------------------------------------------------------
# Angles and covariances
# ---------------------------------------------------------------------------------------------


def yaw_from_quaternion(q: Any) -> float:
    """The yaw (rotation about z) of a quaternion with fields x, y, z, w."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def quaternion_from_yaw(yaw: float) -> Quaternion:
    """The quaternion of a rotation by ``yaw`` about z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def covariance_6x6(planar: FloatArray) -> list[float]:
    """A 3×3 (x, y, θ) covariance as the row-major 36 floats of a ROS pose covariance."""
    full = np.zeros((6, 6))
    idx = np.array(PLANAR_INDICES)
    full[np.ix_(idx, idx)] = np.asarray(planar, dtype=float).reshape(3, 3)
    return [float(v) for v in full.reshape(-1)]


def planar_covariance(covariance: Sequence[float]) -> FloatArray:
    """The x, y, yaw block of a ROS 6×6 row-major covariance."""
    full = np.asarray(covariance, dtype=float).reshape(6, 6)
    idx = np.array(PLANAR_INDICES)
    return full[np.ix_(idx, idx)]


def stamp_seconds(header: Header) -> float:
    """A header's stamp as float seconds."""
    return float(header.stamp.secs) + 1e-9 * float(header.stamp.nsecs)


# ---------------------------------------------------------------------------------------------
# Incoming messages → records
# ---------------------------------------------------------------------------------------------


def odometry_record(msg: Odometry) -> OdometryRecord:
    """The planar odometry pose of a nav_msgs/Odometry message."""
    p = msg.pose.pose
    pose = np.array([p.position.x, p.position.y, yaw_from_quaternion(p.orientation)])
    return OdometryRecord(stamp=stamp_seconds(msg.header), pose=pose)


def scan_record(msg: LaserScan, laser_pose: FloatArray) -> ScanRecord:
    """A LaserScan as a ScanRecord, exactly as the bag reader converts it."""
    return scan_from_message(msg, stamp_seconds(msg.header), laser_pose)


def pose_from_transform(transform: Any) -> FloatArray:
    """The planar pose (x, y, yaw) of a geometry_msgs/Transform."""
    t = transform.translation
    return np.array([t.x, t.y, yaw_from_quaternion(transform.rotation)])


# ---------------------------------------------------------------------------------------------
# Results → outgoing messages
# ---------------------------------------------------------------------------------------------


def header(stamp: Any, frame: str) -> Header:
    """A std_msgs/Header with ``stamp`` (a rospy.Time) in ``frame``."""
    return Header(stamp=stamp, frame_id=frame)


def pose_msg(pose: FloatArray) -> Pose:
    """A planar pose as geometry_msgs/Pose."""
    return Pose(
        position=Point(x=float(pose[0]), y=float(pose[1]), z=0.0),
        orientation=quaternion_from_yaw(float(pose[2])),
    )


def pose_with_covariance(
    pose: FloatArray, covariance: FloatArray, hdr: Header
) -> PoseWithCovarianceStamped:
    """The robot's estimate as geometry_msgs/PoseWithCovarianceStamped."""
    msg = PoseWithCovarianceStamped(header=hdr)
    msg.pose.pose = pose_msg(pose)
    msg.pose.covariance = covariance_6x6(covariance)
    return msg


def pose_stamped(pose: FloatArray, hdr: Header) -> PoseStamped:
    return PoseStamped(header=hdr, pose=pose_msg(pose))


def path_msg(poses: Iterable[PoseStamped], hdr: Header) -> Path:
    return Path(header=hdr, poses=list(poses))


def transform_msg(pose: FloatArray, hdr: Header, child: str) -> TransformStamped:
    """The pose of frame ``child`` in frame ``hdr.frame_id`` as a TransformStamped."""
    msg = TransformStamped(header=hdr, child_frame_id=child)
    msg.transform.translation.x = float(pose[0])
    msg.transform.translation.y = float(pose[1])
    msg.transform.translation.z = 0.0
    msg.transform.rotation = quaternion_from_yaw(float(pose[2]))
    return msg


def odometry_msg(pose: FloatArray, hdr: Header, child: str, v: float, omega: float) -> Odometry:
    """A planar pose and body velocity as nav_msgs/Odometry."""
    msg = Odometry(header=hdr, child_frame_id=child)
    msg.pose.pose = pose_msg(pose)
    msg.twist.twist.linear.x = float(v)
    msg.twist.twist.angular.z = float(omega)
    return msg


def laser_scan_msg(record: ScanRecord, hdr: Header) -> LaserScan:
    """A ScanRecord as sensor_msgs/LaserScan (bearing i = angle_min + i · angle_increment)."""
    return LaserScan(
        header=hdr,
        **laser_scan_fields(record),
        ranges=[float(r) for r in record.ranges],
        intensities=[],
    )


def lateral_sigma(line: FloatArray, covariance: FloatArray, points: FloatArray) -> FloatArray:
    """σ of the line's position across itself at each point (n, 2), from its (ρ, φ) covariance.

    A point p lies on the line when p·n(φ) − ρ = 0; perturbing the line by (δρ, δφ) moves it
    across p by J·(δρ, δφ) with J = (−1, p·t), t = n'(φ) the line's direction. So the band is
    narrowest where the line is best known and widens away from it (an hourglass, not a strip).
    """
    phi = float(line[1])
    t = np.array([-math.sin(phi), math.cos(phi)])
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    jac = np.stack([-np.ones(pts.shape[0]), pts @ t], axis=1)
    var = np.einsum("ij,jk,ik->i", jac, np.asarray(covariance, dtype=float), jac)
    return np.sqrt(np.maximum(var, 0.0))


def _color(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _points(xy: Iterable[Sequence[float]]) -> list[Point]:
    return [Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in xy]


def map_markers(
    snapshot: Any,
    hdr: Header,
    *,
    sigmas: float = 2.0,
    observed_segments: FloatArray | None = None,
    show_ids: bool = True,
) -> MarkerArray:
    """The line map as a MarkerArray: segments, their ±``sigmas``σ bands, ids, observations.

    ``snapshot`` is a MapSnapshot (ids, lines, covariances, extents in the world frame).
    The array starts with a DELETEALL so features the filter removed disappear from rviz.
    ``observed_segments`` (k, 2, 2), in the world frame, are this step's observed segments.
    """
    markers: list[Marker] = [Marker(header=hdr, action=Marker.DELETEALL)]

    segments = Marker(header=hdr, ns="segments", id=0, type=Marker.LINE_LIST)
    segments.action = Marker.ADD
    segments.pose.orientation.w = 1.0
    segments.scale.x = 0.05
    segments.color = _color(0.1, 0.8, 0.2)

    band = Marker(header=hdr, ns="uncertainty", id=0, type=Marker.LINE_LIST)
    band.action = Marker.ADD
    band.pose.orientation.w = 1.0
    band.scale.x = 0.015
    band.color = _color(1.0, 0.6, 0.0, 0.8)

    ids = np.asarray(snapshot.ids).reshape(-1)
    lines = np.asarray(snapshot.lines, dtype=float).reshape(-1, 2)
    covs = np.asarray(snapshot.covariances, dtype=float).reshape(-1, 2, 2)
    extents = np.asarray(snapshot.extents, dtype=float).reshape(-1, 2, 2)
    labels: list[Marker] = []
    for k in range(ids.shape[0]):
        ends = extents[k]
        if not np.all(np.isfinite(ends)):
            continue
        segments.points.extend(_points(ends))
        phi = float(lines[k, 1])
        normal = np.array([math.cos(phi), math.sin(phi)])
        sig = sigmas * lateral_sigma(lines[k], covs[k], ends)
        if np.all(np.isfinite(sig)):
            for side in (1.0, -1.0):
                band.points.extend(_points(ends + side * sig[:, None] * normal))
        if show_ids:
            label = Marker(header=hdr, ns="ids", id=int(ids[k]), type=Marker.TEXT_VIEW_FACING)
            label.action = Marker.ADD
            middle = ends.mean(axis=0)
            label.pose.position = Point(x=float(middle[0]), y=float(middle[1]), z=0.2)
            label.pose.orientation.w = 1.0
            label.scale.z = 0.25
            label.color = _color(1.0, 1.0, 1.0)
            label.text = str(int(ids[k]))
            labels.append(label)
    markers.extend([segments, band, *labels])

    if observed_segments is not None:
        seen = Marker(header=hdr, ns="observations", id=0, type=Marker.LINE_LIST)
        seen.action = Marker.ADD
        seen.pose.orientation.w = 1.0
        seen.scale.x = 0.03
        seen.color = _color(0.9, 0.1, 0.1, 0.9)
        for seg in np.asarray(observed_segments, dtype=float).reshape(-1, 2, 2):
            if np.all(np.isfinite(seg)):
                seen.points.extend(_points(seg))
        markers.append(seen)
    return MarkerArray(markers=markers)


def world_segments(pose: FloatArray, endpoints: FloatArray) -> FloatArray:
    """Base-frame segment endpoints (k, 2, 2) placed in the world at ``pose``."""
    ends = np.asarray(endpoints, dtype=float).reshape(-1, 2)
    return transform_points(pose, ends).reshape(-1, 2, 2)


def walls_marker(segments: FloatArray, hdr: Header) -> MarkerArray:
    """The simulated world's true walls (n, 2, 2) as a grey LINE_LIST."""
    walls = Marker(header=hdr, ns="walls", id=0, type=Marker.LINE_LIST)
    walls.action = Marker.ADD
    walls.pose.orientation.w = 1.0
    walls.scale.x = 0.03
    walls.color = _color(0.6, 0.6, 0.6, 0.8)
    for seg in np.asarray(segments, dtype=float).reshape(-1, 2, 2):
        walls.points.extend(_points(seg))
    return MarkerArray(markers=[walls])
