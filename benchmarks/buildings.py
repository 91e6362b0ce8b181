"""Accuracy over buildings: the default config on every development building, three ways.

    python benchmarks/buildings.py [--data DIR] [--buildings orebro,csail] [--max-scans N]
        [--jobs 2] [--out DIR] [--set motion.model=icp ...] [--json FILE]
        [--reference-sigma XY_M,THETA_DEG]

For each building: wheel odometry only (``motion.model odometry``, stage predict), the motion
input alone (the default motion model, stage predict: its dead reckoning) and SLAM (default).
Columns: SE(2)-aligned ATE (m); RPE over 10 m of reference path (m, deg); the share of steps
whose pose NEES against the reference lies inside the 99% χ²(3) bound (unaligned: the
reference anchored at the run's first pose, which the drift logs share with the reference);
features; duplicate walls (lines within 2σ of each other whose extents overlap, as a share of
the map's lines; ``dup+`` adds a σ floor of 0.1 m / 2° so overconfident copies show too;
``dup joint`` takes the σ of the two lines' separation, Pa + Pb − Pab − Pba, instead of the
marginals' Pa + Pb: two lines placed from nearby poses share the pose's error; ``dup ref``
trusts neither the filter's map nor its σ: each line's own sightings placed by the reference
poses, two lines within 5 cm and 1° of each other whose placed segments overlap are one wall,
evaluate.reference_duplicates — the reference's own error is ≤ 2.6 cm / 0.46° per pose); loop
closures (associations to a line last seen more than 30 s before); copies fused into an older
line (``association.fuse``, slam/fuse.py); run time. Intel adds
Kümmerle's relation error (m). The references are grid-SLAM results, not truth: on Intel
GMapping's own relation error is 0.036 m.

``--reference-sigma XY_M,THETA_DEG`` adds the reference's own error to the NEES (two more
columns, ``+ref``; the plain ones are kept): each reference pose is taken to carry independent
jitter of that σ, so the anchored reference's covariance is the pose's jitter plus the anchor's
(its heading error swinging the path about the first pose: evaluate.anchored_reference_covariance).
The development references' jitter measured by benchmarks/motion_calibration.py is about
1.2 cm and 0.2–0.3° per pose (fitted jointly with the matcher's covariance over windows of
1–64 steps; three-cornered hat with two matchers: 1–2.5 cm, 0.14–0.5° per increment).
``--reference-sigma revisits`` takes each building's own value measured at loop scale by
benchmarks/reference_revisits.py (:data:`REVISIT_SIGMA`): scans taken at the same place at
different times (≥ 30 m of path apart) registered against each other from the reference's
relative pose. Their robust σ / √2 bounds the per-pose error from above (it keeps the
registration's own error): 1.0–2.6 cm and 0.10–0.46°, so the reference is about as good at
loop scale as between neighbours, and 2 cm / 0.3° is within the measured range. On Intel,
Kümmerle's 21 relations over more than 10 m of path agree: the reference is off by 4.2 cm /
0.30° on them (mean), about √2 × 2 cm / 0.3°.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

WAYS = ("wheel", "motion", "slam")


@dataclass(frozen=True)
class Building:
    name: str
    log: str  # relative to the data folder
    reference: str | None = None
    relations: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)  # source options only


BUILDINGS = (
    Building("belgioioso", "radish/belgioioso-drift.clf", "radish/belgioioso-reference.tum"),
    Building("csail", "radish/csail-drift.clf", "radish/csail-reference.tum"),
    Building(
        "freiburg-campus",
        "radish/freiburg-campus-drift.clf",
        "radish/freiburg-campus-reference.tum",
    ),
    Building(
        "infinite-corridor",
        "radish/infinite-corridor-drift.clf",
        "radish/infinite-corridor-reference.tum",
    ),
    Building("orebro", "radish/orebro-drift.clf", "radish/orebro-reference.tum"),
    Building(
        "intel",
        "intel-lab/intel-raw.clf",
        "intel-lab/intel-reference.tum",
        "intel-lab/intel.relations",
    ),
    # A corrected log: the source keeps its poses as the reference and adds odometry noise.
    Building(
        "freiburg-079",
        "freiburg-079/freiburg-079-corrected.log.gz",
        overrides={"source": {"add_odometry_noise": {"seed": 7}}},
    ),
)

#: Each building's reference error per pose (σ_xy m, σ_θ deg), measured at loop scale by
#: benchmarks/reference_revisits.py (revisit registration's robust σ / √2, an upper bound).
REVISIT_SIGMA: dict[str, tuple[float, float]] = {
    "belgioioso": (0.010, 0.32),
    "csail": (0.022, 0.27),
    "freiburg-campus": (0.016, 0.10),
    "infinite-corridor": (0.025, 0.24),
    "orebro": (0.026, 0.40),
    "intel": (0.014, 0.24),
    "freiburg-079": (0.019, 0.46),
}

WAY_OVERRIDES: dict[str, dict[str, Any]] = {
    "wheel": {"stage": "predict", "motion": {"model": "odometry"}},
    "motion": {"stage": "predict"},
    "slam": {},
}


def _parse_set(items: list[str]) -> dict[str, Any]:
    import yaml

    from lineslam.config import merge_overrides

    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        node: dict[str, Any] = {}
        cursor = node
        parts = key.split(".")
        for part in parts[:-1]:
            cursor = cursor.setdefault(part, {})
        cursor[parts[-1]] = yaml.safe_load(value)
        out = merge_overrides(out, node)
    return out


#: The reference's own error: (σ_xy m, σ_θ deg), "revisits" (:data:`REVISIT_SIGMA`) or None.
ReferenceSigma = tuple[float, float] | str | None
Task = tuple[Building, str, Path, dict[str, Any], int | None, Path | None, ReferenceSigma]


def run_one(task: Task) -> dict:
    """One building, one way: the metrics row (runs in a worker process)."""
    import numpy as np

    from lineslam.config import load_config, merge_overrides
    from lineslam.evaluate import (
        LineSightings,
        LoopClosureCounter,
        anchor_to_start,
        ate_rmse_aligned,
        duplicate_fraction,
        duplicate_walls,
        interpolate_poses,
        nees_inside_fraction,
        reference_duplicates,
        relation_errors,
        rpe_over_distance,
        truth_at_steps,
    )
    from lineslam.jobs.runner import run_source_tracked
    from lineslam.sources import guess_kind
    from lineslam.sources.recommended import recommended_config
    from lineslam.sources.tum import read_relations, read_tum

    building, way, data, extra, max_scans, out_dir, sigma_option = task
    reference_sigma = REVISIT_SIGMA[building.name] if sigma_option == "revisits" else sigma_option
    assert not isinstance(reference_sigma, str)
    try:
        # Once per process: os.nice adds up, and a worker runs several tasks.
        if os.nice(0) < 5:
            os.nice(5 - os.nice(0))
    except OSError:
        pass
    path = data / building.log
    kind = guess_kind(path)
    overrides = merge_overrides(building.overrides, WAY_OVERRIDES[way])
    overrides = merge_overrides(overrides, extra)
    if max_scans is not None:
        overrides = merge_overrides(overrides, {"source": {"max_scans": max_scans}})
    config = load_config(None, overrides, base=recommended_config(kind, path))
    counter = LoopClosureCounter(30.0)
    fused: list[int] = []
    sightings = LineSightings()

    def on_step(step: Any) -> None:
        counter.add(step.stamp, step.associations[:, 1])
        fused.extend(step.fused_feature_ids)
        sightings.add(step)

    started = time.perf_counter()
    result, tracks = run_source_tracked(path, kind, config, on_step=on_step)
    elapsed = time.perf_counter() - started
    poses = result.poses if way == "slam" else result.odometry_poses
    if building.reference is not None:
        stamps, ref_poses = read_tum(data / building.reference)
        ref = interpolate_poses(stamps, ref_poses, result.stamps, max_gap_s=1.0)
    else:
        ref = truth_at_steps(result)
    anchored = anchor_to_start(ref, result.poses[0])
    row: dict[str, Any] = {
        "building": building.name,
        "way": way,
        "steps": result.steps,
        "ate_m": ate_rmse_aligned(poses, ref),
        **rpe_over_distance(poses, ref, 10.0),
        **nees_inside_fraction(result.poses, result.covariances, anchored, 0.99),
        **_nees_with_reference(result, anchored, reference_sigma),
        "features": len(result.map),
        "duplicates": duplicate_fraction(result.map, duplicate_walls(result.map, 2.0)),
        "duplicates_floor": duplicate_fraction(
            result.map, duplicate_walls(result.map, 2.0, floor=(0.1, np.deg2rad(2.0)))
        ),
        "duplicates_joint": duplicate_fraction(
            result.map, duplicate_walls(result.map, 2.0, joint=True)
        ),
        "duplicates_ref": duplicate_fraction(
            result.map, reference_duplicates(result.map, sightings.by_feature, ref)
        ),
        "loop_closures": counter.closures,
        "loop_closure_steps": counter.steps,
        "fused": len(fused),
        "time_s": elapsed,
    }
    if building.relations is not None:
        rel = read_relations(data / building.relations)
        table = np.column_stack([rel.t1, rel.t2, rel.delta])
        row["relation_m"] = relation_errors(result.stamps, poses, table)["trans_mean_m"]
    if out_dir is not None and way == "slam":
        from lineslam.evaluate import run_metrics
        from lineslam.output import write_results

        reference = None if building.reference is None else (stamps, ref_poses)
        metrics = run_metrics(result, tracks) | row
        write_results(result, out_dir / building.name, metrics, True, reference, tracks)
    return row


def _nees_with_reference(
    result: Any, anchored: Any, sigma: tuple[float, float] | None
) -> dict[str, Any]:
    """The NEES columns with the reference's own error counted in (empty without ``sigma``)."""
    import numpy as np

    from lineslam.evaluate import anchored_reference_covariance, nees_inside_fraction

    if sigma is None:
        return {}
    ref_cov = anchored_reference_covariance(anchored, sigma[0], float(np.deg2rad(sigma[1])))
    out = nees_inside_fraction(result.poses, result.covariances, anchored, 0.99, ref_cov)
    return {
        "inside_fraction_ref": out["inside_fraction"],
        "mean_nees_ref": out["mean_nees"],
        "reference_sigma": list(sigma),
    }


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return "nan" if value != value else f"{value:.{digits}g}"
    return str(value)


