"""The ROS test harness itself: a private master, a shared bag played through it, clean stops.

These guard the other ROS tests: if the harness leaked processes or talked to someone else's
master, every later failure would be a ghost.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import dataset
from tests.ros_harness import (
    RosSession,
    descendants,
    free_port,
    master_answers,
    ros,  # noqa: F401  (pytest fixture)
    ros_session,
    wait_until,
)

pytestmark = pytest.mark.ros


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def test_free_port_is_bindable_on_loopback() -> None:
    import socket

    port = free_port()
    assert 1024 < port < 65536
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))


def test_master_is_private_and_everything_stops(ros: RosSession) -> None:  # noqa: F811
    """The master answers on its own port only, and stop_all leaves no process group alive."""
    assert master_answers(ros.master_uri)
    assert ros.env["ROS_MASTER_URI"] == ros.master_uri
    assert ros.env["ROS_HOME"].startswith(str(ros.workdir))
    wait_until(lambda: "/rosout" in ros.nodes(), 20.0, what="rosout to register")
    sleeper = ros.start("sleeper", ["sleep", "600"])
    master = ros.master
    assert master is not None and sleeper.running()
    ros.stop_all()
    assert not sleeper.running() and not master.running()
    assert _group_gone(sleeper.pid) and _group_gone(master.pid)
    assert not master_answers(f"http://127.0.0.1:{ros.port}")


def test_stop_reaches_children_in_their_own_session(ros: RosSession) -> None:  # noqa: F811
    """Like roslaunch's nodes: a child that left the process group is still stopped by PID."""
    parent = ros.start("spawner", ["bash", "-c", "setsid sleep 600 & wait"])

    def child_left_the_group() -> bool:
        # The forked subshell is in the parent's group until it has exec'd setsid: wait for
        # the child to be in its own session (this raced once in CI).
        kids = descendants(parent.pid)
        try:
            return len(kids) == 1 and os.getpgid(next(iter(kids))) != parent.pid
        except ProcessLookupError:
            return False

    wait_until(child_left_the_group, 10.0, what="the child to start in its own session")
    (child,) = descendants(parent.pid)
    assert os.getpgid(child) != parent.pid
    ros.stop(parent)
    assert not parent.running()
    wait_until(lambda: not _alive(child), 10.0, what="the child to go")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def test_two_sessions_do_not_share_a_master(tmp_path: Path) -> None:
    from tests.ros_harness import require_ros

    require_ros()
    with ros_session(tmp_path / "a") as a, ros_session(tmp_path / "b") as b:
        assert a.port != b.port
        assert master_answers(a.master_uri) and master_answers(b.master_uri)
        a.probe({"/scan": "sensor_msgs/LaserScan"})
        wait_until(lambda: any("probe" in n for n in a.nodes()), 20.0, what="the probe in a")
        assert not any("probe" in n for n in b.nodes())


def test_shared_bag_plays_through_the_private_master(ros: RosSession, data_dir: Path) -> None:  # noqa: F811
    """rosbag play publishes the SENA bag's scans and odometry, and the probe receives them."""
    bag = dataset(data_dir, "mrpt-sena/sena.bag")
    probe = ros.probe({"/scan": "sensor_msgs/LaserScan", "/odom": "nav_msgs/Odometry"})
    player = ros.play(bag, rate=20.0, extra=["--duration", "10"])
    assert player.wait(timeout=60) == 0, player.tail()
    probe.wait_for("/scan", count=20, timeout=20)
    scans = probe.messages("/scan")
    odoms = probe.messages("/odom")
    assert all(s["beams"] == 361 and s["frame"] == "laser" for s in scans)
    assert odoms and all(o["frame"] == "odom" and o["child"] == "base_link" for o in odoms)
    stamps = [s["stamp"] for s in scans]
    assert stamps == sorted(stamps)
    # 10 s of a 59 s bag with 225 scans: about 38 scans, some may be lost at the start
    assert 20 <= len(scans) <= 45
