"""Helpers for the ROS 1 integration tests: a private roscore, processes we own, and probes.

Why a harness: the tests run real ROS processes (roscore, rosbag play, roslaunch, lineslam's
node) and must neither collide with a ROS master someone else runs on this machine nor leave a
process behind. So every test gets a master on a free loopback port, its own ROS_HOME and log
folder, and every process is started in its own process group and stopped by its PID (SIGINT,
then SIGTERM, then SIGKILL) when the test ends, pass or fail.

The pytest process itself never imports rospy (``rospy.init_node`` binds a process to one
master for life). It talks to the master over XML-RPC, and it subscribes through a *probe*: this
file run as a script with the venv's Python (``python tests/ros_harness.py probe ...``) writes
one JSON line per received message, which the test reads while the probe keeps running.

``ros_available()`` says whether Debian's ROS 1 is installed; the ``ros`` fixture skips when it
is not, unless ``LINESLAM_REQUIRE_ROS=1`` (CI), which turns the skip into a failure.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import sys
import xmlrpc.client
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script (the probe): make `tests` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.proc_harness import (
    PYTHON,
    OwnedProcess,
    Probe,
    ProcessSession,
    descendants,
    free_port,
    missing_modules,
    probe_ready,
    probe_topics,
    require,
    session_fixture,
    session_scope,
    stop_process,
    wait_until,
    yaw,
)

__all__ = ["PYTHON", "Probe", "RosProcess", "RosSession", "descendants", "free_port", "ros"]
__all__ += ["master_answers", "require_ros", "ros_session", "stop_process", "wait_until"]

REPO_ROOT = Path(__file__).resolve().parents[1]
ROS_PACKAGE_DIR = REPO_ROOT / "src" / "lineslam" / "ros" / "package"
RosProcess = OwnedProcess

ROS_EXECUTABLES = ("roscore", "rosbag", "roslaunch")
ROS_MODULES = (
    "rospy",
    "rosbag",
    "rosgraph",
    "tf2_ros",
    "sensor_msgs.msg",
    "nav_msgs.msg",
    "geometry_msgs.msg",
    "visualization_msgs.msg",
    "tf2_msgs.msg",
)
INSTALL_HINT = "install ROS 1 from Debian with: sudo bash .ci/install-ros.sh"


# ---------------------------------------------------------------------------------------------
# Is ROS there?
# ---------------------------------------------------------------------------------------------


def ros_missing() -> list[str]:
    """The ROS executables and Python modules that are missing (empty when ROS is usable)."""
    missing = [exe for exe in ROS_EXECUTABLES if shutil.which(exe) is None]
    missing += missing_modules(ROS_MODULES)
    return missing


def ros_available() -> bool:
    """Whether roscore, rosbag, roslaunch and the ROS Python modules are all there."""
    return not ros_missing()


def require_ros() -> None:
    """Skip the calling test when ROS is absent; fail instead when LINESLAM_REQUIRE_ROS=1."""
    require(ros_missing(), "ROS 1 not usable", INSTALL_HINT, "LINESLAM_REQUIRE_ROS")


# ---------------------------------------------------------------------------------------------
# Ports and the master
# ---------------------------------------------------------------------------------------------


class _TimeoutTransport(xmlrpc.client.Transport):
    """An XML-RPC transport with a socket timeout, so a hung master cannot hang the test."""

    def __init__(self, timeout: float) -> None:
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host: Any) -> Any:
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn


def master_proxy(uri: str, timeout: float = 2.0) -> xmlrpc.client.ServerProxy:
    """An XML-RPC proxy of the ROS master API at ``uri``."""
    return xmlrpc.client.ServerProxy(uri, transport=_TimeoutTransport(timeout))


def master_answers(uri: str) -> bool:
    """Whether a ROS master answers getSystemState at ``uri``."""
    try:
        code, _, _ = master_proxy(uri, timeout=1.0).getSystemState("/lineslam_test")
    except (OSError, xmlrpc.client.Error):
        return False
    return code == 1


@dataclass
class RosSession(ProcessSession):
    """One private ROS world: a roscore on a free loopback port and the processes started in it.

    Use as a context manager (or through the ``ros`` fixture); leaving it stops every process
    it started, newest first, and the master last.
    """

    port: int = 0
    env: dict[str, str] = field(default_factory=dict)
    master: RosProcess | None = None

    @property
    def master_uri(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    # -- lifecycle ----------------------------------------------------------------------------

    def __enter__(self) -> RosSession:
        self.start_master()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def open(self) -> None:
        self.start_master()

    def _make_env(self) -> dict[str, str]:
        home = self.workdir / "ros_home"
        logs = self.workdir / "ros_log"
        home.mkdir(parents=True, exist_ok=True)
        logs.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.update(
            ROS_MASTER_URI=self.master_uri,
            ROS_IP="127.0.0.1",
            ROS_HOSTNAME="127.0.0.1",
            ROS_HOME=str(home),
            ROS_LOG_DIR=str(logs),
            ROS_PACKAGE_PATH=os.pathsep.join(
                p for p in (str(ROS_PACKAGE_DIR), os.environ.get("ROS_PACKAGE_PATH", "")) if p
            ),
            PYTHONUNBUFFERED="1",
            LINESLAM_PYTHON=PYTHON,
        )
        return env

    def start_master(self, attempts: int = 3, timeout: float = 30.0) -> None:
        """Start ``roscore -p PORT`` on a free port and wait until the master answers.

        A port found free can be taken before roscore binds it, so a failed start is retried
        on a new port.
        """
        last_output = ""
        for _ in range(attempts):
            self.port = free_port()
            self.env = self._make_env()
            proc = self.start("roscore", ["roscore", "-p", str(self.port)])
            try:
                wait_until(
                    lambda p=proc: master_answers(self.master_uri) or not p.running(),
                    timeout,
                    what=f"roscore on port {self.port}",
                )
            except TimeoutError:
                pass
            if proc.running() and master_answers(self.master_uri):
                self.master = proc
                self.processes.remove(proc)
                return
            last_output = proc.tail()
            stop_process(proc.popen)
            self.processes.remove(proc)
        raise RuntimeError(f"roscore did not start in {attempts} attempts:\n{last_output}")

    def base_env(self) -> dict[str, str]:
        return dict(self.env)

    def stop_all(self) -> None:
        """Stop every process this session started, newest first, then the master."""
        super().stop_all()
        if self.master is not None:
            stop_process(self.master.popen)
            self.master = None

    # -- convenience --------------------------------------------------------------------------

    def node(self, args: Sequence[str] = (), name: str = "lineslam_node") -> RosProcess:
        """Start lineslam's ROS node (``python -m lineslam.ros.node``) with ROS remapping args."""
        return self.python(name, ["-m", "lineslam.ros.node", *args])

    def play(
        self, bag: Path, rate: float = 5.0, extra: Sequence[str] = (), name: str = "rosbag_play"
    ) -> RosProcess:
        """``rosbag play -q -r RATE BAG``: publish a recorded bag in this session."""
        return self.start(name, ["rosbag", "play", "-q", "-r", f"{rate:g}", *extra, str(bag)])

    def launch(
        self, args: Sequence[str], env: dict[str, str] | None = None, name: str = "roslaunch"
    ) -> RosProcess:
        """``roslaunch --wait lineslam_ros ekf_slam.launch ARGS`` on this session's master."""
        argv = ["roslaunch", "--wait", "lineslam_ros", "ekf_slam.launch", *args]
        return self.start(name, argv, env=env)

    def probe(self, topics: dict[str, str], name: str = "probe", full: bool = False) -> Probe:
        """Subscribe to ``topics`` ({topic: type}) in a probe process; read it with the Probe.

        ``full`` records every pose of each nav_msgs/Path message (see ``_summarize``).
        """
        return self.start_probe(Path(__file__).resolve(), topics, name, full, timeout=30.0)

    # -- master queries -----------------------------------------------------------------------

    def system_state(self) -> tuple[list[Any], list[Any], list[Any]]:
        """(publishers, subscribers, services) as the master reports them."""
        code, msg, state = master_proxy(self.master_uri).getSystemState("/lineslam_test")
        if code != 1:
            raise RuntimeError(f"getSystemState failed: {msg}")
        return state[0], state[1], state[2]

    def publishers(self, topic: str) -> list[str]:
        """Names of the nodes publishing ``topic``."""
        for name, nodes in self.system_state()[0]:
            if name == topic:
                return list(nodes)
        return []

    def subscribers(self, topic: str) -> list[str]:
        """Names of the nodes subscribed to ``topic``."""
        for name, nodes in self.system_state()[1]:
            if name == topic:
                return list(nodes)
        return []

    def nodes(self) -> set[str]:
        """Every node name known to the master."""
        names: set[str] = set()
        for group in self.system_state():
            for _, members in group:
                names.update(members)
        return names

    def wait_for_subscriber(self, topic: str, timeout: float = 30.0) -> None:
        wait_until(lambda: bool(self.subscribers(topic)), timeout, what=f"a subscriber of {topic}")

    def wait_for_publisher(self, topic: str, timeout: float = 30.0) -> None:
        wait_until(lambda: bool(self.publishers(topic)), timeout, what=f"a publisher of {topic}")


