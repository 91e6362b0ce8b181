"""Reader fuzzing: deterministic mutations of small seed files cut from the real datasets.

Used by ``tests/fuzz/test_fuzz_readers.py`` (CI size) and ``benchmarks/fuzz_readers.py`` (≥ 10,000
cases per reader). Each case builds one mutated input from (reader, case number) alone, reads it
to the end in a worker process under a time limit — through ``open_source`` and the line
extractor for the data sources, through ``read_tum``/``read_relations`` and the metrics for the
trajectory files, through ``load_config`` for the config — and is classified as

- ``read``: read to the end, every number that reaches the filter finite;
- ``typed``: a LineslamError of one line naming the file;
- ``typed_unclear``: a LineslamError that spans lines or does not name the file;
- ``untyped``: any other exception (a bug: a traceback for the user);
- ``nonfinite``: read, but a NaN/inf (or a magnitude that overflows) reached the filter;
- ``hang``: still running at the time limit;
- ``crash``: the worker process died (segfault, abort, out of memory).

The seeds are a few records of each real dataset, written by the reader's own format (bags by
rosbags' writers from the records of the real bag), so a case takes tens of milliseconds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing as mp
import os
import random
import shutil
import struct
import tempfile
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

READERS = (
    "carmen",
    "rosbag1",
    "ros2_sqlite3",
    "ros2_mcap",
    "mrclam",
    "victoria",
    "tum",
    "relations",
    "config",
)
OUTCOMES = ("read", "typed", "typed_unclear", "untyped", "nonfinite", "hang", "crash")

#: Magnitudes that the filter's arithmetic (squares, products, exp) cannot take.
HUGE = 1e15

SCANS_PER_SEED = 4


# ---------------------------------------------------------------------------------------------
# Seeds: small real inputs, one folder per reader
# ---------------------------------------------------------------------------------------------


def _carmen_seed(data: Path, out: Path) -> Path:
    """The Intel header and first scans as FLASER lines, the same scans again as ROBOTLASER1,
    RAWLASER1 and ODOM lines (the message types whose headers carry angles and ranges)."""
    lines = (data / "intel-lab" / "intel-raw.clf").read_text().splitlines()
    header = [ln for ln in lines[:10] if ln.startswith("#")]
    flaser = [ln for ln in lines if ln.startswith("FLASER")][: SCANS_PER_SEED + 2]
    extra = []
    for ln in flaser[SCANS_PER_SEED : SCANS_PER_SEED + 2]:
        tok = ln.split()
        n = int(tok[1])
        ranges = tok[2 : 2 + n]
        x, y, th = tok[2 + n : 5 + n]
        ts = float(tok[-3]) + 100.0
        head = f"0 -1.5708 3.1416 {math.pi / n:.6f} 81.9 0.01 0 {n} {' '.join(ranges)} 0"
        extra.append(
            f"ROBOTLASER1 {head} {x} {y} {th} {x} {y} {th} 0 0 0.55 0.375 1000000 "
            f"{ts:.6f} intel {ts:.6f}"
        )
        extra.append(f"RAWLASER1 {head} {ts + 0.01:.6f} intel {ts + 0.01:.6f}")
        extra.append(f"ODOM {x} {y} {th} 0 0 0 {ts + 0.02:.6f} intel {ts + 0.02:.6f}")
    path = out / "intel-seed.clf"
    path.write_text("\n".join(header + flaser[:SCANS_PER_SEED] + extra) + "\n")
    return path


def _bag_records(data: Path) -> list[Any]:
    from lineslam.records import OdometryRecord, ScanRecord
    from lineslam.sources import RosbagSource

    out: list[Any] = []
    scans = 0
    with RosbagSource(data / "mrpt-sena" / "sena.bag") as source:
        laser = source.laser_pose.copy()
        for record in source:
            if isinstance(record, OdometryRecord | ScanRecord):
                out.append(record)
            scans += isinstance(record, ScanRecord)
            if scans >= SCANS_PER_SEED:
                break
    out.append(laser)
    return out


def _rosbag1_seed(data: Path, out: Path) -> Path:
    from lineslam.sources import write_bag

    *records, laser = _bag_records(data)
    write_bag(out / "sena-seed-lz4.bag", records, laser_pose=laser, compression="lz4")
    write_bag(out / "sena-seed-bz2.bag", records, laser_pose=laser, compression="bz2")
    return write_bag(out / "sena-seed.bag", records, laser_pose=laser)


def _ros2_seed(data: Path, out: Path, storage: str) -> Path:
    """The same SENA records as a ROS 2 bag folder (rosbags' rosbag2 writer, CDR)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from lineslam.records import OdometryRecord

    *records, laser = _bag_records(data)
    store = get_typestore(Stores.LATEST)
    t = store.types
    folder = out / f"sena-seed-{storage}"
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP

    def stamp(s: float) -> Any:
        sec = math.floor(s)
        return t["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((s - sec) * 1e9))

    def header(s: float, frame: str) -> Any:
        return t["std_msgs/msg/Header"](stamp=stamp(s), frame_id=frame)

    def quat(yaw: float) -> Any:
        return t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
        )

    def transform(s: float, parent: str, child: str, pose: Any) -> Any:
        return t["tf2_msgs/msg/TFMessage"](
            transforms=[
                t["geometry_msgs/msg/TransformStamped"](
                    header=header(s, parent),
                    child_frame_id=child,
                    transform=t["geometry_msgs/msg/Transform"](
                        translation=t["geometry_msgs/msg/Vector3"](
                            x=float(pose[0]), y=float(pose[1]), z=0.0
                        ),
                        rotation=quat(float(pose[2])),
                    ),
                )
            ]
        )

    zero3 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    with Writer(folder, version=8, storage_plugin=plugin) as writer:
        conns = {
            "/tf_static": writer.add_connection(
                "/tf_static", "tf2_msgs/msg/TFMessage", typestore=store
            ),
            "/odom": writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store),
            "/scan": writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store),
        }

        def put(topic: str, s: float, msg: Any) -> None:
            data_bytes = store.serialize_cdr(msg, conns[topic].msgtype)
            writer.write(conns[topic], round(s * 1e9), data_bytes)

        t0 = records[0].stamp
        put("/tf_static", t0, transform(t0, "base_link", "laser", laser))
        for r in records:
            if isinstance(r, OdometryRecord):
                x, y, yaw = (float(v) for v in r.pose)
                msg = t["nav_msgs/msg/Odometry"](
                    header=header(r.stamp, "odom"),
                    child_frame_id="base_link",
                    pose=t["geometry_msgs/msg/PoseWithCovariance"](
                        pose=t["geometry_msgs/msg/Pose"](
                            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                            orientation=quat(yaw),
                        ),
                        covariance=np.zeros(36),
                    ),
                    twist=t["geometry_msgs/msg/TwistWithCovariance"](
                        twist=t["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3),
                        covariance=np.zeros(36),
                    ),
                )
                put("/odom", r.stamp, msg)
            else:
                n = r.ranges.shape[0]
                msg = t["sensor_msgs/msg/LaserScan"](
                    header=header(r.stamp, "laser"),
                    angle_min=float(r.angle_min),
                    angle_max=float(r.angle_min + r.angle_increment * (n - 1)),
                    angle_increment=float(r.angle_increment),
                    time_increment=0.0,
                    scan_time=0.0,
                    range_min=float(r.range_min),
                    range_max=float(r.range_max),
                    ranges=np.asarray(r.ranges, dtype=np.float32),
                    intensities=np.zeros(0, dtype=np.float32),
                )
                put("/scan", r.stamp, msg)
    return folder


def _mrclam_seed(data: Path, out: Path) -> Path:
    """Robot 1 of MRCLAM dataset 6 over a window with sightings: 4 s of odometry, truth and
    measurements, and the whole (small) barcode and landmark files."""
    src = data / "mrclam" / "MRCLAM_Dataset6"
    folder = out / "MRCLAM_seed"
    folder.mkdir()

    def rows(name: str) -> list[str]:
        return (src / name).read_text().splitlines()

    meas = [ln for ln in rows("Robot1_Measurement.dat") if ln.strip() and not ln.startswith("#")]
    t0 = float(meas[0].split()[0])
    window = (t0 - 1.0, t0 + 3.0)

    def inside(line: str) -> bool:
        if not line.strip() or line.startswith("#"):
            return True
        return window[0] <= float(line.split()[0]) <= window[1]

    for name in ("Robot1_Odometry.dat", "Robot1_Measurement.dat", "Robot1_Groundtruth.dat"):
        kept = [ln for ln in rows(name) if inside(ln)]
        (folder / name).write_text("\n".join(kept) + "\n")
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
        shutil.copy(src / name, folder / name)
    return folder


def _victoria_seed(data: Path, out: Path) -> Path:
    lines = (data / "victoria-park" / "victoria_park.txt").read_text().splitlines()
    path = out / "victoria-seed.txt"
    path.write_text("\n".join(lines[:40]) + "\n")
    return path


def _tum_seed(data: Path, out: Path) -> Path:
    lines = (data / "intel-lab" / "intel-reference.tum").read_text().splitlines()
    path = out / "intel-seed.tum"
    path.write_text("\n".join(lines[:25]) + "\n")
    return path


def _relations_seed(data: Path, out: Path) -> Path:
    lines = (data / "intel-lab" / "intel.relations").read_text().splitlines()
    path = out / "intel-seed.relations"
    path.write_text("\n".join(lines[:25]) + "\n")
    return path


def _config_seed(_data: Path, out: Path) -> Path:
    """The effective config of a CARMEN run, as a run folder stores it."""
    from lineslam.config import dump_config, load_config
    from lineslam.sources.recommended import recommended_config

    path = out / "config.yaml"
    path.write_text(dump_config(load_config(base=recommended_config("carmen"))))
    return path


SEEDS: dict[str, Callable[[Path, Path], Path]] = {
    "carmen": _carmen_seed,
    "rosbag1": _rosbag1_seed,
    "ros2_sqlite3": lambda d, o: _ros2_seed(d, o, "sqlite3"),
    "ros2_mcap": lambda d, o: _ros2_seed(d, o, "mcap"),
    "mrclam": _mrclam_seed,
    "victoria": _victoria_seed,
    "tum": _tum_seed,
    "relations": _relations_seed,
    "config": _config_seed,
}


def make_seeds(data: Path, out: Path) -> dict[str, Path]:
    """Write every reader's seed under ``out``; returns reader → seed path."""
    seeds = {}
    for reader, make in SEEDS.items():
        folder = out / reader
        folder.mkdir(parents=True, exist_ok=True)
        seeds[reader] = make(data, folder)
    return seeds


# ---------------------------------------------------------------------------------------------
# Mutations
# ---------------------------------------------------------------------------------------------

NUMBER_SUBSTITUTES = (
    "nan",
    "NaN",
    "inf",
    "-inf",
    "+inf",
    "-1",
    "0",
    "1e308",
    "-1e308",
    "1e-320",
    "99999999999999999999999999",
    "-99999999999999999999999",
    "",
    "3.5",
    "1e9",
    "-0",
    "0x10",
)
BINARY_SUBSTITUTES = (
    struct.pack("<d", math.nan),
    struct.pack("<d", math.inf),
    struct.pack("<d", -math.inf),
    struct.pack("<d", 1e308),
    struct.pack("<d", -1e308),
    struct.pack("<d", 1e9),
    struct.pack("<f", math.nan),
    struct.pack("<f", math.inf),
    struct.pack("<f", -math.inf),
    struct.pack("<f", 3e38),
    struct.pack("<I", 0xFFFFFFFF),
    struct.pack("<I", 0x7FFFFFFF),
    struct.pack("<i", -1),
    struct.pack("<I", 0),
    struct.pack("<Q", 2**63 - 1),
)


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def mutate_bytes(data: bytes, rng: random.Random, text: bool) -> tuple[str, bytes]:
    """One mutation of ``data``: (name, mutated bytes). Text files get line/field mutations
    more often; binary files get typed numbers (NaN, inf, huge lengths) written at random
    places, the way corrupt or hostile message payloads look."""
    ops: list[str] = ["flip", "insert", "delete", "truncate", "duplicate", "garbage", "empty"]
    ops += ["binnum"] * (1 if text else 6)
    if text:
        ops += ["number"] * 8 + ["dupline", "swaplines", "delline", "extracol", "dropcol"] * 2
    op = rng.choice(ops)
    n = len(data)
    pos = rng.randrange(n) if n else 0
    if op == "flip" and n:
        buf = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(n)
            buf[i] ^= 1 << rng.randrange(8)
        return op, bytes(buf)
    if op == "insert":
        return op, data[:pos] + rng.randbytes(rng.randint(1, 64)) + data[pos:]
    if op == "delete":
        return op, data[:pos] + data[pos + rng.randint(1, 256) :]
    if op == "truncate":
        return op, data[:pos]
    if op == "duplicate" and n:
        end = min(n, pos + rng.randint(1, 512))
        return op, data[:end] + data[pos:end] + data[end:]
    if op == "garbage" and n:
        size = rng.randint(1, 256)
        return op, data[:pos] + rng.randbytes(size) + data[pos + size :]
    if op == "empty":
        return op, b""
    if op == "binnum" and n:
        value = rng.choice(BINARY_SUBSTITUTES)
        return op, data[:pos] + value + data[pos + len(value) :]
    lines = data.split(b"\n")
    if op == "number":
        idx = [i for i, ln in enumerate(lines) if ln and not ln.startswith(b"#")]
        if idx:
            i = rng.choice(idx)
            tokens = lines[i].split(b" ")
            numeric = [j for j, tk in enumerate(tokens) if _is_number(tk)]
            if numeric:
                j = rng.choice(numeric)
                tokens[j] = rng.choice(NUMBER_SUBSTITUTES).encode()
                lines[i] = b" ".join(tokens)
                return op, b"\n".join(lines)
    if op == "dupline" and lines:
        i = rng.randrange(len(lines))
        lines.insert(i, lines[i])
        return op, b"\n".join(lines)
    if op == "swaplines" and len(lines) > 1:
        i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
        return op, b"\n".join(lines)
    if op == "delline" and lines:
        del lines[rng.randrange(len(lines))]
        return op, b"\n".join(lines)
    if op in ("extracol", "dropcol") and lines:
        i = rng.randrange(len(lines))
        tokens = lines[i].split(b" ")
        if op == "extracol":
            tokens.insert(rng.randrange(len(tokens) + 1), rng.choice([b"1.0", b"0", b"x"]))
        elif tokens:
            del tokens[rng.randrange(len(tokens))]
        lines[i] = b" ".join(tokens)
        return op, b"\n".join(lines)
    return "flip1", bytes(b ^ 0xFF if i == pos else b for i, b in enumerate(data))


SPECIAL = ("folder", "fifo", "devzero")


def build_case(reader: str, case: int, seed: Path, work: Path) -> tuple[str, Path]:
    """Write case ``case`` of ``reader`` under ``work``; returns (mutation name, input path).

    Deterministic: the same (reader, case) always gives the same input.
    """
    rng = random.Random(f"{reader}:{case}")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    target_in_seed: Path
    if seed.is_dir():
        dest = work / seed.name
        shutil.copytree(seed, dest)
        files = sorted(p for p in dest.iterdir() if p.is_file())
        if reader.startswith("ros2"):
            storage = [p for p in files if p.name != "metadata.yaml"]
            target_in_seed = rng.choice(storage) if rng.random() < 0.8 else dest / "metadata.yaml"
        else:
            target_in_seed = rng.choice(files)
        entry = dest
    else:
        if reader == "rosbag1":  # a third of the cases mutate a compressed bag (lz4, bz2)
            seed = seed.with_name(rng.choice([seed.name, "sena-seed-lz4.bag", "sena-seed-bz2.bag"]))
        dest = work / seed.name
        shutil.copy(seed, dest)
        target_in_seed = dest
        entry = dest
    if rng.random() < 0.01:
        special = rng.choice(SPECIAL)
        target_in_seed.unlink()
        if special == "folder":
            target_in_seed.mkdir()
        elif special == "fifo":
            os.mkfifo(target_in_seed)
        else:
            target_in_seed.symlink_to("/dev/zero")
        return f"{special}:{target_in_seed.name}", entry
    data = target_in_seed.read_bytes()
    text = target_in_seed.suffix in (".clf", ".txt", ".tum", ".relations", ".yaml", ".dat")
    names = []
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        name, data = mutate_bytes(data, rng, text)
        names.append(name)
    target_in_seed.write_bytes(data)
    return f"{'+'.join(names)}:{target_in_seed.name}", entry


# ---------------------------------------------------------------------------------------------
# Reading one case (in the worker)
# ---------------------------------------------------------------------------------------------


class NonFinite(Exception):
    """A value that cannot be right reached the filter."""


def _check_array(value: Any, what: str, allow_nonfinite: bool = False) -> None:
    a = np.asarray(value, dtype=np.float64)
    finite = np.isfinite(a)
    if not allow_nonfinite and not finite.all():
        raise NonFinite(f"{what} holds NaN/inf")
    if a.size and finite.any() and np.max(np.abs(a[finite])) > HUGE:
        raise NonFinite(f"{what} holds a magnitude beyond {HUGE:g}")


def check_record(record: Any) -> None:
    """Independent of lineslam's own validation: every number of the record is usable."""
    for f in dataclasses.fields(record):
        value = getattr(record, f.name)
        if value is None or f.name == "beam_labels":
            continue
        _check_array(value, f"{type(record).__name__}.{f.name}", allow_nonfinite=f.name == "ranges")


def _read_source(path: Path, kind: str) -> int:
    from lineslam.config import load_config
    from lineslam.frontend.line_extraction import extract_lines
    from lineslam.records import ScanRecord
    from lineslam.sources import open_source
    from lineslam.sources.recommended import recommended_config

    params = load_config(base=recommended_config(kind)).extraction
    count = 0
    with open_source(path) as source:
        for record in source:
            check_record(record)
            if isinstance(record, ScanRecord):
                obs = extract_lines(record, params)
                check_record(obs)
            count += 1
    return count


def _read_tum(path: Path) -> int:
    """Read a reference as `lineslam run --reference` does: read, check that it can match the
    run (here: its own stamps; fewer than 2 poses cannot be aligned and are refused before a
    run), then the SE(2)-aligned ATE of a moved copy."""
    from lineslam.evaluate import ate_rmse_aligned, matched_reference
    from lineslam.jobs.runner import References

    refs = References.load(path, None)
    stamps, poses = refs.stamps, refs.poses
    assert stamps is not None and poses is not None
    _check_array(stamps, "stamps")
    _check_array(poses, "poses")
    refs.check_overlap(stamps)
    ref = matched_reference(stamps, poses, stamps)
    moved = poses + np.array([0.1, -0.2, 0.01])
    value = ate_rmse_aligned(moved, ref)
    if not math.isfinite(value):
        raise NonFinite(f"aligned ATE {value}")
    return int(stamps.size)


def _read_relations(path: Path) -> int:
    from lineslam.evaluate import relation_errors
    from lineslam.sources import read_relations

    rel = read_relations(path)
    table = np.column_stack([rel.t1, rel.t2, rel.delta])
    _check_array(table, "relations")
    stamps = np.unique(np.concatenate([rel.t1, rel.t2]))
    poses = np.column_stack([np.cos(stamps), np.sin(stamps), np.zeros_like(stamps)])
    errors = relation_errors(stamps, poses, table)
    for key, value in errors.items():
        if errors["count"] and not math.isfinite(float(value)):
            raise NonFinite(f"relation error {key} = {value}")
    return int(rel.t1.size)


def _read_config(path: Path) -> int:
    from lineslam.config import load_config

    config = load_config(path)

    def walk(value: Any, where: str) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{where}.{k}")
        elif isinstance(value, list | tuple):
            for i, v in enumerate(value):
                walk(v, f"{where}[{i}]")
        elif isinstance(value, float) and not math.isfinite(value):
            raise NonFinite(f"config {where} = {value}")

    walk(config.model_dump(), "config")
    return 1


SOURCE_KIND = {
    "carmen": "carmen",
    "rosbag1": "rosbag",
    "ros2_sqlite3": "rosbag",
    "ros2_mcap": "rosbag",
    "mrclam": "mrclam",
    "victoria": "victoria",
}


def read_case(reader: str, path: Path) -> int:
    """Read ``path`` to the end as ``reader`` does; returns the records read."""
    if reader in SOURCE_KIND:
        return _read_source(path, SOURCE_KIND[reader])
    if reader == "tum":
        return _read_tum(path)
    if reader == "relations":
        return _read_relations(path)
    return _read_config(path)


def classify(reader: str, path: Path, mutated: str, run: Callable[[], Any]) -> tuple[str, str]:
    """(outcome, detail) of ``run()``; see the module docstring."""
    from lineslam.errors import LineslamError

    names = {path.name} | ({p.name for p in path.iterdir()} if path.is_dir() else set())
    try:
        run()
    except NonFinite as err:
        return "nonfinite", str(err)
    except LineslamError as err:
        message = str(err)
        one_line = "\n" not in message and message.strip() != ""
        named = any(name in message for name in names)
        if one_line and named:
            return "typed", message[:200]
        return "typed_unclear", message[:300]
    except BaseException as err:
        tb = traceback.extract_tb(err.__traceback__)
        where = next(
            (
                f"{Path(f.filename).name}:{f.lineno}"
                for f in reversed(tb)
                if "lineslam" in f.filename
            ),
            f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?",
        )
        return "untyped", f"{type(err).__name__} at {where}: {str(err)[:150]}"
    return "read", ""


# ---------------------------------------------------------------------------------------------
# The whole filter on mutated-but-readable inputs
# ---------------------------------------------------------------------------------------------


def run_filter(reader: str, path: Path, seeds: dict[str, Path]) -> None:
    """Run the filter on ``path`` (a data source; for tum/relations/config: the CARMEN seed
    with that reference or config) and raise NonFinite unless the final pose is finite and P
    symmetric with eigenvalues ≥ −1e−9."""
    from lineslam.config import load_config
    from lineslam.jobs.runner import slam_for
    from lineslam.sources import open_source
    from lineslam.sources.recommended import recommended_config

    kind = SOURCE_KIND.get(reader, "carmen")
    source_path = path if reader in SOURCE_KIND else seeds["carmen"]
    config_path = path if reader == "config" else None
    config = load_config(config_path, base=recommended_config(kind))
    if reader == "config":
        config = config.model_copy(
            update={"source": config.source.model_copy(update={"max_scans": SCANS_PER_SEED})}
        )
    with open_source(source_path, config.source) as source:
        slam = slam_for(config, kind, truth_map=source.truth_map)
        for record in source:
            slam.process(record)
        slam.flush()
        result = slam.result(source.name)
    if reader in ("tum", "relations"):
        from lineslam.jobs.runner import References
        from lineslam.output import write_json

        refs = References.load(
            path if reader == "tum" else None, path if reader == "relations" else None
        )
        metrics = refs.metrics(result)
        write_json(Path(tempfile.mkdtemp()) / "metrics.json", metrics)
    if result.steps == 0:
        return
    pose = result.poses[-1]
    if not np.all(np.isfinite(pose)):
        raise NonFinite(f"final pose {pose}")
    state = slam.state
    if state is not None:
        cov = np.asarray(state.P)
        if not np.all(np.isfinite(cov)):
            raise NonFinite("P holds NaN/inf")
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12):
            raise NonFinite("P is not symmetric")
        low = float(np.min(np.linalg.eigvalsh(0.5 * (cov + cov.T)))) if cov.size else 0.0
        if low < -1e-9:
            raise NonFinite(f"P has eigenvalue {low:g}")


