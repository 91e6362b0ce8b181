"""lineslam's ROS 2 node: odometry and laser scans in, the line map, pose, path and tf out.

The same shell as the ROS 1 node (:mod:`lineslam.ros.node`) around the same engine
(:class:`lineslam.ros_common.core.NodeCore`, i.e. the ``Slam`` that ``lineslam run`` drives):

* subscribes to nav_msgs/Odometry (``odom_topic``, reliable) and sensor_msgs/LaserScan
  (``scan_topic``, the sensor-data QoS: best effort, volatile), with ``queue_size`` deep
  histories so a burst is queued rather than overwritten;
* puts the two streams back into one time order with a short buffer and feeds the filter,
  dropping late, repeated and out-of-order messages with a rate-limited warning;
* publishes /lineslam/map (visualization_msgs/MarkerArray), /lineslam/pose
  (geometry_msgs/PoseWithCovarianceStamped) and /lineslam/path (nav_msgs/Path), each with the
  scan's stamp and "transient local" durability (a late subscriber gets the latest, like ROS 1's
  latched topics), and map→odom on /tf when tf2_msgs is installed (any ROS 2 distribution; the
  registry's wheels lack it, and the node says so once).

The laser's pose on the robot: the ``laser_pose`` parameter ([x, y, θ]) when given, else from
tf (``base_frame`` → the scan's frame) when tf2_ros is installed, else the identity (warned).
The filter's settings: ``profile``, ``config`` (a lineslam YAML file) and ``overrides`` (YAML
text of config sections), as for the ROS 1 node.

Why a worker thread: the executor runs the subscription callbacks on its own thread, and they
only queue messages; the main thread alone touches the filter.

Run: ``python -m lineslam.ros2.node --ros-args -p profile:=sim -p laser_pose:='[0.1, 0., 0.]'``
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import yaml

from lineslam.errors import DependencyError, LineslamError
from lineslam.ros2 import ROS2_HINT

try:
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )
    from sensor_msgs.msg import LaserScan
    from visualization_msgs.msg import MarkerArray
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS2_HINT}") from err

from lineslam.config import Config
from lineslam.records import FloatArray
from lineslam.ros2 import convert
from lineslam.ros_common.core import (
    ODOM,
    SCAN,
    CoreSettings,
    Frames,
    NodeCore,
    OutputPublisher,
    Sinks,
)
from lineslam.ros_common.messages import pose_from_transform
from lineslam.ros_common.profiles import node_config
from lineslam.slam.telemetry import StepOutput

NodeT = TypeVar("NodeT", bound=Node)

#: Parameters and their defaults ("" and None: unset).
DEFAULTS: dict[str, Any] = {
    "odom_topic": "/odom",
    "scan_topic": "/scan",
    "map_frame": "map",
    "odom_frame": "odom",
    "base_frame": "base_link",
    "laser_frame": "",
    "laser_pose": None,
    "tf_timeout": 2.0,
    "profile": "rosbag",
    "config": "",
    "overrides": "",
    "max_wait": 0.5,
    "idle_flush": 1.0,
    "publish_tf": True,
    "transform_tolerance": 0.1,
    "tf_publish_period": 0.05,  # s between republications of map→odom at "now" (0: off)
    "path_max": 0,
    "queue_size": 1000,
    "scan_reliability": "best_effort",
    "exit_after_idle": 0.0,  # s without input after the last step: exit (0: run until stopped)
}


@dataclass(frozen=True)
class NodeParams:
    """The node's parameters, read once at start."""

    values: dict[str, Any]

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    @property
    def laser_pose(self) -> tuple[float, float, float] | None:
        value = self.values["laser_pose"]
        if value is None or (isinstance(value, str) and not value.strip()):
            return None
        if isinstance(value, str):
            value = yaml.safe_load(value)
        try:
            x, y, theta = (float(v) for v in value)
        except (TypeError, ValueError) as err:
            raise LineslamError(f"laser_pose must be [x, y, theta], got {value!r}") from err
        return (x, y, theta)

    @property
    def overrides(self) -> dict[str, Any]:
        text = self.values["overrides"]
        if not text:
            return {}
        try:
            data = yaml.safe_load(text) if isinstance(text, str) else text
        except yaml.YAMLError as err:
            raise LineslamError(f"overrides is not YAML: {err}") from err
        if not isinstance(data, dict):
            raise LineslamError(f"overrides must be a mapping of config sections, got {text!r}")
        return data


