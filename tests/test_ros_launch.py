"""``roslaunch lineslam_ros ekf_slam.launch`` headless (rviz:=false): each dataset, the simulator.

The launch file is found through ROS_PACKAGE_PATH (the harness points it at
src/lineslam/ros/package), exactly as a user's shell would. Datasets:

* dataset1 — Intel Research Lab (real, with a reference), converted from CARMEN to a bag;
* dataset2 — Mines ParisTech exp1.bag (real, no reference), straight from the shared data;
* dataset3 — the simulated world exported to a bag with ground truth on /lineslam/truth.

The converted and exported bags go to a per-session cache folder given by LINESLAM_CACHE, as a
user's ``~/.cache/lineslam`` would hold them. Each launch must bring up the node and rosbag
play, and the node must publish poses and a map with segments; stopping roslaunch must take
every node it started down with it.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from tests.conftest import dataset
from tests.ros_harness import (
    RosSession,
    require_ros,
    ros,  # noqa: F401  (pytest fixture)
    wait_until,
)

pytestmark = pytest.mark.ros

POSE = "/lineslam/pose"
MAP = "/lineslam/map"


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    """dataset1 and dataset3 bags, written the way ``lineslam export-bag`` writes them."""
    require_ros()
    from lineslam.sim.robot import SimConfig
    from lineslam.sim.source import SimulatedSource
    from lineslam.sources import SourceOptions, open_source, write_bag

    cache = tmp_path_factory.mktemp("lineslam-cache")
    intel = dataset(data_dir, "intel-lab/intel-raw.clf")
    with open_source(intel, SourceOptions(max_scans=120)) as source:
        write_bag(cache / "intel.bag", source)
    simulated = SimulatedSource(SimConfig(scans=True, observations=False, laps=1.0))
    write_bag(cache / "sim.bag", simulated, truth_topic="/lineslam/truth")
    return cache


def lineslam_nodes(session: RosSession) -> set[str]:
    return {n for n in session.nodes() if n in ("/lineslam", "/player", "/simulator", "/teleop")}


@pytest.mark.parametrize(
    ("dataset_arg", "min_poses"),
    [("dataset1", 8), ("dataset2", 20), ("dataset3", 20)],
)
def test_launch_plays_each_dataset_headless(
    ros: RosSession,  # noqa: F811
    data_dir: Path,
    cache_dir: Path,
    dataset_arg: str,
    min_poses: int,
) -> None:
    env = {"LINESLAM_DATA": str(data_dir), "LINESLAM_CACHE": str(cache_dir)}
    probe = ros.probe(
        {
            POSE: "geometry_msgs/PoseWithCovarianceStamped",
            MAP: "visualization_msgs/MarkerArray",
            "/lineslam/truth": "nav_msgs/Odometry",
        }
    )
    roslaunch = ros.launch(
        ["rviz:=false", f"{dataset_arg}:=true", "frequency:=10.0", "play_delay:=2.0"], env=env
    )
    try:
        poses = probe.wait_for(POSE, count=min_poses, timeout=90)
    except TimeoutError:
        pytest.fail(f"no poses from the launch:\n{roslaunch.tail(60)}")
    assert roslaunch.running(), roslaunch.tail(60)
    assert {"/lineslam", "/player"} <= lineslam_nodes(ros)
    assert "ERROR" not in roslaunch.output(), roslaunch.tail(60)
    stamps = [p["stamp"] for p in poses]
    assert stamps == sorted(stamps) and all(p["frame"] == "map" for p in poses)
    maps = probe.wait_for(MAP, count=min_poses, timeout=30)
    assert maps[-1]["namespaces"].get("segments") == 1 and maps[-1]["points"] > 0
    if dataset_arg == "dataset3":  # the synthetic bag brings its ground truth along
        assert probe.count("/lineslam/truth") > 0

    ros.stop(roslaunch)
    wait_until(lambda: not lineslam_nodes(ros), 20.0, what="the launched nodes to unregister")


def test_launch_simulator_is_driven_by_cmd_vel_and_mapped(ros: RosSession) -> None:  # noqa: F811
    """simulator:=true: the simulated world publishes scans, the node maps them, /cmd_vel drives.

    The keyboard teleop comes up too; with no terminal (as here) it must stay up idle.
    """
    probe = ros.probe(
        {
            "/scan": "sensor_msgs/LaserScan",
            POSE: "geometry_msgs/PoseWithCovarianceStamped",
            MAP: "visualization_msgs/MarkerArray",
            "/lineslam/truth": "nav_msgs/Odometry",
        }
    )
    roslaunch = ros.start(
        "roslaunch",
        [
            "roslaunch",
            "--wait",
            "lineslam_ros",
            "ekf_slam.launch",
            "rviz:=false",
            "simulator:=true",
        ],
    )
    try:
        probe.wait_for(MAP, count=10, timeout=90)
    except TimeoutError:
        pytest.fail(f"no map from the simulator launch:\n{roslaunch.tail(60)}")
    assert {"/lineslam", "/simulator", "/teleop"} <= lineslam_nodes(ros)
    assert "/player" not in lineslam_nodes(ros)
    scans = probe.messages("/scan")
    assert scans and scans[-1]["frame"] == "laser" and scans[-1]["finite"] > 100
    # standing still, the robot sees walls all around and maps them
    wait_until(
        lambda: probe.last(MAP)["namespaces"].get("ids", 0) >= 3,  # type: ignore[index]
        30.0,
        what="three mapped lines",
    )
    start = probe.last("/lineslam/truth")
    assert start is not None

    driver = ros.start(
        "cmd_vel",
        [
            "rostopic",
            "pub",
            "-r",
            "10",
            "/cmd_vel",
            "geometry_msgs/Twist",
            "{linear: {x: 0.3, y: 0.0, z: 0.0}, angular: {x: 0.0, y: 0.0, z: 0.1}}",
        ],
    )
    wait_until(
        lambda: probe.last("/lineslam/truth")["pose"][0] - start["pose"][0] > 0.3,  # type: ignore[index]
        30.0,
        what="the simulated robot to drive forward on /cmd_vel",
    )
    ros.stop(driver)
    count = probe.count(POSE)
    time.sleep(1.0)
    assert probe.count(POSE) > count, "the node stopped mapping"
    final = probe.last(POSE)
    assert final is not None and final["pose"][0] > start["pose"][0] + 0.2
    assert roslaunch.running() and "/teleop" in lineslam_nodes(ros)
    assert "no terminal on stdin" in roslaunch.output()

    ros.stop(roslaunch)
    wait_until(lambda: not lineslam_nodes(ros), 20.0, what="the launched nodes to unregister")
