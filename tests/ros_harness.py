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
import importlib.util
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import xmlrpc.client
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
ROS_PACKAGE_DIR = REPO_ROOT / "src" / "lineslam" / "ros" / "package"
PYTHON = sys.executable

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
    for module in ROS_MODULES:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(module)
    return missing


def ros_available() -> bool:
    """Whether roscore, rosbag, roslaunch and the ROS Python modules are all there."""
    return not ros_missing()


def require_ros() -> None:
    """Skip the calling test when ROS is absent; fail instead when LINESLAM_REQUIRE_ROS=1."""
    import pytest

    missing = ros_missing()
    if not missing:
        return
    message = f"ROS 1 not usable, missing: {', '.join(missing)} ({INSTALL_HINT})"
    if os.environ.get("LINESLAM_REQUIRE_ROS") == "1":
        pytest.fail(f"LINESLAM_REQUIRE_ROS=1 but {message}")
    pytest.skip(message)


# ---------------------------------------------------------------------------------------------
# Ports and the master
# ---------------------------------------------------------------------------------------------


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on the loopback interface right now (the kernel picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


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


def wait_until(
    condition: Callable[[], bool], timeout: float, interval: float = 0.1, what: str = ""
) -> None:
    """Poll ``condition`` until it holds; raise TimeoutError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        if condition():
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what or condition}")
        time.sleep(interval)


# ---------------------------------------------------------------------------------------------
# Processes
# ---------------------------------------------------------------------------------------------


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _process_table() -> dict[int, tuple[int, int]]:
    """{pid: (parent pid, start time in clock ticks)} of every process, from /proc."""
    table: dict[int, tuple[int, int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()  # after "pid (comm) "
        if fields[0] in ("Z", "X"):  # exited, waiting to be reaped: nothing left to stop
            continue
        table[int(entry.name)] = (int(fields[1]), int(fields[19]))
    return table


def descendants(pid: int) -> dict[int, int]:
    """{pid: start time} of every process below ``pid`` (children, grandchildren, ...)."""
    table = _process_table()
    found: dict[int, int] = {}
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        for child, (ppid, started) in table.items():
            if ppid == parent and child not in found:
                found[child] = started
                frontier.append(child)
    return found


def _same_process_alive(pid: int, started: int) -> bool:
    """Whether ``pid`` still runs *and* is the process seen before (not a reused PID)."""
    entry = _process_table().get(pid)
    return entry is not None and entry[1] == started


def stop_process(
    proc: subprocess.Popen[bytes],
    timeouts: tuple[float, float, float] = (10.0, 5.0, 5.0),
) -> int | None:
    """Stop ``proc`` and everything it started, by PID; return its exit code.

    SIGINT first (what Ctrl-C sends: roscore and roslaunch then shut their children down
    cleanly), then SIGTERM, then SIGKILL, each followed by a wait, sent to the process group
    that ``start`` created with ``start_new_session`` (its id is the process's PID). roslaunch
    puts each node in a session of its own, outside that group, so the PIDs of all descendants
    are noted before the first signal, and any that outlive their parent are stopped the same
    way, each by its PID (checked against its start time, so a reused PID is left alone).
    """
    pgid = proc.pid
    below = descendants(proc.pid)
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts, strict=True):
        if proc.poll() is not None and not _group_alive(pgid):
            break
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc.poll() is not None and not _group_alive(pgid):
                break
            time.sleep(0.05)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=1.0)
    below.update(
        {pid: started for pid, started in descendants(proc.pid).items() if pid not in below}
    )
    for sig, timeout in zip((signal.SIGTERM, signal.SIGKILL), timeouts[1:], strict=True):
        alive = [pid for pid, started in below.items() if _same_process_alive(pid, started)]
        if not alive:
            break
        for pid in alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(
            _same_process_alive(pid, below[pid]) for pid in alive
        ):
            time.sleep(0.05)
    return proc.returncode


@dataclass
class RosProcess:
    """A process the test started: its Popen, its name and the file its output goes to."""

    name: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def running(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        """Everything the process wrote so far (stdout and stderr together)."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

    def wait(self, timeout: float) -> int:
        """Wait for the process to end by itself; raise TimeoutError with its output tail."""
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired as err:
            raise TimeoutError(
                f"{self.name} still running after {timeout:.0f} s:\n{self.tail()}"
            ) from err


@dataclass
class RosSession:
    """One private ROS world: a roscore on a free loopback port and the processes started in it.

    Use as a context manager (or through the ``ros`` fixture); leaving it stops every process
    it started, newest first, and the master last.
    """

    workdir: Path
    port: int = 0
    env: dict[str, str] = field(default_factory=dict)
    processes: list[RosProcess] = field(default_factory=list)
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

    def start(
        self,
        name: str,
        argv: Sequence[str],
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
    ) -> RosProcess:
        """Start ``argv`` in its own process group with the session's ROS environment.

        Output goes to ``workdir/<name>.log``; stdin is /dev/null (as in CI, no TTY).
        """
        log_path = self.workdir / f"{name}.log"
        index = 1
        while log_path.exists():
            index += 1
            log_path = self.workdir / f"{name}-{index}.log"
        full_env = dict(self.env)
        if env:
            full_env.update(env)
        with log_path.open("wb") as log:
            popen = subprocess.Popen(
                list(argv),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=full_env,
                cwd=str(cwd or self.workdir),
                start_new_session=True,
            )
        process = RosProcess(name=name, argv=list(argv), popen=popen, log_path=log_path)
        self.processes.append(process)
        return process

    def stop(self, process: RosProcess) -> int | None:
        """Stop one process started by this session (and its process group)."""
        code = stop_process(process.popen)
        if process in self.processes:
            self.processes.remove(process)
        return code

    def stop_all(self) -> None:
        """Stop every process this session started, newest first, then the master."""
        while self.processes:
            self.stop(self.processes[-1])
        if self.master is not None:
            stop_process(self.master.popen)
            self.master = None

    # -- convenience --------------------------------------------------------------------------

    def python(
        self, name: str, args: Sequence[str], env: dict[str, str] | None = None
    ) -> RosProcess:
        """Start the venv's Python (the one running the tests) with ``args``."""
        return self.start(name, [PYTHON, *args], env=env)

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
        out = self.workdir / f"{name}.jsonl"
        spec = [f"{topic}={kind}" for topic, kind in topics.items()]
        flags = ["--full"] if full else []
        script = str(Path(__file__).resolve())
        proc = self.python(name, [script, "probe", "--out", str(out), *flags, *spec])
        probe = Probe(process=proc, path=out)
        wait_until(
            lambda: probe.ready() or not proc.running(), 30.0, what=f"probe {name} to subscribe"
        )
        if not proc.running():
            raise RuntimeError(f"probe {name} died:\n{proc.tail()}")
        return probe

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


@dataclass
class Probe:
    """The reading side of a probe process: the messages it has written so far.

    Reads the JSON-lines file incrementally (only what was appended since the last look), so
    polling it often stays cheap while a bag plays.
    """

    process: RosProcess
    path: Path
    _rows: list[dict[str, Any]] = field(default_factory=list)
    _offset: int = 0

    def ready(self) -> bool:
        return any(row.get("event") == "ready" for row in self.rows())

    def rows(self) -> list[dict[str, Any]]:
        """Every row written so far (messages and events)."""
        try:
            with self.path.open("rb") as handle:
                handle.seek(self._offset)
                chunk = handle.read()
        except FileNotFoundError:
            return self._rows
        end = chunk.rfind(b"\n")
        if end >= 0:  # a line without its newline is still being written: leave it
            for line in chunk[: end + 1].splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    self._rows.append(json.loads(line))
            self._offset += end + 1
        return self._rows

    def messages(self, topic: str) -> list[dict[str, Any]]:
        """Summaries of the messages received on ``topic``, oldest first."""
        return [row for row in self.rows() if row.get("topic") == topic]

    def count(self, topic: str) -> int:
        return len(self.messages(topic))

    def last(self, topic: str) -> dict[str, Any] | None:
        rows = self.messages(topic)
        return rows[-1] if rows else None

    def wait_for(self, topic: str, count: int = 1, timeout: float = 60.0) -> list[dict[str, Any]]:
        """Wait until ``count`` messages arrived on ``topic``; return them all."""
        wait_until(
            lambda: self.count(topic) >= count,
            timeout,
            what=f"{count} message(s) on {topic} (got {self.count(topic)})",
        )
        return self.messages(topic)


@contextlib.contextmanager
def ros_session(workdir: Path) -> Iterator[RosSession]:
    """A RosSession with its master running; every process is stopped on exit."""
    workdir.mkdir(parents=True, exist_ok=True)
    session = RosSession(workdir=workdir)
    try:
        session.start_master()
        yield session
    finally:
        session.stop_all()


def _fixture() -> Any:
    import pytest

    @pytest.fixture
    def ros(tmp_path: Path) -> Iterator[RosSession]:
        """A private ROS master for one test (skips or fails without ROS, see require_ros)."""
        require_ros()
        with ros_session(tmp_path / "ros") as session:
            yield session

    return ros


ros = _fixture()


# ---------------------------------------------------------------------------------------------
# The probe process (runs with rospy; never imported by pytest)
# ---------------------------------------------------------------------------------------------


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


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
            "pose": [p.position.x, p.position.y, _yaw(p.orientation)],
            "cov_diag": [cov[0], cov[7], cov[35]],
        }
    if kind == "nav_msgs/Odometry":
        p = msg.pose.pose
        return {
            "stamp": msg.header.stamp.to_sec(),
            "frame": msg.header.frame_id,
            "child": msg.child_frame_id,
            "pose": [p.position.x, p.position.y, _yaw(p.orientation)],
        }
    if kind == "nav_msgs/Path":
        last = msg.poses[-1].pose if msg.poses else None
        poses = (
            [[q.pose.position.x, q.pose.position.y, _yaw(q.pose.orientation)] for q in msg.poses]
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
            else [last.position.x, last.position.y, _yaw(last.orientation)],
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
                        _yaw(t.transform.rotation),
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
    import importlib

    import rospy

    parser = argparse.ArgumentParser(prog="ros_harness probe")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--full", action="store_true", help="every pose of each Path")
    parser.add_argument("topics", nargs="+", help="topic=package/Type")
    args = parser.parse_args(rospy.myargv(list(argv))[0:])
    rospy.init_node("lineslam_test_probe", anonymous=True, disable_signals=False)
    out = args.out.open("a", buffering=1)

    def writer(topic: str, kind: str) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            row = {"topic": topic, "received": time.time(), **_summarize(kind, msg, args.full)}
            out.write(json.dumps(row) + "\n")

        return callback

    for spec in args.topics:
        topic, kind = spec.split("=", 1)
        package, name = kind.split("/", 1)
        msg_class = getattr(importlib.import_module(f"{package}.msg"), name)
        rospy.Subscriber(topic, msg_class, writer(topic, kind), queue_size=1000)
    out.write(json.dumps({"event": "ready", "received": time.time()}) + "\n")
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
