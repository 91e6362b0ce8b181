"""lineslam's ROS 2 node on a real DDS (Fast DDS), fed by the bag player.

* SENA (real scans and odometry), converted to a ROS 2 bag in tmp: the node's steps, final
  pose, covariance and whole path on /lineslam/* equal ``lineslam run`` on the same bag, to
  1e-6 (the node feeds the filter the identical record sequence, so equality is expected; a
  lost, reordered or misconverted message would show);
* the same bag rewritten with dropped, repeated, reordered and late messages and with empty and
  invalid scans: the node stays up, warns, and keeps publishing finite poses to the end.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import dataset
from tests.node_checks import (
    MAP,
    OUTPUTS,
    PATH,
    POSE,
    assert_final_pose_matches,
    assert_markers_flowed,
    run_offline,
    settle,
)
from tests.ros2.bags import bad_bag, convert_to_ros2
from tests.ros2.harness import (
    Ros2Session,
    require_ros2,
    ros2,  # noqa: F401  (pytest fixture)
)

pytestmark = pytest.mark.ros2

TOL = 1e-6


@pytest.fixture(scope="module")
def sena_ros2(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    require_ros2()
    bag = dataset(data_dir, "mrpt-sena/sena.bag")
    return convert_to_ros2(bag, tmp_path_factory.mktemp("bags") / "sena")


def play(session: Ros2Session, bag: Path, rate: float) -> tuple[float, float]:
    start = time.time()
    player = session.play(bag, rate=rate)
    code = player.wait(timeout=300)
    assert code == 0, player.tail()
    assert "no subscriber" not in player.output(), player.tail()
    return start, time.time()


def test_node_matches_lineslam_run_on_sena(ros2: Ros2Session, sena_ros2: Path) -> None:  # noqa: F811
    from lineslam.ros2.player import bag_laser_pose

    expected = run_offline(sena_ros2)  # what `lineslam run BAG` computes

    laser = bag_laser_pose(sena_ros2)
    assert laser[0] == pytest.approx(0.78, abs=0.01)  # SENA's laser sits ahead of the base
    node = ros2.node({"laser_pose": list(laser)})
    probe = ros2.probe(OUTPUTS)
    start, end = play(ros2, sena_ros2, rate=5.0)
    settle(probe, POSE, quiet=4.0, timeout=180.0, need_messages=True)
    assert node.running(), node.tail()

    poses = probe.messages(POSE)
    assert len(poses) == expected.steps
    final = poses[-1]
    assert_final_pose_matches(final, expected, TOL, TOL)
    cov = np.array(final["cov"]).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
    np.testing.assert_allclose(cov, expected.covariances[-1], rtol=1e-6, atol=1e-12)
    stamps = np.array([p["stamp"] for p in poses])
    np.testing.assert_allclose(stamps, expected.stamps, atol=1e-6)

    # The whole path, not only its end: latched, so a new subscriber gets it whole.
    path = ros2.probe({PATH: OUTPUTS[PATH]}, name="path_probe", full=True).wait_for(PATH)[-1]
    assert path["length"] == expected.steps
    got = np.array(path["poses"])
    np.testing.assert_allclose(got[:, :2], expected.poses[:, :2], atol=TOL)
    assert np.all(
        np.abs(np.remainder(got[:, 2] - expected.poses[:, 2] + np.pi, 2 * np.pi) - np.pi) < TOL
    )

    # Markers kept flowing during playback, not in one burst at the end. The map topic keeps
    # only its newest message (KEEP_LAST 1, latched, what rviz2 wants), so when one odometry
    # message completes several scans the reliable writer replaces maps a slow probe has not
    # acknowledged yet: 203 of 225 arrived on an idle machine, all 225 on a busy one.
    assert_markers_flowed(probe.messages(MAP), expected, start, end, during_share=0.3, share=0.6)


def test_node_survives_dropped_late_reordered_and_broken_messages(
    ros2: Ros2Session,  # noqa: F811
    sena_ros2: Path,
) -> None:
    bad = ros2.workdir / "bad"
    plan = bad_bag(sena_ros2, bad)
    assert plan["broken"] == 6 and plan["late"] == 1 and plan["reordered"] == 2

    node = ros2.node({"laser_pose": [0.78, 0.0, 0.0]})
    probe = ros2.probe(OUTPUTS)
    play(ros2, bad, rate=5.0)
    settle(probe, POSE, quiet=4.0, timeout=180.0, need_messages=True)

    assert node.running(), node.tail()
    log = node.output()
    assert "dropped a" in log and "out of order" in log, log[-3000:]
    assert "non-finite angle_increment" in log, log[-3000:]  # then rate-limited
    assert "skipped a" not in log, "the filter raised on a message:\n" + log[-3000:]
    poses = probe.messages(POSE)
    # one step per scan that got through: all sent, less the two invalid ones and at most two
    # that the odometry's reordering made late
    assert plan["scans_sent"] - 4 <= len(poses) <= plan["scans_sent"] - 2
    stamps = [p["stamp"] for p in poses]
    assert stamps == sorted(stamps)
    assert stamps[-1] == pytest.approx(plan["last_scan_stamp"], abs=1e-6)
    assert all(np.all(np.isfinite(p["pose"])) for p in poses)
    assert all(np.all(np.isfinite(p["cov"])) for p in poses)
    maps = probe.messages(MAP)
    assert maps and maps[-1]["namespaces"].get("ids", 0) > 0
