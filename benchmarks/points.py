"""Point landmarks with and without ids (issue 14): Victoria Park and MRCLAM 6, one table.

For each dataset the source's recommended profile is used; the "known" row pairs sightings by
their ids (``association.known``), the other rows associate by geometry with the method named.
Victoria Park has no ground truth: its trajectories are compared (SE(2)-aligned ATE) with the
known-association run of the same invocation. MRCLAM rows give the ATE against Vicon, its ratio
to the known-association run's, and the pairings judged against the barcodes (a pairing is
wrong when the feature was created from another landmark's sighting).

    PYTHONPATH=src python benchmarks/points.py [--data ../shared/data] [--robots 1,2,3,4,5]
        [--methods nn,jcbb] [--set points.min_observations=3 ...] [--skip-victoria]

Victoria Park without ids needs wider odometry gates than the file's covariance: the source's
profile for runs without ids scales it by 5 (``source.victoria_odometry_sigma_scale``; the known
row keeps the file's covariance; see sources/recommended.py).

Targets (issue 14): Victoria Park ≤ 180 features, ≤ 3 m from the known run, ≤ 30 s; MRCLAM
robots 1–5 ≤ 10% wrong pairings and ATE ≤ 1.2× the known run's.

Pairings are judged against the label of the sighting that created the feature ("wrong"); the
column "by majority" judges them against the label most of the feature's pairings carry (a
feature made from one landmark's sighting that ends up standing for its neighbour is wrong by
the first count on every later pairing, right by the second). "blended": ambiguous sightings
that updated the robot against their candidate set without a pairing (points.ambiguous_update;
counted neither as pairings nor as wrong).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import yaml

from lineslam.config import merge_overrides
from lineslam.configure import layered_config
from lineslam.evaluate import ate_rmse_aligned, run_metrics
from lineslam.jobs.runner import run_source


def _overrides(pairs: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in pairs:
        key, _, value = item.partition("=")
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = yaml.safe_load(value)
    return out


def _run(path: Path, kind: str, overrides: dict[str, Any]) -> tuple[Any, dict[str, Any], float]:
    config = layered_config(kind, overrides=overrides)
    t0 = time.perf_counter()
    result = run_source(path, kind, config)
    return result, run_metrics(result), time.perf_counter() - t0


def _share(part: int, total: int) -> str:
    return f"{part} ({part / max(total, 1):.0%})"


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=Path(os.environ.get("LINESLAM_DATA", "../shared/data"))
    )
    parser.add_argument("--robots", default="1,2,3,4,5")
    parser.add_argument("--methods", default="nn,jcbb")
    parser.add_argument("--set", action="append", default=[], help="override for unknown rows")
    parser.add_argument(
        "--set-all", action="append", default=[], help="override for MRCLAM rows, known too"
    )
    parser.add_argument("--skip-victoria", action="store_true")
    args = parser.parse_args()
    extra = _overrides(args.set)
    every = _overrides(args.set_all)
    methods = [m for m in args.methods.split(",") if m]
    lines = [
        _row(
            "run",
            "features (true)",
            "trajectory",
            "pairings wrong / all",
            "by majority",
            "blended",
            "time",
        ),
        _row("---", "---", "---", "---", "---", "---", "---"),
    ]
    if not args.skip_victoria:
        vp = args.data / "victoria-park" / "victoria_park.txt"
        ref, m, dt = _run(vp, "victoria", {"association": {"known": True}})
        lines.append(
            _row(
                "Victoria Park, known",
                f"{m['features']} (151)",
                "reference",
                "—",
                "—",
                "—",
                f"{dt:.0f} s",
            )
        )
        for method in methods:
            ov = merge_overrides({"association": {"known": False, "method": method}}, extra)
            r, m, dt = _run(vp, "victoria", ov)
            ate = ate_rmse_aligned(r.poses, ref.poses)
            odo = ate_rmse_aligned(r.odometry_poses, ref.poses)
            a = r.associations
            lines.append(
                _row(
                    f"Victoria Park, unknown, {method}",
                    f"{m['features']} (151)",
                    f"{ate:.2f} m from known (odometry {odo:.1f} m)",
                    f"{a.wrong} / {a.correct + a.wrong}",
                    _share(a.wrong_by_majority, a.correct + a.wrong),
                    a.blended,
                    f"{dt:.0f} s",
                )
            )
            print(lines[-1], flush=True)
    folder = args.data / "mrclam" / "MRCLAM_Dataset6"
    for robot in (int(v) for v in args.robots.split(",") if v):
        src = merge_overrides({"source": {"robot": robot}}, every)
        _, known, dt = _run(
            folder, "mrclam", merge_overrides(src, {"association": {"known": True}})
        )
        k_ate = known["ate_rmse_m"]
        lines.append(
            _row(
                f"MRCLAM 6 robot {robot}, known",
                f"{known['features']} (15)",
                f"{k_ate:.3f} m ATE",
                "—",
                "—",
                "—",
                f"{dt:.0f} s",
            )
        )
        print(lines[-1], flush=True)
        for method in methods:
            ov = merge_overrides(merge_overrides(src, {"association": {"method": method}}), extra)
            r, m, dt = _run(folder, "mrclam", ov)
            a = r.associations
            total = a.correct + a.wrong
            lines.append(
                _row(
                    f"MRCLAM 6 robot {robot}, unknown, {method}",
                    f"{m['features']} (15)",
                    f"{m['ate_rmse_m']:.3f} m ({m['ate_rmse_m'] / k_ate:.2f}× known)",
                    f"{a.wrong} / {total} ({a.wrong / max(total, 1):.0%})",
                    _share(a.wrong_by_majority, total),
                    a.blended,
                    f"{dt:.0f} s",
                )
            )
            print(lines[-1], flush=True)
    print()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