# ---------------------------------------------------------------------------------------------
# Worker with a time limit
# ---------------------------------------------------------------------------------------------


def _worker(conn: Any, seeds: dict[str, Path], scratch: Path, memory_bytes: int) -> None:
    import logging
    import resource

    logging.disable(logging.CRITICAL)  # readers warn on skipped lines; the outcome is the point
    with contextlib.suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        reader, case, whole = job
        work = scratch / f"{reader}-{os.getpid()}"
        mutated, path = build_case(reader, case, seeds[reader], work)
        outcome = classify(reader, path, mutated, lambda: read_case(reader, path))
        filtered = None
        if whole and outcome[0] == "read":
            filtered = classify(reader, path, mutated, lambda: run_filter(reader, path, seeds))
        conn.send((outcome, filtered, mutated))
        shutil.rmtree(work, ignore_errors=True)


@dataclasses.dataclass
class Tally:
    """Outcomes of one reader's cases."""

    outcomes: Counter[str] = dataclasses.field(default_factory=Counter)
    filter_runs: Counter[str] = dataclasses.field(default_factory=Counter)
    examples: dict[str, list[str]] = dataclasses.field(default_factory=dict)

    def add(self, kind: str, detail: str, case: int, mutated: str, filtered: bool) -> None:
        (self.filter_runs if filtered else self.outcomes)[kind] += 1
        if kind not in ("read", "typed"):
            key = f"filter:{kind}" if filtered else kind
            self.examples.setdefault(key, [])
            if len(self.examples[key]) < 5:
                self.examples[key].append(f"case {case} [{mutated}] {detail}")


