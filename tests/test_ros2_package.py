"""The ROS 2 launch file and rviz2 config, for a full ROS 2 install: syntax and contents only.

The registry has no wheel of ``launch`` or rviz2, so neither can run here; what can be checked
is that the launch file compiles and declares the lab's arguments, and that the rviz2 config
parses and shows lineslam's topics in the map frame.
"""

from __future__ import annotations

import ast

import yaml

from lineslam.ros2 import PACKAGE_DIR

LAB_ARGUMENTS = {"rviz", "bagfile", "frequency", "pause", "simulator", "dataset1", "dataset2"}


def test_launch_file_compiles_and_declares_the_lab_arguments() -> None:
    path = PACKAGE_DIR / "launch" / "ekf_slam.launch.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    compile(tree, str(path), "exec")
    functions = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in functions
    arguments = next(
        n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Assign) and any(getattr(t, "id", "") == "ARGUMENTS" for t in n.targets)
    )
    assert isinstance(arguments, ast.Dict)
    names = {k.value for k in arguments.keys if isinstance(k, ast.Constant)}
    assert LAB_ARGUMENTS | {"dataset3", "bag"} <= names


def test_rviz2_config_shows_map_path_pose_scan_and_tf_in_the_map_frame() -> None:
    config = yaml.safe_load((PACKAGE_DIR / "rviz" / "lineslam.rviz").read_text())
    manager = config["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "map"
    displays = {d["Class"]: d for d in manager["Displays"]}
    topics = {
        d["Topic"]["Value"]: d["Class"].split("/")[-1] for d in manager["Displays"] if "Topic" in d
    }
    assert topics["/lineslam/map"] == "MarkerArray"
    assert topics["/lineslam/path"] == "Path"
    assert topics["/lineslam/pose"] == "PoseWithCovariance"
    assert topics["/scan"] == "LaserScan"
    assert "rviz_default_plugins/TF" in displays
    scan = displays["rviz_default_plugins/LaserScan"]
    assert scan["Topic"]["Reliability Policy"] == "Best Effort"  # the node's sensor-data QoS
    assert all(
        d["Class"].startswith(("rviz_default_plugins/", "rviz_common/"))
        for d in manager["Displays"]
    )