class _RclpyLog:
    """An rclpy logger as the engine's NodeLog."""

    def __init__(self, logger: Any) -> None:
        self._logger = logger

    def info(self, text: str) -> None:
        self._logger.info(text)

    def warning(self, text: str) -> None:
        self._logger.warning(text)

    def error(self, text: str) -> None:
        self._logger.error(text)


#: Poses kept for slow readers and late joiners of /lineslam/pose.
POSE_HISTORY = 200


def _latched(depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def scan_qos(depth: int, reliability: str = "best_effort") -> QoSProfile:
    """The sensor-data QoS (best effort, volatile) with a deeper history."""
    policy = {
        "best_effort": ReliabilityPolicy.BEST_EFFORT,
        "reliable": ReliabilityPolicy.RELIABLE,
    }.get(reliability)
    if policy is None:
        raise LineslamError(
            f"scan_reliability must be 'best_effort' or 'reliable', got {reliability!r}"
        )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=policy,
        durability=DurabilityPolicy.VOLATILE,
    )


class LineslamNode(Node):
    """The rclpy node: parameters, subscriptions, publishers, and the engine they feed."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__("lineslam", **node_kwargs)
        dynamic = ParameterDescriptor(dynamic_typing=True)
        for name, default in DEFAULTS.items():
            self.declare_parameter(name, default, dynamic if default is None else None)
        self.params = NodeParams({name: self.get_parameter(name).value for name in DEFAULTS})
        params = self.params
        self.config: Config = node_config(
            str(params["profile"]), str(params["config"]), params.overrides
        )
        self._fallback_pose = params.laser_pose
        self._laser_poses: dict[str, FloatArray] = {}
        self._tf_buffer: Any = None
        self._tf_listener: Any = None
        if self._fallback_pose is None:
            self._start_tf_listener()

        self.core = NodeCore(
            self.config,
            CoreSettings(
                max_wait=float(params["max_wait"]),
                idle_flush=float(params["idle_flush"]),
                laser_frame=str(params["laser_frame"]),
            ),
            convert.STAMPS,
            self.laser_pose,
            _RclpyLog(self.get_logger()),
        )

        # Deep enough for a burst: one odometry message can complete many waiting scans, and a
        # reliable KEEP_LAST writer drops what a slow reader has not yet acknowledged.
        self.pose_pub = self.create_publisher(
            PoseWithCovarianceStamped, "/lineslam/pose", _latched(POSE_HISTORY)
        )
        self.path_pub = self.create_publisher(PathMsg, "/lineslam/path", _latched(1))
        self.map_pub = self.create_publisher(MarkerArray, "/lineslam/map", _latched(1))
        tf_sink = self._tf_sink() if params["publish_tf"] else None
        self.outputs = OutputPublisher(
            convert.BUILD,
            convert.STAMPS,
            Sinks(
                pose=self.pose_pub.publish,
                path=self.path_pub.publish,
                map=self.map_pub.publish,
                tf=tf_sink,
            ),
            Frames(map=str(params["map_frame"]), odom=str(params["odom_frame"])),
            path_max=int(params["path_max"]),
            transform_tolerance=float(params["transform_tolerance"]),
        )

        period = float(params["tf_publish_period"])
        if tf_sink is not None and period > 0.0:
            self.create_timer(
                period,
                lambda: self.outputs.republish_tf(self.get_clock().now().nanoseconds * 1e-9),
            )

        depth = int(params["queue_size"])
        reliable = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE
        )
        self.odom_sub = self.create_subscription(
            Odometry, str(params["odom_topic"]), lambda m: self.core.push(ODOM, m), reliable
        )
        self.scan_sub = self.create_subscription(
            LaserScan,
            str(params["scan_topic"]),
            lambda m: self.core.push(SCAN, m),
            scan_qos(depth, str(params["scan_reliability"])),
        )
        self.get_logger().info(
            f"lineslam: odometry on {params['odom_topic']}, scans on {params['scan_topic']}, "
            f"map in frame {params['map_frame']} (profile {params['profile']})"
        )

    # -- tf -----------------------------------------------------------------------------------

    def _tf_sink(self) -> Any:
        tf_type = convert.tf_message_type()
        if tf_type is None:
            self.get_logger().info(
                "lineslam: tf2_msgs is not installed (the ROS 2 wheels lack it), so map→odom "
                "is not published on /tf; a ROS 2 distribution has it"
            )
            return None
        publisher = self.create_publisher(tf_type, "/tf", 100)
        return lambda transform: publisher.publish(tf_type(transforms=[transform]))

    def _start_tf_listener(self) -> None:
        try:
            import tf2_ros
        except ImportError:
            return
        self._tf_buffer = tf2_ros.Buffer()
        self._tf_listener = tf2_ros.TransformListener(self._tf_buffer, self)

    def laser_pose(self, frame: str) -> FloatArray:
        """The pose of laser ``frame`` in the base frame: the parameter, tf, or the identity."""
        cached = self._laser_poses.get(frame)
        if cached is not None:
            return cached
        base = str(self.params["base_frame"])
        pose: FloatArray | None = None
        if self._fallback_pose is not None:
            pose = np.asarray(self._fallback_pose, dtype=float)
        elif not frame or frame.lstrip("/") == base.lstrip("/"):
            pose = np.zeros(3)
        elif self._tf_buffer is not None:
            pose = self._lookup_laser(base, frame)
        if pose is None:
            self.get_logger().warning(
                f"lineslam: no tf from {base} to {frame} (set the laser_pose parameter); "
                "using laser pose [0.0, 0.0, 0.0]"
            )
            pose = np.zeros(3)
        self._laser_poses[frame] = pose
        return pose

    def _lookup_laser(self, base: str, frame: str) -> FloatArray | None:
        deadline = time.monotonic() + float(self.params["tf_timeout"])
        while rclpy.ok() and time.monotonic() < deadline:
            try:
                tf = self._tf_buffer.lookup_transform(base, frame, rclpy.time.Time())
            except Exception:  # tf2's lookup, connectivity and extrapolation errors
                time.sleep(0.02)
                continue
            return pose_from_transform(tf.transform)
        return None

    # -- the worker -------------------------------------------------------------------------

    def work(self) -> None:
        """Process released messages until the context shuts down (Ctrl-C, SIGTERM), or, with
        ``exit_after_idle`` > 0, until input stopped that long after everything was processed
        (a played bag ended: lets a script wait for the node instead of guessing)."""
        exit_after = float(self.params["exit_after_idle"])
        while self.context.ok():
            if exit_after > 0.0 and self.core.idle_seconds() > exit_after:
                self.get_logger().info(f"lineslam: no input for {exit_after:g} s, exiting")
                return
            ready, idle = self.core.next_batch()
            for released in ready:
                if not self.context.ok():
                    return
                for output in self.core.handle(released):
                    self._publish(output)
            if idle:
                for output in self.core.flush():
                    self._publish(output)

    def _publish(self, output: StepOutput) -> None:
        try:
            stamp = self.core.ros_stamp(float(output.stamp))
            map_to_odom = np.asarray(self.core.slam.map_to_odom(), dtype=float)
            self.outputs.publish(output, stamp, map_to_odom)
        except Exception:  # a failed publish must not stop the node either
            if self.context.ok():
                self.get_logger().error(f"lineslam: publishing failed:\n{traceback.format_exc()}")


def spin_in_background(node: Node) -> tuple[SingleThreadedExecutor, threading.Thread]:
    """Run ``node``'s callbacks on an executor in a daemon thread."""
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:
            pass

    thread = threading.Thread(target=spin, name=f"{node.get_name()}-executor", daemon=True)
    thread.start()
    return executor, thread


