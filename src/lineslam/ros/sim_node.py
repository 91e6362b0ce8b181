"""lineslam's simulated world as a ROS 1 node: a robot driven by /cmd_vel, with ground truth.

Publishes what a real wheeled robot with a 2D laser would, so the lineslam node cannot tell the
difference: nav_msgs/Odometry on /odom and odom→base_link on /tf (noisy wheel odometry),
sensor_msgs/LaserScan on /scan in frame ``laser`` (base_link→laser on /tf_static), plus what
only a simulator knows: the true pose as nav_msgs/Odometry on /lineslam/truth (frame ``map``:
the filter starts at the odometry's start pose, which is the true start pose) and the true
walls as a latched MarkerArray on /lineslam/world.

Driven by geometry_msgs/Twist on /cmd_vel (linear.x, angular.z). A command older than
``~cmd_timeout`` seconds stops the robot (a dead-man switch, like a real base), or, with
``~autodrive`` true, hands over to a pure-pursuit follower of the built-in route, so a test or
a demo can run without a keyboard. The world steps ``~rate`` times per second of wall time.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lineslam.errors import DependencyError, LineslamError
from lineslam.records import OdometryRecord, ScanRecord, TruthRecord
from lineslam.ros import ROS_HINT

try:
    import rospy
    import tf2_ros
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import LaserScan
    from visualization_msgs.msg import MarkerArray
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS_HINT}") from err

from lineslam.config import load_config
from lineslam.ros import convert
from lineslam.ros_common.sim import RouteFollower, VelocityCommand
from lineslam.sim.robot import SimConfig, SimulatedRobot, default_route
from lineslam.sim.world import World, default_world


class SimNode:
    """The simulated robot, its publishers and the /cmd_vel subscription."""

    def __init__(
        self,
        config: SimConfig,
        world: World,
        rate: float,
        cmd_timeout: float,
        autodrive: bool,
        frames: dict[str, str],
    ) -> None:
        if rate <= 0.0:
            raise LineslamError(f"~rate must be positive, got {rate}")
        self.config = config
        self.world = world
        self.rate = rate
        self.frames = frames
        self.robot = SimulatedRobot(world, config)
        follower = RouteFollower(default_route(), config.speed_mps) if autodrive else None
        self.commands = VelocityCommand(cmd_timeout, follower)
        self._stamp0 = rospy.Time.now().to_sec()
        self._sim0 = self.robot.stamp
        self._velocity = (0.0, 0.0)

        self.odom_pub = rospy.Publisher("/odom", Odometry, queue_size=50)
        self.scan_pub = rospy.Publisher("/scan", LaserScan, queue_size=20)
        self.truth_pub = rospy.Publisher("/lineslam/truth", Odometry, queue_size=50)
        self.world_pub = rospy.Publisher("/lineslam/world", MarkerArray, queue_size=1, latch=True)
        self.tf = tf2_ros.TransformBroadcaster()
        self.tf_static = tf2_ros.StaticTransformBroadcaster()
        self.cmd_sub = rospy.Subscriber("/cmd_vel", Twist, self._on_cmd, queue_size=10)

        now = rospy.Time.now()
        laser = np.asarray(config.laser_pose, dtype=float)
        self.tf_static.sendTransform(
            convert.transform_msg(laser, convert.header(now, frames["base"]), child=frames["laser"])
        )
        self.world_pub.publish(
            convert.walls_marker(world.walls, convert.header(now, frames["truth"]))
        )

    def _on_cmd(self, msg: Twist) -> None:
        if not self.commands.receive(float(msg.linear.x), float(msg.angular.z)):
            rospy.logwarn_throttle(5.0, "simulator: ignoring a non-finite /cmd_vel")

    def command(self) -> tuple[float, float]:
        """The velocity to apply now: the latest fresh /cmd_vel, else autodrive, else stop."""
        return self.commands.now(self.robot.pose)

    def ros_time(self, sim_stamp: float) -> rospy.Time:
        return rospy.Time.from_sec(self._stamp0 + (sim_stamp - self._sim0))

    def step(self) -> None:
        """Advance the world by one period and publish its records."""
        v, omega = self.command()
        self._velocity = (v, omega)
        for record in self.robot.step(v, omega, 1.0 / self.rate):
            self.publish(record)

    def publish(self, record: object) -> None:
        frames = self.frames
        if isinstance(record, OdometryRecord):
            hdr = convert.header(self.ros_time(record.stamp), frames["odom"])
            self.odom_pub.publish(
                convert.odometry_msg(record.pose, hdr, frames["base"], *self._velocity)
            )
            self.tf.sendTransform(convert.transform_msg(record.pose, hdr, frames["base"]))
        elif isinstance(record, ScanRecord):
            hdr = convert.header(self.ros_time(record.stamp), frames["laser"])
            self.scan_pub.publish(convert.laser_scan_msg(record, hdr))
        elif isinstance(record, TruthRecord):
            hdr = convert.header(self.ros_time(record.stamp), frames["truth"])
            self.truth_pub.publish(
                convert.odometry_msg(record.pose, hdr, frames["truth_child"], *self._velocity)
            )

    def spin(self) -> None:
        """Step at ``rate`` Hz until shutdown; the first instant is published before moving."""
        for record in self.robot.observe():
            self.publish(record)
        period = rospy.Rate(self.rate)
        while not rospy.is_shutdown():
            self.step()
            try:
                period.sleep()
            except rospy.ROSInterruptException:
                break


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros.sim_node`` (params: ~rate, ~seed, ~autodrive, ...)."""
    rospy.init_node("lineslam_sim", argv=list(sys.argv if argv is None else argv))
    try:
        path = str(rospy.get_param("~config", "") or "")
        config = load_config(Path(path) if path else None).sim
        seed = rospy.get_param("~seed", None)
        if seed is not None:
            config = SimConfig.model_validate({**config.model_dump(), "seed": int(seed)})
        node = SimNode(
            config=config,
            world=default_world(),
            rate=float(rospy.get_param("~rate", 10.0)),
            cmd_timeout=float(rospy.get_param("~cmd_timeout", 0.5)),
            autodrive=bool(rospy.get_param("~autodrive", False)),
            frames={
                "odom": str(rospy.get_param("~odom_frame", "odom")),
                "base": str(rospy.get_param("~base_frame", "base_link")),
                "laser": str(rospy.get_param("~laser_frame", "laser")),
                "truth": str(rospy.get_param("~truth_frame", "map")),
                "truth_child": str(rospy.get_param("~truth_child_frame", "base_link_truth")),
            },
        )
    except LineslamError as err:
        rospy.logfatal("simulator: %s", err)
        return 1
    rospy.loginfo(
        "simulator: %d walls, %.0f Hz, autodrive %s; drive it on /cmd_vel",
        len(node.world),
        node.rate,
        "on" if node.commands.follower is not None else "off",
    )
    node.spin()
    return 0


if __name__ == "__main__":
    sys.exit(main())
