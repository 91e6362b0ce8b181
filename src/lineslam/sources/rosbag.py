"""ROS 1 bags (``.bag``) and ROS 2 bags (``.db3``, ``.mcap``, or a folder with metadata.yaml).

Read through :class:`rosbags.highlevel.AnyReader`, which deserializes with the message
definitions embedded in the bag (ROS 1 bags always embed them; ROS 2 bags without them fall
back to the latest ROS 2 typestore).

- ``sensor_msgs/msg/LaserScan`` on ``scan_topic`` → ScanRecord, stamp = header.stamp as
  ``sec + nanosec·1e-9`` (the header's time, not the bag's receive time).
- ``nav_msgs/msg/Odometry`` on ``odom_topic`` → OdometryRecord (x, y, yaw of pose.pose).
- optional ``truth_topic`` (``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or
  ``PoseWithCovarianceStamped``) → TruthRecord.
- ``laser_pose`` (the laser in ``base_frame``) from ``/tf_static``, composed along the chain of
  frames if needed; from the first transform of each frame pair in ``/tf`` when ``/tf_static``
  does not connect the frames. The laser frame is ``options.laser_frame`` or the scans' header
  frame_id. Leading slashes of ROS 1 frame names are ignored.

Time order: bags are ordered by receive time, which can differ from the header stamps (and the
topics interleave arbitrarily). A pass therefore reads every message of the scan, odometry and
truth topics, converts them, and sorts the records by header stamp (ties: odometry, then truth,
then the scan, so the pose at a scan's time is known when the scan arrives). This holds one pass
of those topics in memory: fine for the bags lineslam targets (a few MB; 1 h of 10 Hz 682-beam
scans is ≈200 MB), and the only way to honour header stamps without assuming a bound on the
receive delay.

:func:`write_bag` writes records back to a ROS 1 bag (used by ``lineslam export-bag`` and to build
test bags).
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections import deque
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag1 import WriterError as Writer1Error
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from lineslam.errors import OutputError, SourceError
from lineslam.geometry import compose, inverse, wrap_angle
from lineslam.records import (
    FloatArray,
    MotionRecord,
    OdometryRecord,
    Record,
    ScanRecord,
    TruthRecord,
)
from lineslam.sources.base import FileSource, SourceOptions

logger = logging.getLogger(__name__)

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TRUTH_TYPES = (
    ODOM_TYPE,
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
TF_STATIC_TOPIC = "/tf_static"
TF_TOPIC = "/tf"

# Errors rosbags (or the bytes it parses) raise for files that are not bags, truncated bags and
# corrupt records. Anything else is a bug and keeps its traceback.
_BAG_ERRORS = (
    AnyReaderError,
    Reader1Error,
    Reader2Error,
    TypesysError,
    OSError,
    ValueError,  # includes UnicodeDecodeError on garbage headers
    KeyError,
    IndexError,
    struct.error,
    EOFError,
)

# Sort priority of records with equal stamps.
_PRIORITY = {OdometryRecord: 0, TruthRecord: 1, ScanRecord: 2}


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """The yaw (rotation about z) of a quaternion; exact for planar ones, a projection otherwise."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def header_stamp(header: Any) -> float:
    """A ROS header stamp as float seconds, ``sec + nanosec·1e-9``."""
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def scan_from_message(
    msg: Any, stamp: float, laser_pose: FloatArray, max_valid_range_m: float | None = None
) -> ScanRecord:
    """A sensor_msgs/LaserScan (ROS 1 or 2; from a bag or a live node) as a ScanRecord.

    Invalid readings (NaN, inf, out of range) are kept as is. The message's fields are float32,
    as a bag stores them; they are widened to float64 without rounding, so a node and a bag
    reader see the same numbers. ``max_valid_range_m`` caps range_max (unreliable far returns).
    """
    range_max = float(np.float32(msg.range_max))
    if max_valid_range_m is not None:
        range_max = min(range_max, max_valid_range_m)
    return ScanRecord(
        stamp=stamp,
        angle_min=float(np.float32(msg.angle_min)),
        angle_increment=float(np.float32(msg.angle_increment)),
        ranges=np.asarray(msg.ranges, dtype=np.float32).astype(np.float64),
        range_min=float(np.float32(msg.range_min)),
        range_max=range_max,
        laser_pose=np.asarray(laser_pose, dtype=float).reshape(3).copy(),
    )