def ros_session(workdir: Path) -> contextlib.AbstractContextManager[RosSession]:
    """A RosSession with its master running; every process is stopped on exit."""
    return session_scope(RosSession(workdir=workdir))


ros = session_fixture("ros", require_ros, lambda workdir: RosSession(workdir=workdir))
"""A private ROS master for one test (skips or fails without ROS, see require_ros)."""


# ---------------------------------------------------------------------------------------------
# The probe process (runs with rospy; never imported by pytest)
# ---------------------------------------------------------------------------------------------


def _summarize(kind: str, msg: Any, full: bool = False) -> dict[str, Any]:
    """A JSON-able digest of one message: what the tests assert on.

    ``full`` adds every pose of a nav_msgs/Path (costly per message: for a one-off probe of a
    latched path, not for following a growing path at every step).
    """
    if kind == "geometry_msgs/PoseWithCovarianceStamped":
        p = msg.pose.pose
        cov = list(msg.pose.covariance)
        return {
            "stamp": msg.header.stamp.to_sec(),
            "frame": msg.header.frame_id,
            "pose": [p.position.x, p.position.y, yaw(p.orientation)],
            "cov_diag": [cov[0], cov[7], cov[35]],
        }
    if kind == "nav_msgs/Odometry":
        p = msg.pose.pose
        return {
            "stamp": msg.header.stamp.to_sec(),
            "frame": msg.header.frame_id,
            "child": msg.child_frame_id,
            "pose": [p.position.x, p.position.y, yaw(p.orientation)],
        }
    if kind == "nav_msgs/Path":
        last = msg.poses[-1].pose if msg.poses else None
        poses = (
            [[q.pose.position.x, q.pose.position.y, yaw(q.pose.orientation)] for q in msg.poses]
            if full
            else None
        )
        return {
            "poses": poses,
            "stamp": msg.header.stamp.to_sec(),
            "frame": msg.header.frame_id,
            "length": len(msg.poses),
            "last": None
            if last is None
            else [last.position.x, last.position.y, yaw(last.orientation)],
        }
    if kind == "visualization_msgs/MarkerArray":
        namespaces: dict[str, int] = {}
        points = 0
        for marker in msg.markers:
            namespaces[marker.ns] = namespaces.get(marker.ns, 0) + 1
            points += len(marker.points)
        return {"markers": len(msg.markers), "namespaces": namespaces, "points": points}
    if kind == "sensor_msgs/LaserScan":
        finite = sum(1 for r in msg.ranges if math.isfinite(r))
        return {
            "stamp": msg.header.stamp.to_sec(),
            "frame": msg.header.frame_id,
            "beams": len(msg.ranges),
            "finite": finite,
        }
    if kind == "tf2_msgs/TFMessage":
        return {
            "transforms": [
                {
                    "parent": t.header.frame_id,
                    "child": t.child_frame_id,
                    "stamp": t.header.stamp.to_sec(),
                    "pose": [
                        t.transform.translation.x,
                        t.transform.translation.y,
                        yaw(t.transform.rotation),
                    ],
                }
                for t in msg.transforms
            ]
        }
    if kind == "geometry_msgs/Twist":
        return {"linear": msg.linear.x, "angular": msg.angular.z}
    return {}


def _probe_main(argv: Sequence[str]) -> int:
    """Subscribe to TOPIC=TYPE pairs and append one JSON line per message to --out."""
    import rospy

    parser = argparse.ArgumentParser(prog="ros_harness probe")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--full", action="store_true", help="every pose of each Path")
    parser.add_argument("topics", nargs="+", help="topic=package/Type")
    args = parser.parse_args(rospy.myargv(list(argv))[0:])
    rospy.init_node("lineslam_test_probe", anonymous=True, disable_signals=False)
    out = args.out.open("a", buffering=1)

    for topic, msg_class, callback in probe_topics(
        args.topics, out, lambda kind, msg: _summarize(kind, msg, args.full)
    ):
        rospy.Subscriber(topic, msg_class, callback, queue_size=1000)
    probe_ready(out)
    rospy.spin()
    out.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "probe":
        return _probe_main(args[1:])
    sys.stderr.write("usage: ros_harness.py probe --out FILE topic=pkg/Type ...\n")
    return 2


if __name__ == "__main__":
    sys.exit(main())
