"""lineslam's simulated world as a ROS 2 node: a robot driven by /cmd_vel, with ground truth.

The ROS 2 twin of :mod:`lineslam.ros.sim_node`: nav_msgs/Odometry on /odom (noisy wheel
odometry), sensor_msgs/LaserScan on /scan (sensor-data QoS) in frame ``laser``, the true pose
on /lineslam/truth and the true walls on /lineslam/world (transient local); odom→base_link and
base_link→laser on /tf and /tf_static when tf2_msgs is installed. Driven by geometry_msgs/Twist
on /cmd_vel; a command older than ``cmd_timeout`` s stops the robot, or with ``autodrive`` hands
over to the built-in route's follower. The laser's mount is logged so the SLAM node can be given
it as ``laser_pose`` where tf2 is missing (``lineslam ros2 --simulator`` does that).

Run: ``python -m lineslam.ros2.sim_node --ros-args -p rate:=10.0 -p autodrive:=true``
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lineslam.errors import DependencyError, LineslamError
from lineslam.ros2 import ROS2_HINT

try:
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import LaserScan
    from visualization_msgs.msg import MarkerArray
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS2_HINT}") from err

from lineslam.config import load_config
from lineslam.records import OdometryRecord, ScanRecord, TruthRecord
from lineslam.ros2 import convert
from lineslam.ros2.node import run_node, scan_qos
from lineslam.ros_common.sim import RouteFollower, VelocityCommand
from lineslam.sim.robot import SimConfig, SimulatedRobot, default_route
from lineslam.sim.world import default_world

PARAMS: dict[str, Any] = {
    "rate": 10.0,
    "seed": -1,  # -1: the config's seed
    "cmd_timeout": 0.5,
    "autodrive": False,
    "config": "",
    "odom_frame": "odom",
    "base_frame": "base_link",
    "laser_frame": "laser",
    "truth_frame": "map",
    "truth_child_frame": "base_link_truth",
}


class SimNode(Node):
    """The simulated robot, its publishers and the /cmd_vel subscription."""

    def __init__(self) -> None:
        super().__init__("simulator")
        for name, default in PARAMS.items():
            self.declare_parameter(name, default)
        p = {name: self.get_parameter(name).value for name in PARAMS}
        self.rate = float(p["rate"])
        if self.rate <= 0.0:
            raise LineslamError(f"rate must be positive, got {self.rate}")
        config = load_config(Path(p["config"]) if p["config"] else None)
        sim = config.sim
        if int(p["seed"]) >= 0:
            sim = SimConfig.model_validate({**sim.model_dump(), "seed": int(p["seed"])})
        self.frames = {k: str(p[f"{k}_frame"]) for k in ("odom", "base", "laser", "truth")}
        self.frames["truth_child"] = str(p["truth_child_frame"])
        self.world = default_world()
        self.robot = SimulatedRobot(self.world, sim)
        follower = RouteFollower(default_route(), sim.speed_mps) if p["autodrive"] else None
        self.commands = VelocityCommand(float(p["cmd_timeout"]), follower)
        self.laser_pose = np.asarray(sim.laser_pose, dtype=float)
        self._velocity = (0.0, 0.0)
        self._stamp0 = time.time()
        self._sim0 = self.robot.stamp

        self.odom_pub = self.create_publisher(Odometry, "/odom", 50)
        self.scan_pub = self.create_publisher(LaserScan, "/scan", scan_qos(20))
        self.truth_pub = self.create_publisher(Odometry, "/lineslam/truth", 50)
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.world_pub = self.create_publisher(MarkerArray, "/lineslam/world", latched)
        self.tf_type: Any = convert.tf_message_type()
        self.tf_pub: Any = None
        self.tf_static_pub: Any = None
        if self.tf_type is not None:
            self.tf_pub = self.create_publisher(self.tf_type, "/tf", 100)
            self.tf_static_pub = self.create_publisher(self.tf_type, "/tf_static", latched)
        self.cmd_sub = self.create_subscription(Twist, "/cmd_vel", self._on_cmd, 10)

        now = convert.time_msg(self._stamp0)
        build = convert.BUILD
        self.world_pub.publish(
            build.walls_marker(self.world.walls, build.header(now, self.frames["truth"]))
        )
        if self.tf_static_pub is not None:
            mount = build.transform_msg(
                self.laser_pose, build.header(now, self.frames["base"]), self.frames["laser"]
            )
            tf_type: Any = self.tf_type
            self.tf_static_pub.publish(tf_type(transforms=[mount]))

    def _on_cmd(self, msg: Twist) -> None:
        if not self.commands.receive(float(msg.linear.x), float(msg.angular.z)):
            self.get_logger().warning("simulator: ignoring a non-finite /cmd_vel")

    def command(self) -> tuple[float, float]:
        """The velocity to apply now: the latest fresh /cmd_vel, else autodrive, else stop."""
        return self.commands.now(self.robot.pose)

    def publish(self, record: object) -> None:
        build, frames = convert.BUILD, self.frames
        if isinstance(record, (OdometryRecord, ScanRecord, TruthRecord)):
            stamp = convert.time_msg(self._stamp0 + (record.stamp - self._sim0))
        if isinstance(record, OdometryRecord):
            hdr = build.header(stamp, frames["odom"])
            self.odom_pub.publish(
                build.odometry_msg(record.pose, hdr, frames["base"], *self._velocity)
            )
            if self.tf_pub is not None:
                transform = build.transform_msg(record.pose, hdr, frames["base"])
                self.tf_pub.publish(self.tf_type(transforms=[transform]))
        elif isinstance(record, ScanRecord):
            self.scan_pub.publish(
                build.laser_scan_msg(record, build.header(stamp, frames["laser"]))
            )
        elif isinstance(record, TruthRecord):
            hdr = build.header(stamp, frames["truth"])
            self.truth_pub.publish(
                build.odometry_msg(record.pose, hdr, frames["truth_child"], *self._velocity)
            )

    def step(self) -> None:
        """Advance the world by one period and publish its records."""
        v, omega = self.command()
        self._velocity = (v, omega)
        for record in self.robot.step(v, omega, 1.0 / self.rate):
            self.publish(record)

    def run(self) -> None:
        """Step at ``rate`` Hz of wall time until shutdown."""
        for record in self.robot.observe():
            self.publish(record)
        period = 1.0 / self.rate
        next_time = time.monotonic()
        while self.context.ok():
            self.step()
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))


def _announce_and_run(node: SimNode) -> None:
    node.get_logger().info(
        f"simulator: {len(node.world)} walls, {node.rate:g} Hz, autodrive "
        f"{'on' if node.commands.follower is not None else 'off'}, laser at "
        f"{[round(float(v), 4) for v in node.laser_pose]} in {node.frames['base']}; "
        "drive it on /cmd_vel"
    )
    node.run()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros2.sim_node [--ros-args -p name:=value ...]``."""
    return run_node(SimNode, "simulator", _announce_and_run, argv)


if __name__ == "__main__":
    sys.exit(main())
