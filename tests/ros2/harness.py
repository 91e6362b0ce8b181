"""Helpers for the ROS 2 integration tests: a private DDS domain, processes we own, probes.

Every test gets a ROS 2 world of its own: its own ``ROS_DOMAIN_ID`` (so tests, and other ROS 2
users of this machine, never see each other's topics), DDS discovery on the loopback only
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, and ``ROS_LOCALHOST_ONLY=1`` for distributions
before Jazzy: no multicast onto the network), Fast DDS as the middleware, and its own ROS_HOME
and log folder. Processes start in their own process group and are stopped by PID (SIGINT,
SIGTERM, SIGKILL) when the test ends, pass or fail (``tests.proc_harness.stop_process``).

The pytest process never creates an rclpy context; it reads what a *probe* process (this file
run as a script with the same Python) writes: one JSON line per received message.

``require_ros2()`` skips without rclpy in this Python, unless ``LINESLAM_REQUIRE_ROS2=1`` (CI).
The ROS 2 tests run in .venv-ros2 (``make test-ros2``): the wheels shadow ROS 1's messages.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script (the probe): make `tests` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.proc_harness import (
    PYTHON,
    OwnedProcess,
    Probe,
    ProcessSession,
    descendants,
    missing_modules,
    probe_ready,
    probe_topics,
    require,
    same_process_alive,
    session_fixture,
    yaw,
)

__all__ = ["PYTHON", "Probe", "Ros2Session", "descendants_alive", "require_ros2", "ros2"]

ROS2_MODULES = (
    "rclpy",
    "rmw_fastrtps_cpp",
    "sensor_msgs.msg",
    "nav_msgs.msg",
    "geometry_msgs.msg",
    "visualization_msgs.msg",
)
LATCHED = ("/lineslam/pose", "/lineslam/path", "/lineslam/map", "/lineslam/world")
INSTALL_HINT = "run the ROS 2 tests in .venv-ros2: make test-ros2"
_domains = itertools.count()


def ros2_missing() -> list[str]:
    """The ROS 2 Python modules missing from this interpreter (empty when usable)."""
    return missing_modules(ROS2_MODULES)


def require_ros2() -> None:
    """Skip the calling test without ROS 2; fail instead when LINESLAM_REQUIRE_ROS2=1."""
    require(
        ros2_missing(), f"ROS 2 not usable from {PYTHON}", INSTALL_HINT, "LINESLAM_REQUIRE_ROS2"
    )


def domain_id() -> int:
    """A DDS domain for one test: 1..100 from this process's id and a counter.

    Domains above ~100 collide with the ports of other domains in Fast DDS' default mapping,
    so ids stay in that range; two pytest processes get different sequences by their PIDs.
    """
    return 1 + (os.getpid() * 7 + next(_domains)) % 100


@dataclass
class Ros2Session(ProcessSession):
    """One private ROS 2 world: a DDS domain and the processes started in it."""

    domain: int = field(default_factory=domain_id)

    def base_env(self) -> dict[str, str]:
        return self.env

    @property
    def env(self) -> dict[str, str]:
        home = self.workdir / "ros_home"
        home.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.update(
            ROS_DOMAIN_ID=str(self.domain),
            ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
            ROS_LOCALHOST_ONLY="1",
            RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
            ROS_HOME=str(home),
            ROS_LOG_DIR=str(home / "log"),
            PYTHONUNBUFFERED="1",
        )
        env.pop("ROS_STATIC_PEERS", None)
        return env

    def node(
        self, params: dict[str, Any] | None = None, name: str = "lineslam_node"
    ) -> OwnedProcess:
        """``python -m lineslam.ros2.node --ros-args -p k:=v ...``."""
        args = ["-m", "lineslam.ros2.node", "--ros-args"]
        for key, value in (params or {}).items():
            args += ["-p", f"{key}:={_param_text(value)}"]
        return self.python(name, args)

    def play(self, bag: Path, rate: float, name: str = "player") -> OwnedProcess:
        """``python -m lineslam.ros2.player BAG --rate R`` (waits for subscribers)."""
        args = ["-m", "lineslam.ros2.player", str(bag), "--rate", f"{rate:g}", "--delay", "1.0"]
        return self.python(name, args)

    def probe(self, topics: dict[str, str], name: str = "probe", full: bool = False) -> Probe:
        """Subscribe to ``topics`` ({topic: "pkg/Type"}) in a probe process."""
        return self.start_probe(Path(__file__).resolve(), topics, name, full, timeout=60.0)


def descendants_alive(process: OwnedProcess) -> list[Callable[[], bool]]:
    """For each process below ``process`` now: a check whether that same process still runs."""
    return [
        (lambda pid=pid, started=started: same_process_alive(pid, started))
        for pid, started in descendants(process.pid).items()
    ]


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(repr(float(v)) for v in value) + "]"
    return str(value)


ros2 = session_fixture("ros2", require_ros2, lambda workdir: Ros2Session(workdir=workdir))
"""A private ROS 2 domain for one test (skips or fails without ROS 2)."""


# ---------------------------------------------------------------------------------------------
# The probe process (runs with rclpy; never imported by pytest's process for rclpy)
# ---------------------------------------------------------------------------------------------


def _stamp(msg: Any) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def _summarize(kind: str, msg: Any, full: bool) -> dict[str, Any]:
    """A JSON-able digest of one message: what the tests assert on."""
    if kind == "geometry_msgs/PoseWithCovarianceStamped":
        p = msg.pose.pose
        return {
            "stamp": _stamp(msg),
            "frame": msg.header.frame_id,
            "pose": [p.position.x, p.position.y, yaw(p.orientation)],
            "cov": [float(v) for v in msg.pose.covariance],
        }
    if kind == "nav_msgs/Odometry":
        p = msg.pose.pose
        return {"stamp": _stamp(msg), "pose": [p.position.x, p.position.y, yaw(p.orientation)]}
    if kind == "nav_msgs/Path":
        poses = None
        if full:
            poses = [
                [q.pose.position.x, q.pose.position.y, yaw(q.pose.orientation)] for q in msg.poses
            ]
        return {"stamp": _stamp(msg), "length": len(msg.poses), "poses": poses}
    if kind == "visualization_msgs/MarkerArray":
        namespaces: dict[str, int] = {}
        for marker in msg.markers:
            namespaces[marker.ns] = namespaces.get(marker.ns, 0) + 1
        return {"markers": len(msg.markers), "namespaces": namespaces}
    if kind == "sensor_msgs/LaserScan":
        return {"stamp": _stamp(msg), "beams": len(msg.ranges)}
    if kind == "geometry_msgs/Twist":
        return {"linear": msg.linear.x, "angular": msg.angular.z}
    return {}


def _probe_main(argv: Sequence[str]) -> int:
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    parser = argparse.ArgumentParser(prog="harness probe")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--full", action="store_true")
    parser.add_argument("topics", nargs="+")
    args = parser.parse_args(list(argv))
    rclpy.init()
    node = Node("lineslam_test_probe")
    out = args.out.open("a", buffering=1)

    for topic, msg_class, callback in probe_topics(
        args.topics, out, lambda kind, msg: _summarize(kind, msg, args.full)
    ):
        # Requested QoS must not exceed what the publisher offers: scans are best effort, and
        # only lineslam's outputs (and the simulator's world) are latched (transient local).
        qos = QoSProfile(
            depth=5000,
            reliability=ReliabilityPolicy.BEST_EFFORT
            if topic.endswith("scan")
            else ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL
            if topic in LATCHED
            else DurabilityPolicy.VOLATILE,
        )
        node.create_subscription(msg_class, topic, callback, qos)
    probe_ready(out)
    with contextlib.suppress(KeyboardInterrupt, Exception):
        rclpy.spin(node)
    out.close()
    rclpy.try_shutdown()
    return 0


def _drive_main(argv: Sequence[str]) -> int:
    """Publish geometry_msgs/Twist (v, ω) on /cmd_vel at 10 Hz until stopped."""
    import rclpy
    from geometry_msgs.msg import Twist
    from rclpy.node import Node

    parser = argparse.ArgumentParser(prog="harness drive")
    parser.add_argument("--v", type=float, default=0.3)
    parser.add_argument("--omega", type=float, default=0.2)
    args = parser.parse_args(list(argv))
    rclpy.init()
    node = Node("lineslam_test_driver")
    pub = node.create_publisher(Twist, "/cmd_vel", 10)
    msg = Twist()
    msg.linear.x, msg.angular.z = args.v, args.omega
    with contextlib.suppress(KeyboardInterrupt, Exception):
        while rclpy.ok():
            pub.publish(msg)
            time.sleep(0.1)
    rclpy.try_shutdown()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "probe":
        return _probe_main(args[1:])
    if args and args[0] == "drive":
        return _drive_main(args[1:])
    sys.stderr.write("usage: harness.py probe --out FILE topic=pkg/Type ...\n")
    return 2


if __name__ == "__main__":
    sys.exit(main())