def laser_scan_fields(record: ScanRecord) -> dict[str, float]:
    """The scalar fields of the sensor_msgs/LaserScan of a ScanRecord (bearing i = angle_min +
    i · angle_increment); the caller adds header, ranges and intensities in its own types."""
    n = int(record.ranges.shape[0])
    return {
        "angle_min": float(record.angle_min),
        "angle_max": float(record.angle_min + record.angle_increment * max(n - 1, 0)),
        "angle_increment": float(record.angle_increment),
        "time_increment": 0.0,
        "scan_time": 0.0,
        "range_min": float(record.range_min),
        "range_max": float(record.range_max),
    }


def _frame(name: str) -> str:
    return name.lstrip("/")


class RosbagSource(FileSource):
    """Scans, odometry and optional truth from a ROS 1 or ROS 2 bag; see the module docstring.

    Opening checks the topics and resolves ``laser_pose`` (the laser in the base frame) so that
    errors surface before the first record; each pass then re-reads the bag.
    """

    laser_pose: FloatArray
    laser_frame: str

    def __init__(self, path: Path, options: SourceOptions | None = None) -> None:
        path = Path(path)
        if not path.exists():
            raise SourceError(f"{path}: no such file or folder (ROS bag)")
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            raise SourceError(f"{path}: folder has no metadata.yaml, so it is not a ROS 2 bag")
        super().__init__(path, options or SourceOptions())
        self.is_ros1 = path.suffix == ".bag"
        self._edges: dict[tuple[str, str], FloatArray] = {}
        self._laser_poses: dict[str, FloatArray] = {}
        with self._reader() as reader:
            self._check_topics(reader)
            self._edges = self._read_tf(reader, TF_STATIC_TOPIC, {})
            self.laser_frame = _frame(self.options.laser_frame or self._first_scan_frame(reader))
            base = _frame(self.options.base_frame)
            pose = _chain(self._edges, base, self.laser_frame)
            if pose is None:
                self._edges = self._read_tf(reader, TF_TOPIC, self._edges, want=self.laser_frame)
                pose = _chain(self._edges, base, self.laser_frame)
            if pose is None:
                frames = sorted({f for edge in self._edges for f in edge})
                raise SourceError(
                    f"{self.name}: no transform {base} → {self.laser_frame} in {TF_STATIC_TOPIC} "
                    f"or {TF_TOPIC} (frames: {', '.join(frames) or 'none'}); set laser_frame to "
                    f"{base!r} if the laser sits at the base origin"
                )
            self.laser_pose = pose
            self._laser_poses[self.laser_frame] = pose

    # -- opening ---------------------------------------------------------------------------

    @contextmanager
    def _reader(self) -> Iterator[AnyReader]:
        """An open AnyReader; every rosbags/format error becomes a one-line SourceError."""
        assert self.path is not None
        store = Stores.ROS1_NOETIC if self.is_ros1 else Stores.LATEST
        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(store))
            reader.open()
        except _BAG_ERRORS as err:
            raise SourceError(f"{self.name}: not a readable ROS bag: {_one_line(err)}") from err
        try:
            yield reader
        except _BAG_ERRORS as err:
            raise SourceError(f"{self.name}: corrupt bag: {_one_line(err)}") from err
        finally:
            try:
                reader.close()
            except _BAG_ERRORS:
                logger.debug("%s: error while closing", self.name, exc_info=True)

    def _connections(self, reader: AnyReader, topic: str) -> list[Connection]:
        return [c for c in reader.connections if c.topic == topic]

    def _present(self, reader: AnyReader) -> str:
        topics = sorted({(c.topic, c.msgtype) for c in reader.connections})
        return ", ".join(f"{t} ({m})" for t, m in topics) or "none"

    def _check_topics(self, reader: AnyReader) -> None:
        wanted: list[tuple[str, tuple[str, ...]]] = [
            (self.options.scan_topic, (SCAN_TYPE,)),
            (self.options.odom_topic, (ODOM_TYPE,)),
        ]
        if self.options.truth_topic is not None:
            wanted.append((self.options.truth_topic, TRUTH_TYPES))
        for topic, types in wanted:
            conns = self._connections(reader, topic)
            if not conns:
                raise SourceError(
                    f"{self.name}: no topic {topic} ({types[0]}); topics present: "
                    f"{self._present(reader)}"
                )
            bad = sorted({c.msgtype for c in conns if c.msgtype not in types})
            if bad:
                raise SourceError(
                    f"{self.name}: topic {topic} has type {bad[0]}, expected {' or '.join(types)}"
                )

    def _first_scan_frame(self, reader: AnyReader) -> str:
        conns = self._connections(reader, self.options.scan_topic)
        for conn, _, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            return str(msg.header.frame_id)
        raise SourceError(f"{self.name}: topic {self.options.scan_topic} has no messages")

    def _read_tf(
        self,
        reader: AnyReader,
        topic: str,
        edges: dict[tuple[str, str], FloatArray],
        want: str | None = None,
    ) -> dict[tuple[str, str], FloatArray]:
        """Add the first transform of each (parent, child) pair on ``topic`` to ``edges``.

        With ``want``, stop as soon as base → want is connected (``/tf`` can be long).
        """
        out = dict(edges)
        conns = [c for c in self._connections(reader, topic) if c.msgtype == TF_TYPE]
        if not conns:
            return out
        base = _frame(self.options.base_frame)
        for conn, _, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            added = False
            for tf in msg.transforms:
                key = (_frame(tf.header.frame_id), _frame(tf.child_frame_id))
                if key in out or (key[1], key[0]) in out:
                    continue
                t, q = tf.transform.translation, tf.transform.rotation
                out[key] = np.array([t.x, t.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)])
                added = True
            if want is not None and added and _chain(out, base, want) is not None:
                break
        return out

    def _laser_pose_of(self, frame: str) -> FloatArray:
        frame = _frame(self.options.laser_frame or frame)
        pose = self._laser_poses.get(frame)
        if pose is None:
            pose = _chain(self._edges, _frame(self.options.base_frame), frame)
            if pose is None:
                raise SourceError(
                    f"{self.name}: a scan on {self.options.scan_topic} is in frame {frame!r}, "
                    f"with no transform from {self.options.base_frame}"
                )
            self._laser_poses[frame] = pose
        return pose

    # -- reading ---------------------------------------------------------------------------

    def _records(self) -> Iterator[Record]:
        keyed: list[tuple[float, int, int, Record]] = []
        with self._reader() as reader:
            topics = {self.options.scan_topic, self.options.odom_topic}
            if self.options.truth_topic is not None:
                topics.add(self.options.truth_topic)
            conns = [c for c in reader.connections if c.topic in topics]
            for seq, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                msg: Any = reader.deserialize(raw, conn.msgtype)
                record = self._convert(conn.topic, conn.msgtype, msg)
                keyed.append((record.stamp, _PRIORITY[type(record)], seq, record))
        keyed.sort(key=lambda k: (k[0], k[1], k[2]))
        for *_, record in keyed:
            yield record

    def _convert(self, topic: str, msgtype: str, msg: Any) -> Record:
        stamp = header_stamp(msg.header)
        if topic == self.options.scan_topic:
            laser_pose = self._laser_pose_of(str(msg.header.frame_id))
            return scan_from_message(msg, stamp, laser_pose, self.options.max_valid_range_m)
        pose_msg = msg.pose if msgtype == "geometry_msgs/msg/PoseStamped" else msg.pose.pose
        p, q = pose_msg.position, pose_msg.orientation
        pose = np.array([p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)], dtype=np.float64)
        if topic == self.options.odom_topic:
            return OdometryRecord(stamp, pose)
        return TruthRecord(stamp, pose)


