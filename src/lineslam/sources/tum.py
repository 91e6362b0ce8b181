"""Planar trajectories in TUM format and Kümmerle et al.'s relations files.

TUM: one pose per line, ``t x y z qx qy qz qw`` (what ``evo_ape tum ref est`` reads). lineslam
writes planar poses (z = qx = qy = 0, the yaw as a rotation about z) and reads the yaw back
from any quaternion (exact for planar ones, the projection onto the plane otherwise).

Numbers are written with Python's shortest round-trip repr, so a stamp read back is bit-for-bit
the stamp written, whatever its magnitude (a fixed ``%.6f`` drops sub-microsecond digits, and
evaluation matches poses to relations and references by exact stamp). The file is written to a
temporary file and moved into place, so a crash never leaves a half-written trajectory.

Relations (Kümmerle et al., Autonomous Robots 2009): ``t1 t2 x y z roll pitch yaw``, the motion
from the pose at t1 to the pose at t2 in the frame of the first.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from lineslam.errors import OutputError, SourceError
from lineslam.files import atomic_write
from lineslam.geometry import wrap_angle
from lineslam.records import FloatArray
from lineslam.sources.base import check_table_values, parse_floats, require_file


class Relations(NamedTuple):
    """Benchmark relations: ``delta[i]`` = (x, y, yaw) of the pose at t2[i] seen from t1[i]."""

    t1: FloatArray  # (n,)
    t2: FloatArray  # (n,)
    delta: FloatArray  # (n, 3)


def _rows(path: Path, columns: int, what: str) -> FloatArray:
    """All data rows of a whitespace table as an (n, columns) array; errors name file:line."""
    require_file(path, what)
    rows: list[FloatArray] = []
    lineno = 0
    try:
        with open(path, "rb") as fh:
            for raw in fh:
                lineno += 1
                where = f"{path.name}:{lineno}"
                try:
                    tokens = raw.decode("utf-8").split()
                except UnicodeDecodeError as err:
                    raise SourceError(f"{where}: not text (invalid UTF-8)") from err
                if not tokens or tokens[0].startswith("#"):
                    continue
                if len(tokens) != columns:
                    raise SourceError(f"{where}: {len(tokens)} fields, expected {columns} ({what})")
                values = parse_floats(tokens, where, what)
                check_table_values(values, tokens, where, what)
                rows.append(values)
    except OSError as err:
        raise SourceError(f"{path.name}:{lineno + 1}: cannot read: {err.strerror or err}") from err
    if not rows:
        return np.zeros((0, columns))
    return np.vstack(rows)


def read_tum(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """(stamps (n,), poses (n, 3) x, y, yaw) of a TUM trajectory. Raises SourceError."""
    path = Path(path)
    table = _rows(path, 8, "TUM t x y z qx qy qz qw")
    qx, qy, qz, qw = table[:, 4], table[:, 5], table[:, 6], table[:, 7]
    norm = np.sqrt(qx**2 + qy**2 + qz**2 + qw**2)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if bad.size:
        raise SourceError(
            f"{path.name}: pose {bad[0] + 1} has a quaternion of norm {norm[bad[0]]:.6g}, not 1"
        )
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy**2 + qz**2))
    poses = np.column_stack([table[:, 1], table[:, 2], yaw])
    return table[:, 0].copy(), poses


def write_tum(path: str | Path, stamps: ArrayLike, poses: ArrayLike) -> Path:
    """Write planar poses (n, 3) with their stamps as a TUM file, atomically. Raises OutputError."""
    path = Path(path)
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if t.shape[0] != p.shape[0]:
        raise ValueError(f"{t.shape[0]} stamps but {p.shape[0]} poses")
    half = wrap_angle(p[:, 2]) / 2.0
    lines = ["# timestamp x y z qx qy qz qw\n"]
    for stamp, (x, y, _), h in zip(t.tolist(), p.tolist(), half.tolist(), strict=True):
        lines.append(f"{stamp!r} {x!r} {y!r} 0 0 0 {math.sin(h)!r} {math.cos(h)!r}\n")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise OutputError(f"{path}: refusing to write a trajectory holding NaN or inf")
    # The same atomic writer as every other result, so TUM files get the same permissions.
    atomic_write(path, "".join(lines))
    return path


def read_relations(path: str | Path) -> Relations:
    """A relations file (``t1 t2 x y z roll pitch yaw``) as arrays. Raises SourceError."""
    table = _rows(Path(path), 8, "relation t1 t2 x y z roll pitch yaw")
    delta = np.column_stack([table[:, 2], table[:, 3], table[:, 7]])
    return Relations(t1=table[:, 0].copy(), t2=table[:, 1].copy(), delta=delta)
