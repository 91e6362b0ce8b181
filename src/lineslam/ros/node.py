"""lineslam's ROS 1 node: odometry and laser scans in, the line map, pose, path and tf out.

A thin shell around :class:`lineslam.slam.step.Slam`, the same filter ``lineslam run`` drives:

* subscribes to nav_msgs/Odometry (``~odom_topic``, default /odom) and sensor_msgs/LaserScan
  (``~scan_topic``, default /scan);
* puts the two streams back into one time order with a short buffer
  (:class:`~lineslam.ros.merge.TimeOrderedMerger`) and feeds them to the filter, dropping late,
  repeated and out-of-order messages with a rate-limited warning instead of stopping;
* publishes the map as visualization_msgs/MarkerArray on /lineslam/map (segments, their 2σ
  bands, ids and this step's observed segments), the pose as
  geometry_msgs/PoseWithCovarianceStamped on /lineslam/pose, the estimated path as
  nav_msgs/Path on /lineslam/path and the map→odom transform on /tf.

The laser's pose on the robot comes from tf (``~base_frame`` → the scan's frame), looked up
once per laser frame; if tf has no answer within ``~tf_timeout`` seconds the node warns and
uses ``~laser_pose`` (x, y, θ) or the identity. The filter's settings come from ``~config`` (a
lineslam YAML file) and ``~overrides`` (a dict merged on top), as for ``lineslam run --config``.

Why one worker thread: rospy runs each subscription's callback on its own thread; the callbacks
only queue messages, and the main thread alone touches the filter, so the filter needs no locks
and processes records in exactly the order the merger releases them.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lineslam.errors import DependencyError, LineslamError
from lineslam.ros import ROS_HINT

try:
    import rospy
    import tf2_ros
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import LaserScan
    from visualization_msgs.msg import MarkerArray
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS_HINT}") from err

from lineslam.config import Config
from lineslam.configure import layered_config
from lineslam.jobs.runner import slam_for
from lineslam.records import FloatArray, OdometryRecord, Record, ScanRecord
from lineslam.ros import convert
from lineslam.ros.merge import DropCounts, RateLimiter, Released, TimeOrderedMerger
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import StepOutput

ODOM = "odom"
SCAN = "scan"


@dataclass(frozen=True)
class NodeParams:
    """The node's ROS parameters (private, ``~name``), with the defaults they take when unset."""

    odom_topic: str = "/odom"
    scan_topic: str = "/scan"
    map_frame: str = "map"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    laser_frame: str = ""  # "": the frame_id of each scan
    laser_pose: tuple[float, float, float] | None = None  # fallback when tf has no answer
    tf_timeout: float = 2.0
    config: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    max_wait: float = 0.5
    idle_flush: float = 1.0  # s without messages: process scans still waiting for odometry
    publish_tf: bool = True
    transform_tolerance: float = 0.1  # s the map→odom transform is dated ahead (as amcl does)
    path_max: int = 0  # 0: keep the whole path
    queue_size: int = 10000

    @classmethod
    def from_ros(cls, config: Config | None = None) -> NodeParams:
        """Read ``~param`` values; topics and frames default to the config's source section."""
        source = (config or Config()).source
        laser_pose = rospy.get_param("~laser_pose", None)
        return cls(
            odom_topic=str(rospy.get_param("~odom_topic", source.odom_topic)),
            scan_topic=str(rospy.get_param("~scan_topic", source.scan_topic)),
            map_frame=str(rospy.get_param("~map_frame", cls.map_frame)),
            odom_frame=str(rospy.get_param("~odom_frame", cls.odom_frame)),
            base_frame=str(rospy.get_param("~base_frame", source.base_frame)),
            laser_frame=str(rospy.get_param("~laser_frame", source.laser_frame or "")),
            laser_pose=None if laser_pose in (None, "") else _pose3(laser_pose),
            tf_timeout=float(rospy.get_param("~tf_timeout", cls.tf_timeout)),
            config=str(rospy.get_param("~config", "")),
            overrides=dict(rospy.get_param("~overrides", {}) or {}),
            max_wait=float(rospy.get_param("~max_wait", cls.max_wait)),
            idle_flush=float(rospy.get_param("~idle_flush", cls.idle_flush)),
            publish_tf=bool(rospy.get_param("~publish_tf", cls.publish_tf)),
            transform_tolerance=float(
                rospy.get_param("~transform_tolerance", cls.transform_tolerance)
            ),
            path_max=int(rospy.get_param("~path_max", cls.path_max)),
            queue_size=int(rospy.get_param("~queue_size", cls.queue_size)),
        )


