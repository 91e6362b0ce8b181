"""How wrong is the reference itself? Each scan registered against its neighbours at their
reference poses.

    python benchmarks/reference_error.py --cache DIR [--buildings orebro,csail] [--window 5]
        [--max-poses 600] [--out FILE.md]

For each checked pose k, the scans k − W … k + W (without k) are placed in pose k's frame by
the reference's relative poses and form one local map; scan k is registered against it with
lineslam's point-to-line ICP seeded at zero (no odometry prior). The correction it finds is how
far the reference puts scan k from where its neighbours, placed by the same reference, say it
is: the reference's own per-pose error ("jitter"), plus the registration's own error (so an upper
bound). Reads the stamps and reference poses cached by benchmarks/motion_record.py.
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


def corrections(building: Any, data: Path, cache: Path, window: int, max_poses: int) -> Any:
    """The registration correction (n, 3) of each checked pose (NaN where not checked)."""
    from lineslam.calibration import relative_poses
    from lineslam.config import load_config
    from lineslam.frontend.icp import icp, prepare_reference
    from lineslam.frontend.line_extraction import scan_points
    from lineslam.geometry import transform_points
    from lineslam.records import ScanRecord
    from lineslam.sources import guess_kind, open_source
    from lineslam.sources.recommended import recommended_config

    path = data / building.log
    kind = guess_kind(path)
    config = load_config(None, building.overrides, base=recommended_config(kind, path))
    cached = np.load(cache / f"{building.name}-icp.npz")
    stamps, ref = cached["stamps"], cached["reference"]
    by_stamp: dict[float, Any] = {}
    with open_source(path, config.source, config.sim) as source:
        for record in source:
            if isinstance(record, ScanRecord):
                by_stamp[float(record.stamp)] = record
    points = [scan_points(by_stamp[float(t)], config.extraction)[0] for t in stamps]
    params = config.motion.icp.model_copy(
        update={"initial_max_distance_m": 0.3, "max_deviation_deg": 30.0}
    )
    n = len(stamps)
    out = np.full((n, 3), np.nan)
    step = max(1, (n - 2 * window) // max_poses)
    for k in range(window, n - window, step):
        near = [j for j in range(k - window, k + window + 1) if j != k]
        if not np.all(np.isfinite(ref[[k, *near]])):
            continue
        rel = relative_poses(ref, np.full(len(near), k), np.array(near))
        local = np.vstack([transform_points(rel[i], points[j]) for i, j in enumerate(near)])
        result = icp(prepare_reference(local, params), points[k], np.zeros(3), params)
        if result.ok:
            out[k] = result.delta
    return out


def summary(name: str, corr: Any) -> dict[str, Any]:
    e = corr[np.all(np.isfinite(corr), axis=1)]
    med = np.median(e, axis=0)
    mad = 1.4826 * np.median(np.abs(e - med), axis=0)
    dist = np.hypot(e[:, 0], e[:, 1])
    turn = np.degrees(np.abs(e[:, 2]))
    return {
        "building": name,
        "poses": len(e),
        "robust_sd_x_m": float(mad[0]),
        "robust_sd_y_m": float(mad[1]),
        "robust_sd_theta_deg": float(np.degrees(mad[2])),
        "rms_x_m": float(np.sqrt(np.mean(e[:, 0] ** 2))),
        "rms_y_m": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "rms_theta_deg": float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2)))),
        "p99_xy_m": float(np.percentile(dist, 99)),
        "p99_theta_deg": float(np.percentile(turn, 99)),
        "gross_share": float(np.mean((dist > 0.1) | (turn > 2.0))),
    }


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| building | poses checked | robust σ x cm | robust σ y cm | robust σ θ ° | RMS x cm |"
        " RMS y cm | RMS θ ° | p99 xy cm | p99 θ ° | gross (> 10 cm or > 2°) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['building']} | {r['poses']} | {100 * r['robust_sd_x_m']:.1f} |"
            f" {100 * r['robust_sd_y_m']:.1f} | {r['robust_sd_theta_deg']:.2f} |"
            f" {100 * r['rms_x_m']:.1f} | {100 * r['rms_y_m']:.1f} | {r['rms_theta_deg']:.2f} |"
            f" {100 * r['p99_xy_m']:.1f} | {r['p99_theta_deg']:.2f} |"
            f" {100 * r['gross_share']:.1f}% |"
        )
    return "\n".join(lines)


def main() -> None:
    from buildings import BUILDINGS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = os.environ.get("LINESLAM_DATA", str(Path(__file__).parents[2] / "shared/data"))
    parser.add_argument("--data", type=Path, default=Path(default_data))
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--buildings", default=",".join(b.name for b in BUILDINGS))
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--max-poses", type=int, default=600)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    try:
        os.nice(5)
    except OSError:
        pass
    rows = []
    for b in BUILDINGS:
        if b.name in args.buildings.split(","):
            rows.append(
                summary(b.name, corrections(b, args.data, args.cache, args.window, args.max_poses))
            )
            print(json.dumps(rows[-1]), flush=True)
    text = table(rows)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
