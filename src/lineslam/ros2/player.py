"""Play a ROS 1 or ROS 2 bag into ROS 2 at a chosen rate, read with rosbags.

What ``rosbag play`` / ``ros2 bag play`` do for the node, without rosbag2 (the registry has no
wheel of it): messages go out in the bag's recorded order, paced by their bag times divided by
``rate``, on the same topics; /clock carries the bag time (for nodes with use_sim_time), and
/tf and /tf_static are replayed when tf2_msgs is installed. Playback waits until the scan and
odometry topics have subscribers, like ``--wait-for-subscribers``. With ``pause`` it starts
paused; on a terminal, space toggles pause and ``s`` steps one message.

The laser's pose on the robot, which the node would take from /tf_static, is also what
:func:`bag_laser_pose` gives (from lineslam's bag reader), so ``lineslam ros2 --bag`` can hand
it to the node as a parameter where tf2 is not installed.

Run: ``python -m lineslam.ros2.player BAG [--rate R] [--pause] [--delay S]``
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lineslam.errors import DependencyError, LineslamError, SourceError
from lineslam.records import FloatArray
from lineslam.ros2 import ROS2_HINT

try:
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import LaserScan
except ImportError as err:  # pragma: no cover - depends on the machine
    raise DependencyError(f"{err.name or err}: {ROS2_HINT}") from err

from lineslam.ros2 import convert

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"


@dataclass(frozen=True)
class BagMessage:
    """One message to play: its bag time (ns), topic, type and rclpy message."""

    time_ns: int
    topic: str
    msgtype: str
    msg: Any


def _is_ros1(path: Path) -> bool:
    return path.is_file() and path.suffix == ".bag"


def bag_messages(path: Path, topics: Sequence[str] = ("/scan", "/odom")) -> Iterator[BagMessage]:
    """The bag's LaserScan, Odometry (and TFMessage, when tf2_msgs is installed) messages."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from lineslam.sources.rosbag import _BAG_ERRORS, _one_line

    tf_type = convert.tf_message_type()
    store = get_typestore(Stores.ROS1_NOETIC if _is_ros1(path) else Stores.LATEST)
    try:
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    except _BAG_ERRORS as err:
        raise SourceError(f"{path}: not a readable ROS bag: {_one_line(err)}") from err
    try:
        wanted = [
            c
            for c in reader.connections
            if (c.topic in topics and c.msgtype in (SCAN_TYPE, ODOM_TYPE))
            or (tf_type is not None and c.msgtype == TF_TYPE)
        ]
        for connection, timestamp, raw in reader.messages(connections=wanted):
            msg: Any = reader.deserialize(raw, connection.msgtype)
            if connection.msgtype == SCAN_TYPE:
                out: Any = convert.laser_scan_from_bag(msg)
            elif connection.msgtype == ODOM_TYPE:
                out = convert.odometry_from_bag(msg)
            else:
                assert tf_type is not None
                out = tf_type(transforms=[convert.transform_from_bag(t) for t in msg.transforms])
            yield BagMessage(int(timestamp), connection.topic, connection.msgtype, out)
    except _BAG_ERRORS as err:
        raise SourceError(f"{path}: corrupt bag: {_one_line(err)}") from err
    finally:
        with contextlib.suppress(*_BAG_ERRORS):
            reader.close()


def bag_laser_pose(path: Path) -> FloatArray:
    """The laser's pose in the base frame, as lineslam's bag reader finds it (from tf)."""
    from lineslam.sources import SourceOptions
    from lineslam.sources.rosbag import RosbagSource

    source = RosbagSource(path, SourceOptions())
    return source.laser_pose


class _Keys:
    """Space toggles pause, ``s`` steps; only when stdin is a terminal."""

    def __init__(self) -> None:
        self.enabled = False
        self._saved: Any = None
        with contextlib.suppress(Exception):
            if os.isatty(sys.stdin.fileno()):
                import termios
                import tty

                self._saved = termios.tcgetattr(sys.stdin.fileno())
                tty.setcbreak(sys.stdin.fileno())
                self.enabled = True

    def read(self, timeout: float) -> str | None:
        if not self.enabled:
            time.sleep(timeout)
            return None
        ready, _, _ = select.select([sys.stdin], [], [], timeout)
        return sys.stdin.read(1) if ready else None

    def close(self) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._saved)


