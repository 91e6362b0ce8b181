"""How wrong is the reference at loop scale? Scans taken at the same place at different times.

    python benchmarks/reference_revisits.py [--data DIR] [--buildings orebro,csail]
        [--min-path 30] [--max-dist 2] [--max-turn 45] [--window 4] [--json FILE]

benchmarks/reference_error.py measures the reference's per-pose jitter against its neighbours
in time. A grid-SLAM reference can also be wrong at loop scale (a loop closed with a twist),
which neighbours do not show. For every scan j, the earlier scan i nearest to it by the
reference, with at least ``--min-path`` m of path between them, at most ``--max-dist`` m away and
``--max-turn`` degrees apart (180° lidars: a revisit must face the same way), is a revisit pair.
Scan j is registered (lineslam's point-to-line ICP, no odometry prior) onto a local map of the
scans i − W … i + W placed by the reference's own relative poses, seeded at the reference's
relative pose of j. The correction (frame i) is the reference's error between times i and j
plus the registration's own error.

Control pairs (j = i + W + 1, the first scan outside i's local map) give the same registration
with only short-range reference error. Printed per building: robust σ (1.4826·MAD) and the
90th percentile of both, the revisits to the start (i within 2 m of path from the first pose,
which the NEES of benchmarks/buildings.py is anchored at), and revisit σ / √2: the per-pose
error of a reference whose errors at the two times were independent (an upper bound, since it
keeps the registration's error). Freiburg 079 (a corrected log) is its own reference: each
FLASER's pose field, as benchmarks/buildings.py takes it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def load(building: Any, data: Path) -> tuple[list[Any], Any]:
    """The scans' points (base frame) and the reference pose of each scan."""
    from lineslam.evaluate import interpolate_poses
    from lineslam.frontend.line_extraction import LineExtractionParams, scan_points
    from lineslam.records import OdometryRecord, ScanRecord
    from lineslam.sources import open_source
    from lineslam.sources.base import SourceOptions
    from lineslam.sources.tum import read_tum

    params = LineExtractionParams()
    scans, stamps, own = [], [], []
    last_odometry: Any = None
    with open_source(data / building.log, SourceOptions(max_valid_range_m=30.0)) as source:
        for record in source:
            if isinstance(record, OdometryRecord):
                last_odometry = record
            elif isinstance(record, ScanRecord):
                scans.append(scan_points(record, params)[0])
                stamps.append(record.stamp)
                same = last_odometry is not None and last_odometry.stamp == record.stamp
                own.append(last_odometry.pose if same else np.full(3, np.nan))
    if building.reference is None:
        return scans, np.array(own)
    ref_stamps, ref_poses = read_tum(data / building.reference)
    return scans, interpolate_poses(ref_stamps, ref_poses, np.array(stamps), max_gap_s=1.0)


def local_map(scans: list[Any], poses: Any, i: int, window: int) -> Any:
    from lineslam.geometry import between, transform_points

    parts = [
        transform_points(between(poses[i], poses[k]), scans[k])
        for k in range(max(0, i - window), min(len(scans), i + window + 1))
        if np.all(np.isfinite(poses[k]))
    ]
    return np.vstack(parts)


def revisit_pairs(poses: Any, path: Any, args: argparse.Namespace) -> list[tuple[int, int]]:
    from lineslam.geometry import wrap_angle

    out = []
    for j in range(len(poses)):
        if not np.all(np.isfinite(poses[j])):
            continue
        far = np.flatnonzero((path[j] - path >= args.min_path) & np.isfinite(poses[:, 0]))
        if far.size == 0:
            continue
        dist = np.hypot(*(poses[far, :2] - poses[j, :2]).T)
        turn = np.abs(wrap_angle(poses[far, 2] - poses[j, 2]))
        ok = (dist <= args.max_dist) & (turn <= np.deg2rad(args.max_turn))
        if ok.any():
            out.append((int(far[ok][np.argmin(dist[ok])]), j))
    return out


def control_pairs(poses: Any, window: int) -> list[tuple[int, int]]:
    n = len(poses)
    ok = np.all(np.isfinite(poses), axis=1)
    return [(i, i + window + 1) for i in range(n - window - 1) if ok[i] and ok[i + window + 1]]


