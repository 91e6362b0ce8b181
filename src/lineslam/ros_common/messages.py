"""Conversions between ROS messages and lineslam's records and results, for ROS 1 and ROS 2.

Incoming: sensor_msgs/LaserScan → :class:`~lineslam.records.ScanRecord`, nav_msgs/Odometry →
:class:`~lineslam.records.OdometryRecord`. Outgoing: the filter's pose, path, map and the
map→odom transform as the standard message types rviz and other nodes understand.

No ROS import here. Incoming messages are read by their fields, which ROS 1 and ROS 2 name
alike; the caller converts the header stamp to float seconds (the one field that differs).
Outgoing messages are built from the classes the caller passes in a :class:`MessageTypes`
(rospy's or rclpy's generated classes), by :class:`MessageBuilder`.

Only planar quantities are used: a quaternion's yaw (roll and pitch of a wheeled robot's
odometry are zero), and in covariances the x, y and yaw rows (6×6 row-major indices 0, 1, 5).
The z, roll and pitch entries of published covariances are zero: they are fixed by the planar
model, not unknown.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lineslam.errors import LineslamError
from lineslam.geometry import transform_points
from lineslam.records import FloatArray, OdometryRecord, ScanRecord
from lineslam.sources.rosbag import laser_scan_fields, scan_from_message


class InvalidMessage(LineslamError):
    """A message whose fields cannot be a record (non-finite geometry, impossible limits)."""


#: Indices of x, y and yaw in a ROS 6×6 covariance (x, y, z, roll, pitch, yaw), row-major.
PLANAR_INDICES = (0, 1, 5)


# ---------------------------------------------------------------------------------------------
# Angles and covariances
# ---------------------------------------------------------------------------------------------


def yaw_from_quaternion(q: Any) -> float:
    """The yaw (rotation about z) of a quaternion with fields x, y, z, w."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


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


def split_stamp(stamp: float) -> tuple[int, int]:
    """Float seconds as (seconds, nanoseconds) with 0 ≤ nanoseconds < 10⁹."""
    secs = math.floor(stamp)
    nsecs = round((stamp - secs) * 1e9)
    if nsecs >= 1_000_000_000:
        secs, nsecs = secs + 1, nsecs - 1_000_000_000
    return int(secs), int(nsecs)


# ---------------------------------------------------------------------------------------------
# Incoming messages → records
# ---------------------------------------------------------------------------------------------


def odometry_record(msg: Any, stamp: float) -> OdometryRecord:
    """The planar odometry pose of a nav_msgs/Odometry message stamped ``stamp``."""
    p = msg.pose.pose
    pose = np.array([p.position.x, p.position.y, yaw_from_quaternion(p.orientation)])
    if not np.all(np.isfinite(pose)):
        raise InvalidMessage(f"odometry stamped {stamp:.6f}: non-finite pose {pose.tolist()}")
    return OdometryRecord(stamp=stamp, pose=pose)


def scan_record(
    msg: Any, stamp: float, laser_pose: FloatArray, max_valid_range: float | None = None
) -> ScanRecord:
    """A LaserScan as a ScanRecord; invalid readings (NaN, inf, out of range) are kept as is.

    The conversion is the bag reader's own (:func:`lineslam.sources.rosbag.scan_from_message`:
    float32 fields widened without rounding, ``range_max`` capped by ``max_valid_range``), so
    the node and ``lineslam run`` see the same numbers; a scan whose geometry is not a scan is
    refused here (InvalidMessage) before it can reach the filter.
    """
    _check_scan(
        stamp,
        float(np.float32(msg.angle_min)),
        float(np.float32(msg.angle_increment)),
        float(np.float32(msg.range_min)),
        float(np.float32(msg.range_max)),
        laser_pose,
    )
    return scan_from_message(msg, stamp, laser_pose, max_valid_range)


def _check_scan(
    stamp: float,
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    laser_pose: FloatArray,
) -> None:
    """Refuse a scan whose geometry is not a scan (a NaN there would reach the filter).

    Readings themselves may be NaN or inf (no return): the extractor drops them.
    """
    fields = {
        "angle_min": angle_min,
        "angle_increment": angle_increment,
        "range_min": range_min,
        "range_max": range_max,
    }
    bad = [name for name, value in fields.items() if not math.isfinite(value)]
    if bad:
        raise InvalidMessage(f"scan stamped {stamp:.6f}: non-finite {', '.join(bad)}")
    if angle_increment == 0.0:
        raise InvalidMessage(f"scan stamped {stamp:.6f}: angle_increment is 0")
    if not 0.0 <= range_min < range_max:
        raise InvalidMessage(
            f"scan stamped {stamp:.6f}: range limits [{range_min:g}, {range_max:g}] are empty"
        )
    if not np.all(np.isfinite(np.asarray(laser_pose, dtype=float))):
        raise InvalidMessage(f"scan stamped {stamp:.6f}: non-finite laser pose")


