"""lineslam's ROS 1 node: odometry and laser scans in, the line map, pose, path and tf out.

A thin shell around :class:`lineslam.slam.step.Slam`, the same filter ``lineslam run`` drives:

* subscribes to nav_msgs/Odometry (``~odom_topic``, default /odom) and sensor_msgs/LaserScan
  (``~scan_topic``, default /scan);
* puts the two streams back into one time order with a short buffer
  (:class:`~lineslam.ros_common.merge.TimeOrderedMerger`, in the engine shared with the ROS 2
  node, :class:`~lineslam.ros_common.core.NodeCore`) and feeds them to the filter, dropping
  late, repeated and out-of-order messages with a rate-limited warning instead of stopping;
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

import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lineslam.errors import DependencyError, LineslamError
from lineslam.ros import ROS_HINT

try:
    import rospy
    import tf2_ros
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import LaserScan
    from visualization_msgs.msg import MarkerArray
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS_HINT}") from err

from lineslam.config import Config
from lineslam.records import FloatArray
from lineslam.ros import convert
from lineslam.ros_common.core import (
    ODOM,
    SCAN,
    CoreSettings,
    Frames,
    NodeCore,
    OutputPublisher,
    Sinks,
    Stamps,
)
from lineslam.ros_common.merge import DropCounts
from lineslam.ros_common.messages import split_stamp
from lineslam.ros_common.profiles import node_config as _node_config
from lineslam.slam.telemetry import StepOutput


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
    tf_publish_period: float = 0.05  # s between republications of map→odom at "now" (0: off)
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
            tf_publish_period=float(rospy.get_param("~tf_publish_period", cls.tf_publish_period)),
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
    """The filter's config from ``~profile``, ``~config`` and ``~overrides`` (see
    :func:`lineslam.ros_common.profiles.node_config`)."""
    return _node_config(
        str(rospy.get_param("~profile", "rosbag") or "rosbag"),
        str(rospy.get_param("~config", "") or ""),
        rospy.get_param("~overrides", {}),
    )


class _RospyLog:
    """rospy's log functions as the engine's NodeLog."""

    def info(self, text: str) -> None:
        rospy.loginfo(text)

    def warning(self, text: str) -> None:
        rospy.logwarn(text)

    def error(self, text: str) -> None:
        rospy.logerr(text)


def _time_from_seconds(stamp: float) -> Any:
    return rospy.Time(*split_stamp(stamp))


STAMPS = Stamps(
    to_seconds=lambda t: float(t.secs) + 1e-9 * float(t.nsecs), from_seconds=_time_from_seconds
)


class LineslamNode:
    """Subscriptions and publishers of one running node around the shared engine (NodeCore)."""

    def __init__(self, params: NodeParams, config: Config) -> None:
        self.params = params
        self.config = config
        self._laser_poses: dict[str, FloatArray] = {}
        self.core = NodeCore(
            config,
            CoreSettings(
                max_wait=params.max_wait,
                idle_flush=params.idle_flush,
                laser_frame=params.laser_frame,
            ),
            STAMPS,
            self.laser_pose,
            _RospyLog(),
        )
        self.slam = self.core.slam

        self._tf_buffer = tf2_ros.Buffer(cache_time=rospy.Duration(30.0))
        self._tf_listener = tf2_ros.TransformListener(self._tf_buffer)
        self._tf_broadcaster = tf2_ros.TransformBroadcaster()

        self.pose_pub = rospy.Publisher(
            "/lineslam/pose", PoseWithCovarianceStamped, queue_size=10, latch=True
        )
        self.path_pub = rospy.Publisher("/lineslam/path", PathMsg, queue_size=2, latch=True)
        self.map_pub = rospy.Publisher("/lineslam/map", MarkerArray, queue_size=2, latch=True)
        self.outputs = OutputPublisher(
            convert.BUILD,
            STAMPS,
            Sinks(
                pose=self.pose_pub.publish,
                path=self.path_pub.publish,
                map=self.map_pub.publish,
                tf=self._tf_broadcaster.sendTransform if params.publish_tf else None,
            ),
            Frames(map=params.map_frame, odom=params.odom_frame),
            path_max=params.path_max,
            transform_tolerance=params.transform_tolerance,
        )

        self._tf_timer = None
        if params.publish_tf and params.tf_publish_period > 0.0:
            self._tf_timer = rospy.Timer(
                rospy.Duration.from_sec(params.tf_publish_period),
                lambda _event: self.outputs.republish_tf(rospy.Time.now().to_sec()),
            )

        self._subscribers = [
            rospy.Subscriber(
                params.odom_topic,
                Odometry,
                lambda msg: self.core.push(ODOM, msg),
                queue_size=params.queue_size,
            ),
            rospy.Subscriber(
                params.scan_topic,
                LaserScan,
                lambda msg: self.core.push(SCAN, msg),
                queue_size=params.queue_size,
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
        return self.core.drops

    @property
    def steps(self) -> int:
        return self.core.steps

    @property
    def errors(self) -> int:
        return self.core.errors

    def spin(self) -> None:
        """Process released messages until ROS shuts down (flushing when input goes idle)."""
        while not rospy.is_shutdown():
            ready, idle = self.core.next_batch()
            for released in ready:
                for output in self.core.handle(released):
                    self._publish(output)
            if idle:
                for output in self.core.flush():
                    self._publish(output)

    def _publish(self, output: StepOutput) -> None:
        try:
            stamp = self.core.ros_stamp(float(output.stamp))
            self.outputs.publish(output, stamp, np.asarray(self.slam.map_to_odom(), dtype=float))
        except Exception:  # a failed publish must not stop the node either
            rospy.logerr("lineslam: publishing a step failed:\n%s", traceback.format_exc())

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
