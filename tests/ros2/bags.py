"""ROS 2 bags for the tests, written into tmp with rosbags (no binaries committed)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

SCAN = "sensor_msgs/msg/LaserScan"


def convert_to_ros2(bag: Path, out: Path) -> Path:
    """A ROS 1 bag converted to a ROS 2 (sqlite3) bag by ``rosbags-convert``."""
    tool = Path(sys.executable).with_name("rosbags-convert")
    subprocess.run(
        [str(tool), "--src", str(bag), "--dst", str(out)], check=True, capture_output=True
    )
    return out


def _stamp(msg: Any) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def _with_ranges(msg: Any, ranges: np.ndarray, **fields: Any) -> Any:
    return dataclasses.replace(
        msg, ranges=ranges.astype(np.float32), intensities=np.zeros(0, np.float32), **fields
    )


def bad_bag(source: Path, out: Path) -> dict[str, Any]:
    """Rewrite a ROS 2 bag with every kind of trouble a robot's topics have.

    Bag time (the playback order) is what differs from the header stamps for the out-of-order
    and late messages. Returns what was done, for the checks.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.LATEST)
    with AnyReader([source], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic in ("/scan", "/odom")]
        messages = [
            (c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
            for c, t, raw in reader.messages(connections=conns)
        ]
    scans = [i for i, m in enumerate(messages) if m[0] == "/scan"]
    odoms = [i for i, m in enumerate(messages) if m[0] == "/odom"]
    drop = set(scans[10::7]) | set(odoms[12::5])
    broken = {
        scans[20]: "inf",
        scans[30]: "nan",
        scans[40]: "below_min",
        scans[50]: "none",
        scans[60]: "nan_increment",
        scans[65]: "inverted_limits",
    }
    swap = {odoms[60]: odoms[61], odoms[61]: odoms[60]}
    late_source, late_at, repeat_at = scans[55], scans[70], odoms[80]
    plan: dict[str, Any] = {"dropped": len(drop), "broken": 0, "late": 0, "reordered": 0}
    plan["repeated"] = 0

    with Writer(out, version=9) as writer:
        connections = {
            topic: writer.add_connection(topic, msgtype, typestore=store)
            for topic, msgtype in {(m[0], m[1]) for m in messages}
        }

        def put(topic: str, msgtype: str, t: int, msg: Any) -> None:
            writer.write(connections[topic], t, store.serialize_cdr(msg, msgtype))

        for i, (topic, msgtype, t, msg) in enumerate(messages):
            if i in drop:
                continue
            if i in swap:  # odometry k+1 is sent before odometry k
                topic, msgtype, _, msg = messages[swap[i]]
                plan["reordered"] += 1
            if i in broken:
                n = len(msg.ranges)
                kind = broken[i]
                if kind == "inf":
                    msg = _with_ranges(msg, np.full(n, np.inf))
                elif kind == "nan":
                    msg = _with_ranges(msg, np.full(n, np.nan))
                elif kind == "below_min":
                    msg = _with_ranges(msg, np.full(n, 0.5 * msg.range_min))
                elif kind == "none":
                    msg = _with_ranges(msg, np.zeros(0))
                elif kind == "nan_increment":
                    msg = dataclasses.replace(msg, angle_increment=math.nan)
                else:
                    msg = dataclasses.replace(msg, range_min=msg.range_max, range_max=0.0)
                plan["broken"] += 1
            put(topic, msgtype, t, msg)
            if i == late_at:  # an old scan, delivered long after its time
                put("/scan", SCAN, t + 1000, messages[late_source][3])
                plan["late"] += 1
            if i == repeat_at:  # the same odometry twice
                put(topic, msgtype, t + 1000, msg)
                plan["repeated"] += 1
    kept = [i for i in scans if i not in drop]
    plan["scans_sent"] = len(kept)
    plan["last_scan_stamp"] = max(_stamp(messages[i][3]) for i in kept)
    return plan