def pose_from_transform(transform: Any) -> FloatArray:
    """The planar pose (x, y, yaw) of a geometry_msgs/Transform."""
    t = transform.translation
    return np.array([t.x, t.y, yaw_from_quaternion(transform.rotation)])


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


def _lateral_sigmas(phi: FloatArray, covariances: FloatArray, ends: FloatArray) -> FloatArray:
    """:func:`lateral_sigma` of m lines at their two endpoints at once: (m, 2)."""
    t = np.stack([-np.sin(phi), np.cos(phi)], axis=1)  # (m, 2)
    s = np.einsum("mkj,mj->mk", ends, t)  # p·t at each end, (m, 2)
    c = covariances
    var = c[:, None, 0, 0] - 2.0 * s * c[:, None, 0, 1] + s * s * c[:, None, 1, 1]
    return np.sqrt(np.maximum(var, 0.0))


def world_segments(pose: FloatArray, endpoints: FloatArray) -> FloatArray:
    """Base-frame segment endpoints (k, 2, 2) placed in the world at ``pose``."""
    ends = np.asarray(endpoints, dtype=float).reshape(-1, 2)
    return transform_points(pose, ends).reshape(-1, 2, 2)


# ---------------------------------------------------------------------------------------------
# Results → outgoing messages
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MessageTypes:
    """The message classes of one ROS version (rospy's or rclpy's generated ones)."""

    Point: Any
    Pose: Any
    PoseStamped: Any
    PoseWithCovarianceStamped: Any
    Quaternion: Any
    TransformStamped: Any
    Odometry: Any
    Path: Any
    LaserScan: Any
    ColorRGBA: Any
    Header: Any
    Marker: Any
    MarkerArray: Any