def _pose3(value: Any) -> tuple[float, float, float]:
    try:
        x, y, theta = (float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise LineslamError(f"~laser_pose must be [x, y, theta], got {value!r}") from err
    return (x, y, theta)


def node_config() -> Config:
    """The filter's config: the defaults of ``~profile`` ("rosbag": a real robot, as
    `lineslam run` uses for bags; "sim": lineslam's simulated world), then ``~config`` (YAML
    path, optional), then ``~overrides`` (dict)."""
    profile = str(rospy.get_param("~profile", "rosbag") or "rosbag")
    if profile not in ("rosbag", "sim"):
        raise LineslamError(f"~profile must be 'rosbag' or 'sim', got {profile!r}")
    path = str(rospy.get_param("~config", "") or "")
    overrides = rospy.get_param("~overrides", {}) or {}
    if not isinstance(overrides, dict):
        raise LineslamError(f"~overrides must be a dict of config sections, got {overrides!r}")
    # keep_source=False: the node reads ROS topics, not a file source.
    return layered_config(profile, Path(path) if path else None, dict(overrides), keep_source=False)


class LineslamNode:
    """Subscriptions, the merger, the filter and the publishers of one running node."""

    def __init__(self, params: NodeParams, config: Config, slam: Slam | None = None) -> None:
        self.params = params
        self.config = config
        # A node gets raw scans, so "auto" means lines extracted from scans, as for a bag.
        self.slam = slam if slam is not None else slam_for(config, "rosbag")
        self._max_valid_range = config.source.max_valid_range_m

        self._lock = threading.Condition()
        self._merger: TimeOrderedMerger[Any] = TimeOrderedMerger(
            streams=(ODOM, SCAN), max_wait=params.max_wait
        )
        self._drop_warning = RateLimiter(period=5.0)
        self._error_warning = RateLimiter(period=5.0)
        self._laser_poses: dict[str, FloatArray] = {}
        self._path: deque[PoseStamped] = deque(maxlen=params.path_max or None)
        # The header stamp of each scan by its float stamp: outputs carry the scan's exact ROS
        # time, since a float cannot hold a wall-clock stamp to the nanosecond and tf lookups
        # at a scan's time fail when the map→odom stamp is even 1 ns earlier.
        self._scan_stamps: dict[float, Any] = {}
        self._scan_stamp_order: deque[float] = deque()
        self.steps = 0
        self.errors = 0
        self._last_arrival = time.monotonic()
        self._flushed = True

        self._tf_buffer = tf2_ros.Buffer(cache_time=rospy.Duration(30.0))
        self._tf_listener = tf2_ros.TransformListener(self._tf_buffer)
        self._tf_broadcaster = tf2_ros.TransformBroadcaster()

        self.pose_pub = rospy.Publisher(
            "/lineslam/pose", PoseWithCovarianceStamped, queue_size=10, latch=True
        )
        self.path_pub = rospy.Publisher("/lineslam/path", PathMsg, queue_size=2, latch=True)
        self.map_pub = rospy.Publisher("/lineslam/map", MarkerArray, queue_size=2, latch=True)

        self._subscribers = [
            rospy.Subscriber(
                params.odom_topic, Odometry, self._on_odometry, queue_size=params.queue_size
            ),
            rospy.Subscriber(
                params.scan_topic, LaserScan, self._on_scan, queue_size=params.queue_size
            ),
        ]
        rospy.loginfo(
            "lineslam: odometry on %s, scans on %s, map in frame %s",
            params.odom_topic,
            params.scan_topic,
            params.map_frame,
        )

    @property
    def drops(self) -> DropCounts:
        """Messages dropped so far, by reason."""
        return self._merger.drops

    # -- callbacks (rospy threads): only queue ---------------------------------------------

    def _on_odometry(self, msg: Odometry) -> None:
        self._push(ODOM, msg)

    def _on_scan(self, msg: LaserScan) -> None:
        self._push(SCAN, msg)

    def _push(self, stream: str, msg: Any) -> None:
        stamp = convert.stamp_seconds(msg.header)
        with self._lock:
            reason = self._merger.push(stream, stamp, msg)
            self._last_arrival = time.monotonic()
            self._flushed = False
            self._lock.notify()
        if reason is not None and self._drop_warning.ready():
            drops = self._merger.drops
            rospy.logwarn(
                "lineslam: dropped a %s message stamped %.6f (%s; newest processed %.6f). "
                "Dropped so far: %d late, %d out of order, %d bad stamps",
                stream,
                stamp,
                reason.replace("_", " "),
                self._merger.released_until,
                drops.late,
                drops.out_of_order,
                drops.bad_stamp,
            )

    # -- the worker (main thread) -------------------------------------------------------------

    def spin(self) -> None:
        """Process released messages until ROS shuts down.

        When no message has arrived for ``~idle_flush`` seconds (a bag ended, a sensor
        stopped), the filter is flushed: a scan still waiting for the odometry after it is
        processed with the newest odometry, as ``lineslam run`` does at the end of a file.
        """
        while not rospy.is_shutdown():
            with self._lock:
                self._lock.wait(timeout=0.05)
                ready = self._merger.pop_ready()
                idle = (
                    not self._flushed
                    and self._merger.pending() == 0
                    and time.monotonic() - self._last_arrival > self.params.idle_flush
                )
                if idle:
                    self._flushed = True
            for released in ready:
                self.handle(released)
            if idle:
                self.flush()

    def flush(self) -> StepOutput | None:
        """Run the filter on observations still waiting for odometry, and publish."""
        try:
            output = self.slam.flush()
            if output is not None:
                self.publish(output)
                self.steps += 1
            return output
        except Exception:  # keep the node alive, as in handle()
            self.errors += 1
            rospy.logerr("lineslam: flushing the filter failed:\n%s", traceback.format_exc())
            return None

    def handle(self, released: Released[Any]) -> StepOutput | None:
        """Convert one released message, feed it to the filter and publish what came out.

        Any error while converting or filtering one message is logged (rate-limited, with the
        traceback) and the message skipped: one bad message must not stop a robot's mapping.
        """
        try:
            record = self._record(released)
            output = self.slam.process(record)
            if output is not None:
                self.publish(output)
                self.steps += 1
            return output
        except Exception:  # keep the node alive; the message is skipped and reported
            self.errors += 1
            if self._error_warning.ready():
                rospy.logerr(
                    "lineslam: skipped a %s message stamped %.6f (%d errors so far):\n%s",
                    released.stream,
                    released.stamp,
                    self.errors,
                    traceback.format_exc(),
                )
            return None

    def _record(self, released: Released[Any]) -> Record:
        if released.stream == ODOM:
            record: OdometryRecord | ScanRecord = convert.odometry_record(released.item)
            return record
        msg: LaserScan = released.item
        frame = self.params.laser_frame or msg.header.frame_id
        scan = convert.scan_record(msg, self.laser_pose(frame))
        self._remember_stamp(scan.stamp, msg.header.stamp)
        if self._max_valid_range is not None and scan.range_max > self._max_valid_range:
            scan = ScanRecord(
                stamp=scan.stamp,
                angle_min=scan.angle_min,
                angle_increment=scan.angle_increment,
                ranges=scan.ranges,
                range_min=scan.range_min,
                range_max=float(self._max_valid_range),
                laser_pose=scan.laser_pose,
            )
        return scan

    def laser_pose(self, frame: str) -> FloatArray:
        """The pose of laser ``frame`` in the base frame: from tf once, then cached.

        Polls tf against the wall clock (not ROS time, which stands still while a bag is
        paused) for up to ``~tf_timeout`` seconds.
        """
        cached = self._laser_poses.get(frame)
        if cached is not None:
            return cached
        base = self.params.base_frame
        pose: FloatArray | None = None
        if not frame or frame.lstrip("/") == base.lstrip("/"):
            pose = np.zeros(3)
        else:
            deadline = time.monotonic() + self.params.tf_timeout
            while pose is None and not rospy.is_shutdown():
                try:
                    tf = self._tf_buffer.lookup_transform(base, frame, rospy.Time(0))
                    pose = convert.pose_from_transform(tf.transform)
                    rospy.loginfo(
                        "lineslam: laser %s at %s in %s (tf)", frame, np.round(pose, 4), base
                    )
                except (
                    tf2_ros.LookupException,
                    tf2_ros.ConnectivityException,
                    tf2_ros.ExtrapolationException,
                ) as err:
                    if time.monotonic() > deadline:
                        fallback = self.params.laser_pose or (0.0, 0.0, 0.0)
                        rospy.logwarn(
                            "lineslam: no tf from %s to %s after %.1f s (%s); using laser pose %s",
                            base,
                            frame,
                            self.params.tf_timeout,
                            err,
                            list(fallback),
                        )
                        pose = np.asarray(fallback, dtype=float)
                    else:
                        time.sleep(0.02)
            if pose is None:  # shutting down
                pose = np.asarray(self.params.laser_pose or (0.0, 0.0, 0.0), dtype=float)
        self._laser_poses[frame] = pose
        return pose

    def _remember_stamp(self, stamp: float, ros_stamp: Any, keep: int = 512) -> None:
        self._scan_stamps[stamp] = ros_stamp
        self._scan_stamp_order.append(stamp)
        while len(self._scan_stamp_order) > keep:
            self._scan_stamps.pop(self._scan_stamp_order.popleft(), None)

    def ros_stamp(self, stamp: float) -> Any:
        """The exact ROS time of the scan stamped ``stamp`` (rounded from the float if unknown)."""
        known = self._scan_stamps.get(stamp)
        if known is not None:
            return known
        secs = math.floor(stamp)
        nsecs = round((stamp - secs) * 1e9)
        if nsecs >= 1_000_000_000:
            secs, nsecs = secs + 1, nsecs - 1_000_000_000
        return rospy.Time(int(secs), int(nsecs))

    # -- publishing ---------------------------------------------------------------------------

    def publish(self, output: StepOutput) -> None:
        """Pose, path, map markers and map→odom for one filter step."""
        stamp = self.ros_stamp(float(output.stamp))
        hdr = convert.header(stamp, self.params.map_frame)
        pose = np.asarray(output.pose, dtype=float)
        self.pose_pub.publish(convert.pose_with_covariance(pose, output.pose_covariance, hdr))

        self._path.append(convert.pose_stamped(pose, hdr))
        self.path_pub.publish(convert.path_msg(self._path, hdr))

        observed = None
        if output.observations is not None and len(output.observations):
            observed = convert.world_segments(pose, output.observations.endpoints)
        self.map_pub.publish(convert.map_markers(output.map, hdr, observed_segments=observed))

        if self.params.publish_tf:
            # Dated ahead of the scan, so that tf users asking for "now" (rviz, planners)
            # find map→odom until the next step publishes it again, as amcl and gmapping do.
            map_to_odom = np.asarray(self.slam.map_to_odom(), dtype=float)
            if np.all(np.isfinite(map_to_odom)):
                ahead = stamp + rospy.Duration.from_sec(self.params.transform_tolerance)
                tf_hdr = convert.header(ahead, self.params.map_frame)
                self._tf_broadcaster.sendTransform(
                    convert.transform_msg(map_to_odom, tf_hdr, self.params.odom_frame)
                )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros.node [ROS remappings and _params]``."""
    rospy.init_node("lineslam", argv=list(sys.argv if argv is None else argv))
    try:
        config = node_config()
        params = NodeParams.from_ros(config)
        node = LineslamNode(params, config)
    except LineslamError as err:
        rospy.logfatal("lineslam: %s", err)
        return 1
    node.spin()
    rospy.loginfo(
        "lineslam: %d steps, %d messages dropped, %d skipped on errors",
        node.steps,
        node.drops.total,
        node.errors,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
