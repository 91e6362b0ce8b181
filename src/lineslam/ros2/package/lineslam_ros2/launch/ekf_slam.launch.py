"""lineslam on a full ROS 2 install: the lab's launch, with the lab's arguments.

    ros2 launch ekf_slam.launch.py                          # dataset3 (synthetic), rviz2
    ros2 launch ekf_slam.launch.py dataset2:=true frequency:=2.0
    ros2 launch ekf_slam.launch.py pause:=true              # start the bag paused
    ros2 launch ekf_slam.launch.py simulator:=true          # drive with the keyboard
    ros2 launch ekf_slam.launch.py bagfile:=false           # a live robot: /odom, /scan

Starts ``python -m lineslam.ros2.node`` (lineslam is a Python package, not an ament one, so
the nodes are processes of the Python that has lineslam: $LINESLAM_PYTHON, default python3),
``ros2 bag play`` for ROS 2 bags or lineslam's player for ROS 1 ones, the simulator and teleop,
and rviz2 with lineslam.rviz. Without a ROS 2 install, ``lineslam ros2`` does the same.
Not run by the tests (the registry has no ``launch`` wheel); they check its syntax only.
"""

from __future__ import annotations

import os
from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration

HERE = Path(__file__).resolve().parent
RVIZ = HERE.parent / "rviz" / "lineslam.rviz"
PYTHON = os.environ.get("LINESLAM_PYTHON", "python3")
DATA = Path(os.environ.get("LINESLAM_DATA", Path.cwd().parent / "shared" / "data"))
CACHE = Path(os.environ.get("LINESLAM_CACHE", Path.home() / ".cache" / "lineslam"))

ARGUMENTS = {
    "rviz": ("true", "start rviz2 with lineslam.rviz"),
    "bagfile": ("true", "play a recorded bag (ignored when simulator is true)"),
    "frequency": ("1.0", "bag play rate (1.0: real time)"),
    "pause": ("false", "start the bag paused"),
    "simulator": ("false", "lineslam's simulated world instead of a bag"),
    "dataset1": ("false", "real bag with a reference: Intel Research Lab"),
    "dataset2": ("false", "real bag without a reference: Mines ParisTech exp1"),
    "dataset3": ("true", "synthetic bag with ground truth (lineslam export-bag)"),
    "bag": ("", "any other bag (ROS 1 or ROS 2): overrides the dataset choice"),
    "config": ("", "a lineslam YAML config (empty: the defaults)"),
    "laser_pose": ("", "[x, y, theta] of the laser on the base (empty: from tf)"),
    "autodrive": ("false", "simulator drives its built-in route when /cmd_vel is silent"),
}


def _true(context: object, name: str) -> bool:
    return LaunchConfiguration(name).perform(context).lower() in ("true", "1", "yes")


def _setup(context: object) -> list[object]:
    arg = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    simulator = _true(context, "simulator")
    play = _true(context, "bagfile") and not simulator
    if arg("bag"):
        bag = arg("bag")
    elif _true(context, "dataset1"):
        bag = str(CACHE / "intel.bag")
    elif _true(context, "dataset2"):
        bag = str(DATA / "mines" / "exp1.bag")
    else:
        bag = str(CACHE / "sim.bag")
    profile = (
        "sim" if simulator or (play and not arg("bag") and bag.endswith("sim.bag")) else "rosbag"
    )
    params = ["-p", f"profile:={profile}", "-p", f"use_sim_time:={'true' if play else 'false'}"]
    if arg("config"):
        params += ["-p", f"config:={arg('config')}"]
    if arg("laser_pose"):
        params += ["-p", f"laser_pose:={arg('laser_pose')}"]
    actions: list[object] = [
        ExecuteProcess(
            cmd=[PYTHON, "-m", "lineslam.ros2.node", "--ros-args", *params],
            name="lineslam",
            output="screen",
        )
    ]
    if play:
        rate = arg("frequency")
        if bag.endswith(".bag"):  # ROS 1: ros2 bag cannot read it, lineslam's player can
            cmd = [PYTHON, "-m", "lineslam.ros2.player", bag, "--rate", rate, "--delay", "2"]
            cmd += ["--pause"] if _true(context, "pause") else []
        else:
            cmd = ["ros2", "bag", "play", bag, "--rate", rate, "--clock", "--delay", "2"]
            cmd += ["--start-paused"] if _true(context, "pause") else []
        actions.append(ExecuteProcess(cmd=cmd, name="player", output="screen"))
    if simulator:
        sim = [PYTHON, "-m", "lineslam.ros2.sim_node", "--ros-args"]
        sim += ["-p", f"autodrive:={arg('autodrive')}"]
        actions.append(ExecuteProcess(cmd=sim, name="simulator", output="screen"))
        actions.append(
            ExecuteProcess(
                cmd=[PYTHON, "-m", "lineslam.ros2.teleop"],
                name="teleop",
                output="screen",
                prefix="xterm -e" if os.environ.get("DISPLAY") else None,
            )
        )
    if _true(context, "rviz"):
        actions.append(ExecuteProcess(cmd=["rviz2", "-d", str(RVIZ)], name="rviz2"))
    return actions


def generate_launch_description() -> LaunchDescription:
    declared = [
        DeclareLaunchArgument(name, default_value=default, description=doc)
        for name, (default, doc) in ARGUMENTS.items()
    ]
    return LaunchDescription([*declared, OpaqueFunction(function=_setup)])