class MessageBuilder:
    """Builds lineslam's outgoing messages with one ROS version's classes.

    Headers are made by the caller (their stamp type is the version's own); everything else
    is the same for ROS 1 and ROS 2.
    """

    def __init__(self, types: MessageTypes) -> None:
        self.types = types

    def header(self, stamp: Any, frame: str) -> Any:
        """A std_msgs/Header with ``stamp`` (the version's own time type) in ``frame``."""
        return self.types.Header(stamp=stamp, frame_id=frame)

    def quaternion_from_yaw(self, yaw: float) -> Any:
        """The quaternion of a rotation by ``yaw`` about z."""
        return self.types.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))

    def pose_msg(self, pose: FloatArray) -> Any:
        """A planar pose as geometry_msgs/Pose."""
        return self.types.Pose(
            position=self.types.Point(x=float(pose[0]), y=float(pose[1]), z=0.0),
            orientation=self.quaternion_from_yaw(float(pose[2])),
        )

    def pose_with_covariance(self, pose: FloatArray, covariance: FloatArray, hdr: Any) -> Any:
        """The robot's estimate as geometry_msgs/PoseWithCovarianceStamped."""
        msg = self.types.PoseWithCovarianceStamped(header=hdr)
        msg.pose.pose = self.pose_msg(pose)
        msg.pose.covariance = covariance_6x6(covariance)
        return msg

    def pose_stamped(self, pose: FloatArray, hdr: Any) -> Any:
        return self.types.PoseStamped(header=hdr, pose=self.pose_msg(pose))

    def path_msg(self, poses: Iterable[Any], hdr: Any) -> Any:
        return self.types.Path(header=hdr, poses=list(poses))

    def transform_msg(self, pose: FloatArray, hdr: Any, child: str) -> Any:
        """The pose of frame ``child`` in frame ``hdr.frame_id`` as a TransformStamped."""
        msg = self.types.TransformStamped(header=hdr, child_frame_id=child)
        msg.transform.translation.x = float(pose[0])
        msg.transform.translation.y = float(pose[1])
        msg.transform.translation.z = 0.0
        msg.transform.rotation = self.quaternion_from_yaw(float(pose[2]))
        return msg

    def odometry_msg(self, pose: FloatArray, hdr: Any, child: str, v: float, omega: float) -> Any:
        """A planar pose and body velocity as nav_msgs/Odometry."""
        msg = self.types.Odometry(header=hdr, child_frame_id=child)
        msg.pose.pose = self.pose_msg(pose)
        msg.twist.twist.linear.x = float(v)
        msg.twist.twist.angular.z = float(omega)
        return msg

    def laser_scan_msg(self, record: ScanRecord, hdr: Any) -> Any:
        """A ScanRecord as sensor_msgs/LaserScan (bearing i = angle_min + i · angle_increment)."""
        return self.types.LaserScan(
            header=hdr,
            **laser_scan_fields(record),
            ranges=[float(r) for r in record.ranges],
            intensities=[],
        )

    def _color(self, r: float, g: float, b: float, a: float = 1.0) -> Any:
        return self.types.ColorRGBA(r=r, g=g, b=b, a=a)

    def _points(self, xy: Any) -> list[Any]:
        point = self.types.Point
        return [
            point(x=x, y=y, z=0.0) for x, y in np.asarray(xy, dtype=float).reshape(-1, 2).tolist()
        ]

    def _line_list(self, hdr: Any, ns: str, width: float, color: Any) -> Any:
        marker = self.types.Marker(header=hdr, ns=ns, id=0, type=self.types.Marker.LINE_LIST)
        marker.action = self.types.Marker.ADD
        marker.pose.orientation.w = 1.0
        marker.scale.x = width
        marker.color = color
        return marker

    def _label(self, hdr: Any, ident: int, middle: FloatArray) -> Any:
        marker_type = self.types.Marker
        label = marker_type(header=hdr, ns="ids", id=ident, type=marker_type.TEXT_VIEW_FACING)
        label.action = marker_type.ADD
        label.pose.position = self.types.Point(x=float(middle[0]), y=float(middle[1]), z=0.2)
        label.pose.orientation.w = 1.0
        label.scale.z = 0.25
        label.color = self._color(1.0, 1.0, 1.0)
        label.text = str(ident)
        return label

    def map_markers(
        self,
        snapshot: Any,
        hdr: Any,
        *,
        sigmas: float = 2.0,
        observed_segments: FloatArray | None = None,
        show_ids: bool = True,
    ) -> Any:
        """The line map as a MarkerArray: segments, their ±``sigmas``σ bands, ids, observations.

        ``snapshot`` is a MapSnapshot (ids, lines, covariances, extents in the world frame).
        The array starts with a DELETEALL so features the filter removed disappear from rviz.
        ``observed_segments`` (k, 2, 2), in the world frame, are this step's observed segments.
        """
        markers: list[Any] = [self.types.Marker(header=hdr, action=self.types.Marker.DELETEALL)]
        segments = self._line_list(hdr, "segments", 0.05, self._color(0.1, 0.8, 0.2))
        band = self._line_list(hdr, "uncertainty", 0.015, self._color(1.0, 0.6, 0.0, 0.8))

        ids = np.asarray(snapshot.ids).reshape(-1)
        lines = np.asarray(snapshot.lines, dtype=float).reshape(-1, 2)
        covs = np.asarray(snapshot.covariances, dtype=float).reshape(-1, 2, 2)
        extents = np.asarray(snapshot.extents, dtype=float).reshape(-1, 2, 2)
        # Vectorized over features: message construction, not numpy, should be the cost.
        shown = np.all(np.isfinite(extents.reshape(-1, 4)), axis=1)
        ends = extents[shown]
        segments.points.extend(self._points(ends.reshape(-1, 2)))
        phi = lines[shown, 1]
        normal = np.stack([np.cos(phi), np.sin(phi)], axis=1)
        sig = sigmas * _lateral_sigmas(phi, covs[shown], ends)  # (m, 2): at both ends
        good = np.all(np.isfinite(sig), axis=1)
        offset = sig[:, :, None] * normal[:, None, :]  # (m, 2 ends, 2 xy)
        bands = np.stack([ends + offset, ends - offset], axis=1)[good]  # (m, ±, end, xy)
        band.points.extend(self._points(bands.reshape(-1, 2)))
        labels: list[Any] = []
        if show_ids:
            middles = ends.mean(axis=1)
            labels = [
                self._label(hdr, int(ident), middle)
                for ident, middle in zip(ids[shown], middles, strict=True)
            ]
        markers.extend([segments, band, *labels])

        if observed_segments is not None:
            seen = self._line_list(hdr, "observations", 0.03, self._color(0.9, 0.1, 0.1, 0.9))
            for seg in np.asarray(observed_segments, dtype=float).reshape(-1, 2, 2):
                if np.all(np.isfinite(seg)):
                    seen.points.extend(self._points(seg))
            markers.append(seen)
        return self.types.MarkerArray(markers=markers)

    def walls_marker(self, segments: FloatArray, hdr: Any) -> Any:
        """The simulated world's true walls (n, 2, 2) as a grey LINE_LIST."""
        walls = self._line_list(hdr, "walls", 0.03, self._color(0.6, 0.6, 0.6, 0.8))
        for seg in np.asarray(segments, dtype=float).reshape(-1, 2, 2):
            walls.points.extend(self._points(seg))
        return self.types.MarkerArray(markers=[walls])
