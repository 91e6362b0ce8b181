"""The engine of lineslam's ROS nodes, shared by ROS 1 and ROS 2: messages in, steps out.

A node's subscription callbacks hand each message to :meth:`NodeCore.push` (any thread); the
node's worker thread alone calls :meth:`NodeCore.next_batch`, :meth:`NodeCore.handle` and
:meth:`NodeCore.flush`, so the filter needs no locks and processes records in exactly the
order the merger releases them. :class:`OutputPublisher` turns each step into the pose, path,
map and map→odom messages and hands them to the node's publishers.

No ROS import: the node passes its stamp conversions, its laser-pose lookup, its logger and
its message classes (through a :class:`~lineslam.ros_common.messages.MessageBuilder`).
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from lineslam.config import Config
from lineslam.jobs.runner import slam_for
from lineslam.records import FloatArray, Record
from lineslam.ros_common import messages
from lineslam.ros_common.merge import DropCounts, RateLimiter, Released, TimeOrderedMerger
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import StepOutput

ODOM = "odom"
SCAN = "scan"


class NodeLog(Protocol):
    """The three log levels a node needs (rospy's and rclpy's loggers, adapted)."""

    def info(self, text: str) -> None: ...

    def warning(self, text: str) -> None: ...

    def error(self, text: str) -> None: ...


@dataclass(frozen=True)
class Stamps:
    """How one ROS version's header stamps convert to and from float seconds."""

    to_seconds: Callable[[Any], float]
    from_seconds: Callable[[float], Any]


@dataclass(frozen=True)
class CoreSettings:
    """The node parameters the engine uses."""

    max_wait: float = 0.5  # s (wall) a message waits for the other stream
    idle_flush: float = 1.0  # s without messages: process scans still waiting for odometry
    laser_frame: str = ""  # "": the frame_id of each scan


class NodeCore:
    """Merger, filter, drop and error accounting of one running node."""

    def __init__(
        self,
        config: Config,
        settings: CoreSettings,
        stamps: Stamps,
        laser_pose: Callable[[str], FloatArray],
        log: NodeLog,
    ) -> None:
        self.config = config
        self.settings = settings
        self.stamps = stamps
        self.laser_pose = laser_pose
        self.log = log
        # A node gets raw scans, so "auto" means lines extracted from scans, as for a bag.
        # Every step is collected: one odometry message can complete several waiting scans.
        self._outputs: list[StepOutput] = []
        self.slam: Slam = slam_for(config, "rosbag", on_step=self._outputs.append)
        self._max_valid_range = config.source.max_valid_range_m
        self._lock = threading.Condition()
        self._merger: TimeOrderedMerger[Any] = TimeOrderedMerger(
            streams=(ODOM, SCAN), max_wait=settings.max_wait
        )
        self._drop_warning = RateLimiter(period=5.0)
        self._error_warning = RateLimiter(period=5.0)
        self._invalid_warning = RateLimiter(period=5.0)
        # The header stamp of each scan by its float stamp: outputs carry the scan's exact ROS
        # time, since a float cannot hold a wall-clock stamp to the nanosecond and tf lookups
        # at a scan's time fail when the map→odom stamp is even 1 ns earlier.
        self._scan_stamps: dict[float, Any] = {}
        self._scan_stamp_order: deque[float] = deque()
        self.steps = 0
        self.errors = 0
        self.invalid = 0
        self.scans_in = 0
        self._last_arrival = time.monotonic()
        self._flushed = True

    @property
    def drops(self) -> DropCounts:
        """Messages dropped so far, by reason."""
        return self._merger.drops

    # -- callbacks (any thread): only queue ----------------------------------------------------

    def push(self, stream: str, msg: Any) -> str | None:
        """Queue one message; returns why it was dropped, or None. Warns, rate-limited."""
        stamp = self.stamps.to_seconds(msg.header.stamp)
        with self._lock:
            reason = self._merger.push(stream, stamp, msg)
            self._last_arrival = time.monotonic()
            self._flushed = False
            if stream == SCAN:
                self.scans_in += 1
            self._lock.notify()
        if reason is not None and self._drop_warning.ready():
            drops = self._merger.drops
            self.log.warning(
                f"lineslam: dropped a {stream} message stamped {stamp:.6f} "
                f"({reason.replace('_', ' ')}; newest processed "
                f"{self._merger.released_until:.6f}). Dropped so far: {drops.late} late, "
                f"{drops.out_of_order} out of order, {drops.bad_stamp} bad stamps"
            )
        return reason

    # -- the worker thread ------------------------------------------------------------------

    def next_batch(self, timeout: float = 0.05) -> tuple[list[Released[Any]], bool]:
        """Wait up to ``timeout`` s; the messages now released, and whether to flush.

        When no message has arrived for ``idle_flush`` seconds (a bag ended, a sensor stopped),
        the filter should be flushed: a scan still waiting for the odometry after it is then
        processed with the newest odometry, as ``lineslam run`` does at the end of a file.
        """
        with self._lock:
            self._lock.wait(timeout=timeout)
            ready = self._merger.pop_ready()
            idle = (
                not self._flushed
                and self._merger.pending() == 0
                and time.monotonic() - self._last_arrival > self.settings.idle_flush
            )
            if idle:
                self._flushed = True
        return ready, idle

    def idle_seconds(self) -> float:
        """Seconds since the last message once everything was processed and flushed, else 0."""
        with self._lock:
            if not self._flushed or self._merger.pending() or self.scans_in == 0:
                return 0.0
            return time.monotonic() - self._last_arrival

    def _take_outputs(self) -> list[StepOutput]:
        outputs = list(self._outputs)
        self._outputs.clear()
        self.steps += len(outputs)
        return outputs

    def handle(self, released: Released[Any]) -> list[StepOutput]:
        """Convert one released message and feed it to the filter; the steps it completed.

        Any error while converting or filtering one message is logged (rate-limited, with the
        traceback) and the message skipped: one bad message must not stop a robot's mapping.
        """
        try:
            record = self.record(released)
        except messages.InvalidMessage as err:
            self.invalid += 1
            if self._invalid_warning.ready():
                self.log.warning(
                    f"lineslam: dropped an invalid message: {err} ({self.invalid} so far)"
                )
            return []
        try:
            self.slam.process(record)
        except Exception:  # keep the node alive; the message is skipped and reported
            self.errors += 1
            if self._error_warning.ready():
                self.log.error(
                    f"lineslam: skipped a {released.stream} message stamped "
                    f"{released.stamp:.6f} ({self.errors} errors so far):\n"
                    f"{traceback.format_exc()}"
                )
        return self._take_outputs()

    def flush(self) -> list[StepOutput]:
        """Run the filter on observations still waiting for odometry; the steps made."""
        try:
            self.slam.flush()
        except Exception:  # keep the node alive, as in handle()
            self.errors += 1
            self.log.error(f"lineslam: flushing the filter failed:\n{traceback.format_exc()}")
        return self._take_outputs()

    def record(self, released: Released[Any]) -> Record:
        """The lineslam record of one released message."""
        msg = released.item
        if released.stream == ODOM:
            return messages.odometry_record(msg, released.stamp)
        frame = self.settings.laser_frame or str(msg.header.frame_id)
        scan = messages.scan_record(
            msg, released.stamp, self.laser_pose(frame), self._max_valid_range
        )
        self._remember_stamp(scan.stamp, msg.header.stamp)
        return scan

    def _remember_stamp(self, stamp: float, ros_stamp: Any, keep: int = 512) -> None:
        self._scan_stamps[stamp] = ros_stamp
        self._scan_stamp_order.append(stamp)
        while len(self._scan_stamp_order) > keep:
            self._scan_stamps.pop(self._scan_stamp_order.popleft(), None)

    def ros_stamp(self, stamp: float) -> Any:
        """The exact ROS time of the scan stamped ``stamp`` (rounded from the float if unknown)."""
        known = self._scan_stamps.get(stamp)
        return known if known is not None else self.stamps.from_seconds(stamp)