class BagPlayer(Node):
    """Publishers for one bag's topics and the pacing loop."""

    def __init__(self, rate: float) -> None:
        super().__init__("player")
        if not rate > 0.0:
            raise LineslamError(f"--rate must be positive, got {rate}")
        self.rate = rate
        self._topic_publishers: dict[str, Any] = {}
        self.clock_pub = self.create_publisher(Clock, "/clock", 10)
        self.published = 0

    def publisher(self, item: BagMessage) -> Any:
        pub = self._topic_publishers.get(item.topic)
        if pub is None:
            if item.msgtype == SCAN_TYPE:
                pub = self.create_publisher(LaserScan, item.topic, QoSProfile(depth=1000))
            elif item.msgtype == ODOM_TYPE:
                pub = self.create_publisher(Odometry, item.topic, QoSProfile(depth=1000))
            else:
                static = item.topic == "/tf_static"
                qos = QoSProfile(
                    depth=100,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL
                    if static
                    else DurabilityPolicy.VOLATILE,
                )
                pub = self.create_publisher(type(item.msg), item.topic, qos)
            self._topic_publishers[item.topic] = pub
        return pub

    def wait_for_subscribers(self, topics: Sequence[str], timeout: float) -> bool:
        """Wait until each of ``topics`` has a subscriber (False after ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        while rclpy.ok() and time.monotonic() < deadline:
            if all(self.count_subscribers(t) > 0 for t in topics):
                return True
            time.sleep(0.05)
        return False

    def play(self, items: Sequence[BagMessage], pause: bool = False) -> int:
        """Publish ``items`` paced by bag time / rate; returns how many were published."""
        if not items:
            return 0
        keys = _Keys()
        paused = pause
        try:
            start_bag = items[0].time_ns
            start_wall = time.monotonic()
            i = 0
            while i < len(items) and rclpy.ok():
                item = items[i]
                key = keys.read(0.0) if keys.enabled else None
                if key == " ":
                    paused = not paused
                if paused and key != "s":
                    keys.read(0.05)
                    # keep the schedule where it stands while paused
                    start_wall = time.monotonic() - (item.time_ns - start_bag) * 1e-9 / self.rate
                    continue
                due = start_wall + (item.time_ns - start_bag) * 1e-9 / self.rate
                delay = due - time.monotonic()
                if delay > 0 and key != "s":
                    time.sleep(min(delay, 0.05))
                    continue
                sec, nanosec = divmod(item.time_ns, 1_000_000_000)
                self.clock_pub.publish(Clock(clock=convert.Time(sec=sec, nanosec=nanosec)))
                self.publisher(item).publish(item.msg)
                self.published += 1
                i += 1
        finally:
            keys.close()
        return self.published


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python -m lineslam.ros2.player BAG [--rate R] [--pause] [--delay S]``."""
    args_in = list(sys.argv if argv is None else argv)
    ros_args = rclpy.utilities.remove_ros_args(args_in)[1:]
    parser = argparse.ArgumentParser(prog="lineslam.ros2.player", description=__doc__)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed (1: real time)")
    parser.add_argument("--pause", action="store_true", help="start paused (space, s on a tty)")
    parser.add_argument("--delay", type=float, default=0.0, help="seconds to wait first")
    parser.add_argument("--scan-topic", default="/scan")
    parser.add_argument("--odom-topic", default="/odom")
    parser.add_argument(
        "--wait-for-subscribers", type=float, default=30.0, help="seconds (0: do not wait)"
    )
    args = parser.parse_args(ros_args)
    rclpy.init(args=args_in)
    node = BagPlayer(args.rate)
    log = node.get_logger()
    try:
        items = list(bag_messages(args.bag, (args.scan_topic, args.odom_topic)))
        topics = sorted({i.topic for i in items if i.msgtype in (SCAN_TYPE, ODOM_TYPE)})
        for item in items:
            node.publisher(item)
        if args.wait_for_subscribers > 0 and not node.wait_for_subscribers(
            topics, args.wait_for_subscribers
        ):
            log.warning(f"player: no subscriber on all of {topics}; playing anyway")
        time.sleep(max(args.delay, 0.0))
        log.info(f"player: {len(items)} messages from {args.bag} at {args.rate:g}× on {topics}")
        count = node.play(items, pause=args.pause)
        log.info(f"player: done, {count} messages published")
        time.sleep(0.5)  # let the last messages leave before the publishers go
    except LineslamError as err:
        log.fatal(f"player: {err}")
        return 2
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