class Fuzzer:
    """Runs cases in worker processes, each case under ``timeout_s``; a worker that hangs is
    killed (outcome ``hang``), one that dies is a ``crash``; both are replaced."""

    def __init__(
        self,
        seeds: dict[str, Path],
        scratch: Path,
        *,
        timeout_s: float = 20.0,
        memory_bytes: int = 3 * 2**30,
    ) -> None:
        self.seeds = seeds
        self.scratch = scratch
        self.timeout_s = timeout_s
        self.memory_bytes = memory_bytes
        self._ctx = mp.get_context("fork")
        self._proc: Any = None
        self._conn: Any = None

    def _start(self) -> None:
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(
            target=_worker,
            args=(child, self.seeds, self.scratch, self.memory_bytes),
            daemon=True,
        )
        self._proc.start()
        child.close()
        self._conn = parent

    def _stop(self) -> None:
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join(5)
        self._proc = self._conn = None

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError, BrokenPipeError):
                self._conn.send(None)
        self._stop()

    def run(self, reader: str, case: int, whole: bool) -> tuple[tuple[str, str], Any, str]:
        if self._proc is None or not self._proc.is_alive():
            self._start()
        self._conn.send((reader, case, whole))
        if not self._conn.poll(self.timeout_s):
            self._stop()
            return ("hang", f"no answer in {self.timeout_s:g} s"), None, "?"
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            code = self._proc.exitcode if self._proc is not None else None
            self._stop()
            return ("crash", f"worker died (exit code {code})"), None, "?"


def fuzz_reader(
    fuzzer: Fuzzer, reader: str, cases: range, filter_runs: int = 20
) -> Iterator[tuple[int, Tally]]:
    """Run ``cases`` of ``reader``; the first ``filter_runs`` readable cases also go through
    the whole filter. Yields (case, tally so far) after each case."""
    tally = Tally()
    for case in cases:
        whole = tally.filter_runs.total() < filter_runs
        (kind, detail), filtered, mutated = fuzzer.run(reader, case, whole)
        tally.add(kind, detail, case, mutated, filtered=False)
        if filtered is not None:
            tally.add(filtered[0], filtered[1], case, mutated, filtered=True)
        yield case, tally


def scratch_dir() -> Path:
    """Where cases are written: RAM when there is /dev/shm."""
    base = Path("/dev/shm") if Path("/dev/shm").is_dir() else None
    return Path(tempfile.mkdtemp(prefix="lineslam-fuzz-", dir=base))