def corrections(scans: list[Any], poses: Any, pairs: list[tuple[int, int]], window: int) -> Any:
    """Rows (i, j, correction x, y, θ) of the pairs whose registration succeeded."""
    from lineslam.frontend.icp import IcpParams, icp, prepare_reference
    from lineslam.geometry import between

    params = IcpParams(initial_max_distance_m=0.5, max_distance_m=0.2)
    rows = []
    for i, j in pairs:
        seed = between(poses[i], poses[j])
        match = icp(
            prepare_reference(local_map(scans, poses, i, window), params), scans[j], seed, params
        )
        if match.ok:
            rows.append([i, j, *between(seed, match.delta)])
    return np.array(rows).reshape(-1, 5)


def robust_sigma(values: Any) -> float:
    if values.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def summary(rows: Any, tried: int) -> dict[str, Any]:
    e = rows[:, 2:]
    out: dict[str, Any] = {"pairs": tried, "registered": len(e)}
    if len(e) == 0:
        return out
    return out | {
        "sigma_x_m": robust_sigma(e[:, 0]),
        "sigma_y_m": robust_sigma(e[:, 1]),
        "sigma_theta_deg": float(np.rad2deg(robust_sigma(e[:, 2]))),
        "p90_xy_m": float(np.quantile(np.hypot(e[:, 0], e[:, 1]), 0.9)),
        "p90_theta_deg": float(np.rad2deg(np.quantile(np.abs(e[:, 2]), 0.9))),
        "rms_xy_m": float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))),
        "rms_theta_deg": float(np.rad2deg(np.sqrt(np.mean(e[:, 2] ** 2)))),
    }


def measure(building: Any, data: Path, args: argparse.Namespace) -> dict[str, Any]:
    scans, poses = load(building, data)
    steps = np.hypot(*np.diff(np.nan_to_num(poses[:, :2]), axis=0).T)
    path = np.concatenate([[0.0], np.cumsum(steps)])
    revisits = revisit_pairs(poses, path, args)
    controls = control_pairs(poses, args.window)
    rev = corrections(scans, poses, revisits, args.window)
    ctl = corrections(scans, poses, controls, args.window)
    start = rev[path[rev[:, 0].astype(int)] <= 2.0]
    return {
        "building": building.name,
        "path_m": float(path[-1]),
        "revisit": summary(rev, len(revisits)),
        "control": summary(ctl, len(controls)),
        "start": summary(start, len(start)),
    }


def _f(d: dict[str, Any], key: str, scale: float = 1.0, digits: int = 2) -> str:
    return f"{d[key] * scale:.{digits}f}" if key in d else "—"


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| building | path m | revisits (registered) | revisit σx, σy cm / σθ ° | p90 θ ° "
        "| control σx, σy cm / σθ ° | start revisits: RMS cm / ° | per pose ≤ σxy cm / σθ ° |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        a, c, s = r["revisit"], r["control"], r["start"]
        bound = (
            f"{max(a['sigma_x_m'], a['sigma_y_m']) * 100 / np.sqrt(2):.1f} / "
            f"{a['sigma_theta_deg'] / np.sqrt(2):.2f}"
            if "sigma_x_m" in a
            else "—"
        )
        lines.append(
            f"| {r['building']} | {r['path_m']:.0f} | {a['pairs']} ({a['registered']}) | "
            f"{_f(a, 'sigma_x_m', 100, 1)}, {_f(a, 'sigma_y_m', 100, 1)} / "
            f"{_f(a, 'sigma_theta_deg')} | {_f(a, 'p90_theta_deg')} | "
            f"{_f(c, 'sigma_x_m', 100, 1)}, {_f(c, 'sigma_y_m', 100, 1)} / "
            f"{_f(c, 'sigma_theta_deg')} | {s['registered']}: {_f(s, 'rms_xy_m', 100, 1)} / "
            f"{_f(s, 'rms_theta_deg')} | {bound} |"
        )
    return "\n".join(lines)


def main() -> None:
    from buildings import BUILDINGS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = os.environ.get("LINESLAM_DATA", str(Path(__file__).parents[2] / "shared/data"))
    parser.add_argument("--data", type=Path, default=Path(default_data))
    parser.add_argument("--buildings", default=",".join(b.name for b in BUILDINGS))
    parser.add_argument("--min-path", type=float, default=30.0)
    parser.add_argument("--max-dist", type=float, default=2.0)
    parser.add_argument("--max-turn", type=float, default=45.0)
    parser.add_argument("--window", type=int, default=4)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    chosen = [b for b in BUILDINGS if b.name in args.buildings.split(",")]
    rows = [measure(b, args.data, args) for b in chosen]
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
