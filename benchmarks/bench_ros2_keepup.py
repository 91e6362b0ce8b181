"""Does the ROS 2 node keep up? Scans arriving vs processed per second, on a real DDS.

    .venv-ros2/bin/python benchmarks/bench_ros2_keepup.py [--rate 10] [--scans 0] [--bag BAG]

Plays Intel Research Lab (the CARMEN log converted to a bag in a temporary folder, or --bag)
into ``python -m lineslam.ros2.node`` at ``--rate``× real time through Fast DDS (loopback
discovery, a private domain), while a listener in a third process records when each
/lineslam/pose arrives. Reported, all measured in this run:

* arriving: scans published per second of playback (the player's wall time);
* processed: poses received per second between the first and the last pose;
* ratio processed / arriving (≥ 1: the node keeps up), the lag of the last pose after the
  player's last message, and whether every scan became a step.

Runs in .venv-ros2 (the ROS 2 wheels). Not a test: the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--scans", type=int, default=0, help="first N scans of Intel (0: all)")
    parser.add_argument("--bag", type=Path, default=None)
    parser.add_argument("--domain", type=int, default=77)
    args = parser.parse_args()

    from tests.proc_harness import stop_process

    from lineslam.jobs.export import default_data_dir
    from lineslam.ros2.player import bag_laser_pose
    from lineslam.sources import SourceOptions, open_source, write_bag

    work = Path(tempfile.mkdtemp(prefix="lineslam-keepup-"))
    bag = args.bag
    if bag is None:
        clf = default_data_dir() / "intel-lab" / "intel-raw.clf"
        bag = work / "intel.bag"
        options = SourceOptions(max_scans=args.scans or None)
        with open_source(clf, options) as source:
            write_bag(bag, source)
    env = dict(os.environ)
    env.update(
        ROS_DOMAIN_ID=str(args.domain),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_LOCALHOST_ONLY="1",
        PYTHONUNBUFFERED="1",
    )
    py = sys.executable
    laser = [float(v) for v in bag_laser_pose(bag)]
    out = work / "poses.jsonl"

    def start(name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = (work / f"{name}.log").open("wb")
        return subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )

    node = start(
        "node",
        [py, "-m", "lineslam.ros2.node", "--ros-args", "-p", f"laser_pose:={laser}",
         "-p", "exit_after_idle:=3.0"],
    )  # fmt: skip
    probe = start(
        "probe",
        [py, str(ROOT / "tests" / "ros2" / "harness.py"), "probe", "--out", str(out),
         "/lineslam/pose=geometry_msgs/PoseWithCovarianceStamped"],
    )  # fmt: skip
    try:
        time.sleep(3.0)
        t0 = time.time()
        player = subprocess.run(
            [py, "-m", "lineslam.ros2.player", str(bag), "--rate", f"{args.rate:g}"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        node.wait(timeout=600)
    finally:
        stop_process(node)
        stop_process(probe)
    node_log = (work / "node.log").read_text()
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    poses = [r for r in rows if r.get("topic") == "/lineslam/pose"]
    published = [line for line in player.stderr.splitlines() if "messages from" in line]
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        scans = [c for c in reader.connections if c.topic == "/scan"]
        stamps = [t for _, t, _ in reader.messages(connections=scans)]
    bag_seconds = (stamps[-1] - stamps[0]) * 1e-9
    arriving = len(stamps) / (bag_seconds / args.rate)
    received = np.array([p["received"] for p in poses])
    processed = (len(poses) - 1) / (received[-1] - received[0]) if len(poses) > 1 else 0.0
    # When each pose was due: the player's start (the wall time of its "messages from" log
    # line) plus its scan's bag time / rate. The lag is how long after that it arrived.
    start = float(published[0].split("]")[1].strip(" [")) if published else t0
    pose_stamps = np.array([p["stamp"] for p in poses])
    lags = received - (start + (pose_stamps - stamps[0] * 1e-9) / args.rate)
    summary = node_log.strip().splitlines()[-1] if node_log.strip() else ""
    print(f"bag: {bag} ({len(stamps)} scans over {bag_seconds:.1f} s), rate {args.rate:g}×")
    print(published[0] if published else "")
    print(
        "| scans | arriving [scans/s] | processed [scans/s] | ratio | lag median / p95 / max [s] |"
    )
    print("|---|---|---|---|---|")
    print(
        f"| {len(poses)} of {len(stamps)} | {arriving:.1f} | {processed:.1f} | "
        f"{processed / arriving:.2f} | {np.median(lags):.2f} / {np.percentile(lags, 95):.2f} / "
        f"{lags.max():.2f} |"
    )
    print(f"node: {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