def _fmt_sigma(sigma: list[float] | None) -> str:
    return "—" if sigma is None else f"{100 * sigma[0]:.1f} / {sigma[1]:.2f}"


def table(rows: list[dict[str, Any]]) -> str:
    """One markdown table: a row per building and way."""
    with_ref = any("inside_fraction_ref" in r for r in rows)
    ref_head = " NEES≤99% +ref | mean NEES +ref | ref σ cm / ° |" if with_ref else ""
    head = (
        "| building | way | ATE m | RPE10 m | RPE10 ° | NEES≤99% | mean NEES |"
        + ref_head
        + " features | dup | dup+ | dup joint | dup ref | loops | fused | rel m | time s |"
    )
    lines = [head, "|" + "|".join("---" for _ in range(head.count("|") - 1)) + "|"]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                [
                    r["building"],
                    r["way"],
                    _fmt(r["ate_m"]),
                    _fmt(r["rpe_trans_m"]),
                    _fmt(r["rpe_rot_deg"]),
                    _fmt(r["inside_fraction"], 2),
                    _fmt(r["mean_nees"]),
                    *(
                        [
                            _fmt(r.get("inside_fraction_ref"), 2),
                            _fmt(r.get("mean_nees_ref")),
                            _fmt_sigma(r.get("reference_sigma")),
                        ]
                        if with_ref
                        else []
                    ),
                    _fmt(r["features"]),
                    _fmt(r["duplicates"], 2),
                    _fmt(r["duplicates_floor"], 2),
                    _fmt(r.get("duplicates_joint"), 2),
                    _fmt(r.get("duplicates_ref"), 2),
                    _fmt(r["loop_closures"]),
                    _fmt(r.get("fused")),
                    _fmt(r.get("relation_m")),
                    _fmt(r["time_s"], 3),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = os.environ.get("LINESLAM_DATA", str(Path(__file__).parents[2] / "shared/data"))
    parser.add_argument("--data", type=Path, default=Path(default_data))
    parser.add_argument("--buildings", default=",".join(b.name for b in BUILDINGS))
    parser.add_argument("--ways", default=",".join(WAYS))
    parser.add_argument("--max-scans", type=int, default=None)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="write each SLAM run's folder")
    parser.add_argument("--set", action="append", default=[], help="config key=value")
    parser.add_argument("--json", type=Path, default=None, help="write the rows as JSON")
    parser.add_argument(
        "--reference-sigma",
        default=None,
        help="XY_M,THETA_DEG: the reference's own per-pose error, added to the NEES (+ref "
        "columns); 'revisits': each building's measured value (REVISIT_SIGMA)",
    )
    args = parser.parse_args()
    chosen = [b for b in BUILDINGS if b.name in args.buildings.split(",")]
    ways = [w for w in WAYS if w in args.ways.split(",")]
    extra = _parse_set(args.set)
    reference_sigma: ReferenceSigma = args.reference_sigma
    if args.reference_sigma not in (None, "revisits"):
        xy, theta = (float(v) for v in args.reference_sigma.split(","))
        reference_sigma = (xy, theta)
    tasks: list[Task] = [
        (b, w, args.data, extra, args.max_scans, args.out, reference_sigma)
        for b in chosen
        for w in ways
    ]
    if args.jobs > 1:
        from multiprocessing import get_context

        with get_context("spawn").Pool(args.jobs) as pool:
            rows = pool.map(run_one, tasks, chunksize=1)
    else:
        rows = [run_one(t) for t in tasks]
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