def _chain(edges: dict[tuple[str, str], FloatArray], source: str, target: str) -> FloatArray | None:
    """The pose of ``target`` in ``source`` through the tf tree (either edge direction), or None."""
    if source == target:
        return np.zeros(3)
    neighbours: dict[str, list[tuple[str, FloatArray]]] = {}
    for (parent, child), pose in edges.items():
        neighbours.setdefault(parent, []).append((child, pose))
        neighbours.setdefault(child, []).append((parent, inverse(pose)[0]))
    seen = {source: np.zeros(3)}
    queue = deque([source])
    while queue:
        frame = queue.popleft()
        for nxt, pose in neighbours.get(frame, []):
            if nxt in seen:
                continue
            seen[nxt] = compose(seen[frame], pose)
            if nxt == target:
                return seen[nxt]
            queue.append(nxt)
    return None


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text[:300]


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _ros1_typestore() -> Any:
    """The ROS 1 Noetic typestore plus tf2_msgs/TFMessage, which rosbags' copy lacks."""
    store = get_typestore(Stores.ROS1_NOETIC)
    if TF_TYPE not in store.types:
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_TYPE))
    return store


def _ros_time(stamp: float) -> tuple[int, int]:
    """Float seconds → (sec, nanosec), rounded to the nearest nanosecond."""
    if not math.isfinite(stamp) or stamp < 0.0:
        raise OutputError(f"stamp {stamp!r} cannot be written as a ROS 1 time (must be ≥ 0)")
    sec = math.floor(stamp)
    nsec = round((stamp - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return int(sec), int(nsec)


def _quaternion(store: Any, yaw: float) -> Any:
    return store.types["geometry_msgs/msg/Quaternion"](
        x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)
    )


class _Ros1Messages:
    """Builds the ROS 1 messages write_bag needs; keeps the per-topic sequence numbers."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self.types = store.types
        self.seq: dict[str, int] = {}

    def header(self, topic: str, stamp: float, frame: str) -> Any:
        sec, nsec = _ros_time(stamp)
        seq = self.seq.get(topic, 0)
        self.seq[topic] = seq + 1
        time = self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        return self.types["std_msgs/msg/Header"](seq=seq, stamp=time, frame_id=frame)

    def transform(self, topic: str, stamp: float, parent: str, child: str, pose: Any) -> Any:
        t = self.types
        x, y, yaw = (float(v) for v in pose)
        stamped = t["geometry_msgs/msg/TransformStamped"](
            header=self.header(topic, stamp, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
                rotation=_quaternion(self.store, yaw),
            ),
        )
        return t[TF_TYPE](transforms=[stamped])

    def odometry(self, topic: str, stamp: float, frame: str, child: str, pose: Any) -> Any:
        t = self.types
        x, y, yaw = (float(v) for v in pose)
        zero3 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return t[ODOM_TYPE](
            header=self.header(topic, stamp, frame),
            child_frame_id=child,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                    orientation=_quaternion(self.store, yaw),
                ),
                covariance=np.zeros(36),
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3),
                covariance=np.zeros(36),
            ),
        )

    def scan(self, topic: str, record: ScanRecord, frame: str) -> Any:
        return self.types[SCAN_TYPE](
            header=self.header(topic, record.stamp, frame),
            **laser_scan_fields(record),
            ranges=np.asarray(record.ranges, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        )


def write_bag(
    path: str | Path,
    records: Iterable[Record],
    *,
    scan_topic: str = "/scan",
    odom_topic: str = "/odom",
    laser_pose: ArrayLike | None = None,
    base_frame: str = "base_link",
    laser_frame: str = "laser",
    truth_topic: str | None = None,
    odom_frame: str = "odom",
    truth_frame: str = "map",
) -> Path:
    """Write time-ordered records to a ROS 1 bag that :class:`RosbagSource` and ROS tools read.

    Topics: ``/tf_static`` (``base_frame`` → ``laser_frame`` = ``laser_pose``, latched, at the
    first stamp), ``odom_topic`` (nav_msgs/Odometry, ``odom_frame`` → ``base_frame``) plus the
    same transform on ``/tf``, ``scan_topic`` (LaserScan in ``laser_frame``) and, when
    ``truth_topic`` is given, TruthRecords as nav_msgs/Odometry in ``truth_frame``.
    MotionRecords are compounded into odometry poses (from the last OdometryRecord, else the
    origin) so increment-only sources can be exported too. Observation records have no ROS
    message here and are left out. ``laser_pose`` None takes the first scan's ``laser_pose``.

    The bag is written to a temporary file next to ``path`` and moved into place, so ``path`` is
    either the old file or a complete bag. Returns ``path``. Raises OutputError.
    """
    path = Path(path)
    items = list(records)
    if laser_pose is None:
        first_scan = next((r for r in items if isinstance(r, ScanRecord)), None)
        laser_pose = first_scan.laser_pose if first_scan is not None else np.zeros(3)
    mount = np.asarray(laser_pose, dtype=np.float64).reshape(3)
    store = _ros1_typestore()
    build = _Ros1Messages(store)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.unlink(missing_ok=True)
        with Writer1(tmp) as writer:
            conn_static = writer.add_connection(
                TF_STATIC_TOPIC, TF_TYPE, typestore=store, latching=1
            )
            conn_tf = writer.add_connection(TF_TOPIC, TF_TYPE, typestore=store)
            conn_odom = writer.add_connection(odom_topic, ODOM_TYPE, typestore=store)
            conn_scan = writer.add_connection(scan_topic, SCAN_TYPE, typestore=store)
            conn_truth = (
                writer.add_connection(truth_topic, ODOM_TYPE, typestore=store)
                if truth_topic is not None
                else None
            )

            def put(conn: Connection, stamp: float, msg: Any) -> None:
                sec, nsec = _ros_time(stamp)
                data = store.serialize_ros1(msg, conn.msgtype)
                writer.write(conn, sec * 1_000_000_000 + nsec, data)

            if items:
                t0 = min(r.stamp for r in items)
                put(
                    conn_static,
                    t0,
                    build.transform(TF_STATIC_TOPIC, t0, base_frame, laser_frame, mount),
                )
            odom_pose = np.zeros(3)
            for record in items:
                if isinstance(record, MotionRecord):
                    odom_pose = compose(odom_pose, record.delta)
                    odom_pose[2] = float(wrap_angle(odom_pose[2]))
                if isinstance(record, OdometryRecord | MotionRecord):
                    if isinstance(record, OdometryRecord):
                        odom_pose = np.asarray(record.pose, dtype=np.float64)
                    msg = build.odometry(
                        odom_topic, record.stamp, odom_frame, base_frame, odom_pose
                    )
                    put(conn_odom, record.stamp, msg)
                    tf = build.transform(TF_TOPIC, record.stamp, odom_frame, base_frame, odom_pose)
                    put(conn_tf, record.stamp, tf)
                elif isinstance(record, ScanRecord):
                    put(conn_scan, record.stamp, build.scan(scan_topic, record, laser_frame))
                elif isinstance(record, TruthRecord) and conn_truth is not None:
                    msg = build.odometry(
                        truth_topic or "", record.stamp, truth_frame, base_frame, record.pose
                    )
                    put(conn_truth, record.stamp, msg)
        os.replace(tmp, path)
    except (OSError, Writer1Error) as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write the bag: {_one_line(err)}") from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
