"""``lineslam ros2`` headless on a real DDS: a bag, the lab's dataset3, the simulator.

Each run is its own process group in its own DDS domain (loopback discovery only); a listener
in another process (the probe) must receive poses and a map with segments from the node, and
stopping the command by its PID must take every child down with it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import dataset
from tests.proc_harness import wait_until
from tests.ros2.harness import (
    PYTHON,
    Ros2Session,
    descendants_alive,
    ros2,  # noqa: F401  (pytest fixture)
)

pytestmark = pytest.mark.ros2

POSE = "/lineslam/pose"
MAP = "/lineslam/map"
TRUTH = "/lineslam/truth"
LISTEN = {
    POSE: "geometry_msgs/PoseWithCovarianceStamped",
    MAP: "visualization_msgs/MarkerArray",
}


def lineslam_ros2(session: Ros2Session, *args: str, env: dict[str, str] | None = None) -> object:
    return session.start("lineslam_ros2", [PYTHON, "-m", "lineslam.cli", "ros2", *args], env=env)


def stop_and_check(session: Ros2Session, process: object) -> None:
    children = descendants_alive(process)  # type: ignore[arg-type]
    assert children, "lineslam ros2 started no child processes"
    session.stop(process)  # type: ignore[arg-type]
    time.sleep(0.5)
    assert not any(alive() for alive in children), "a child outlived `lineslam ros2`"


def test_bag_at_rate_4_reaches_a_listener(ros2: Ros2Session, data_dir: Path) -> None:  # noqa: F811
    bag = dataset(data_dir, "mrpt-sena/sena.bag")  # a ROS 1 bag, played into ROS 2
    probe = ros2.probe(LISTEN)
    run = lineslam_ros2(ros2, "--bag", str(bag), "--rate", "4")
    try:
        poses = probe.wait_for(POSE, count=30, timeout=120)
        maps = probe.wait_for(MAP, count=30, timeout=60)
        assert run.running(), run.tail()
        stamps = [p["stamp"] for p in poses]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert all(p["frame"] == "map" and np.all(np.isfinite(p["pose"])) for p in poses)
        assert maps[-1]["namespaces"].get("segments") == 1
        assert maps[-1]["namespaces"].get("ids", 0) > 0
    finally:
        stop_and_check(ros2, run)


def test_dataset3_runs_headless(ros2: Ros2Session, tmp_path: Path) -> None:  # noqa: F811
    env = {"LINESLAM_CACHE": str(tmp_path / "cache")}
    probe = ros2.probe(LISTEN)
    run = lineslam_ros2(ros2, "--dataset3", "--rate", "10", env=env)
    try:
        poses = probe.wait_for(POSE, count=20, timeout=180)
        maps = probe.wait_for(MAP, count=20, timeout=60)
        assert (tmp_path / "cache" / "sim.bag").is_file()  # exported on first use
        assert run.running(), run.tail()
        assert "profile sim" in run.output()
        assert all(np.all(np.isfinite(p["pose"])) for p in poses)
        assert maps[-1]["namespaces"].get("ids", 0) > 0
    finally:
        stop_and_check(ros2, run)


def test_simulator_driven_by_cmd_vel_maps(ros2: Ros2Session) -> None:  # noqa: F811
    probe = ros2.probe({**LISTEN, TRUTH: "nav_msgs/Odometry"})
    run = lineslam_ros2(ros2, "--simulator")
    script = str(Path(__file__).with_name("harness.py"))
    try:
        truth = probe.wait_for(TRUTH, count=5, timeout=120)
        start = np.array(truth[-1]["pose"])
        ros2.python("driver", [script, "drive", "--v", "0.4", "--omega", "0.25"])

        def travelled() -> float:
            return float(np.hypot(*(np.array(probe.messages(TRUTH)[-1]["pose"][:2]) - start[:2])))

        wait_until(lambda: travelled() > 1.5, 120, what="the robot to follow /cmd_vel")
        poses = probe.wait_for(POSE, count=10, timeout=60)
        maps = probe.wait_for(MAP, count=10, timeout=60)
        assert run.running(), run.tail()
        final = np.array(poses[-1]["pose"])
        truth_now = min(probe.messages(TRUTH), key=lambda t: abs(t["stamp"] - poses[-1]["stamp"]))
        assert np.hypot(*(final[:2] - np.array(truth_now["pose"][:2]))) < 0.5
        assert maps[-1]["namespaces"].get("ids", 0) >= 3
    finally:
        stop_and_check(ros2, run)