@dataclass(frozen=True)
class Sinks:
    """Where the node's outputs go: its publishers' ``publish`` (tf: None when unavailable)."""

    pose: Callable[[Any], None]
    path: Callable[[Any], None]
    map: Callable[[Any], None]
    tf: Callable[[Any], None] | None = None


@dataclass(frozen=True)
class Frames:
    map: str = "map"
    odom: str = "odom"


class OutputPublisher:
    """Pose, path, map markers and map→odom for each filter step, built and handed on."""

    def __init__(
        self,
        build: messages.MessageBuilder,
        stamps: Stamps,
        sinks: Sinks,
        frames: Frames,
        path_max: int = 0,
        transform_tolerance: float = 0.1,
    ) -> None:
        self.build = build
        self.stamps = stamps
        self.sinks = sinks
        self.frames = frames
        self.transform_tolerance = transform_tolerance
        self._path: deque[Any] = deque(maxlen=path_max or None)
        self._tf_lock = threading.Lock()
        self._map_to_odom: FloatArray | None = None
        self._tf_sent = -math.inf  # newest map→odom stamp sent: tf wants them increasing

    def publish(self, output: StepOutput, stamp: Any, map_to_odom: FloatArray | None) -> None:
        """Publish one step; ``stamp`` is the scan's exact ROS time (see NodeCore.ros_stamp)."""
        build = self.build
        hdr = build.header(stamp, self.frames.map)
        pose = np.asarray(output.pose, dtype=float)
        self.sinks.pose(build.pose_with_covariance(pose, output.pose_covariance, hdr))

        self._path.append(build.pose_stamped(pose, hdr))
        self.sinks.path(build.path_msg(self._path, hdr))

        observed = None
        if output.observations is not None and len(output.observations):
            observed = messages.world_segments(pose, output.observations.endpoints)
        self.sinks.map(build.map_markers(output.map, hdr, observed_segments=observed))

        if map_to_odom is not None and np.all(np.isfinite(map_to_odom)):
            with self._tf_lock:
                self._map_to_odom = np.array(map_to_odom, dtype=float)
            # Dated ahead of the scan, so that tf users asking for "now" (rviz, planners)
            # find map→odom until the next step publishes it again, as amcl and gmapping do.
            self._send_tf(self.stamps.to_seconds(stamp) + self.transform_tolerance)

    def republish_tf(self, now: float) -> None:
        """Send the newest map→odom again, dated ``now`` + tolerance (a timer calls this).

        Why: a filter step ends some time after its scan arrived, so between steps (and for as
        long as the filter lags behind the sensor) the scans and odometry arriving are newer
        than the last map→odom, and a display of the scan in the map frame (rviz's LaserScan
        with its tf message filter) would wait for a transform that comes too late and drop
        the scan. Republishing the latest estimate at the current time, as slam_gmapping does,
        keeps map→odom ahead of the data; it changes only at steps, so nothing is invented.
        """
        self._send_tf(now + self.transform_tolerance)

    def _send_tf(self, stamp: float) -> None:
        with self._tf_lock:
            map_to_odom = self._map_to_odom
            if self.sinks.tf is None or map_to_odom is None or stamp <= self._tf_sent:
                return
            self._tf_sent = stamp
        hdr = self.build.header(self.stamps.from_seconds(stamp), self.frames.map)
        self.sinks.tf(self.build.transform_msg(map_to_odom, hdr, self.frames.odom))