def run_node(
    make: Callable[[], NodeT],
    name: str,
    work: Callable[[NodeT], None],
    argv: Sequence[str] | None = None,
    report: Callable[[NodeT], None] | None = None,
) -> int:
    """A node's whole life for an entry point: init, build (a LineslamError is one fatal log
    line and exit code 1), callbacks spinning in the background while ``work`` runs until it
    returns or Ctrl-C, ``report``, then shutdown."""
    rclpy.init(args=list(sys.argv if argv is None else argv))
    try:
        node = make()
    except LineslamError as err:
        rclpy.logging.get_logger(name).fatal(f"{name}: {err}")
        rclpy.try_shutdown()
        return 1
    executor, thread = spin_in_background(node)
    try:
        work(node)
    except KeyboardInterrupt:
        pass
    if report is not None:
        report(node)
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()
    rclpy.try_shutdown()
    thread.join(timeout=2.0)
    return 0


def _report_counts(node: LineslamNode) -> None:
    core = node.core
    # stderr, not the logger: after Ctrl-C the context (and /rosout with it) is gone
    sys.stderr.write(
        f"lineslam: {core.scans_in} scans in, {core.steps} steps, {core.drops.total} messages "
        f"dropped, {core.invalid} invalid, {core.errors} skipped on errors\n"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros2.node [--ros-args -p name:=value ...]``."""
    return run_node(LineslamNode, "lineslam", LineslamNode.work, argv, _report_counts)


if __name__ == "__main__":
    sys.exit(main())
