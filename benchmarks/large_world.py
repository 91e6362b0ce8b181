"""The filter's consistency at building scale on a simulated world (issue 11: filter vs model).

    PYTHONPATH=src python benchmarks/large_world.py [--seeds 8] [--offsets 0,300]
        [--length 60 --height 24 --laps 1.5] [--variants global,anchored,fej,fej+anchored]
        [--set key=value ...] [--json FILE]

A ring corridor ``length`` × ``height`` m, 3 m wide, with 0.6 m stubs every 5 m on its outer
walls (so the position along the corridor is observable), driven along its centre line. The
simulator's line sightings are exactly Gaussian with the R the filter uses: whatever
inconsistency is left is the estimator's own (its parametrization and linearization), not a
model error of real data. ``--offsets``: world and route moved by (D, D), the world origin
D·√2 m from the start: a filter that does not depend on the frame gives the same rows.

Variants: ``global`` (lines as global (ρ, φ), the library default), ``anchored``
(``ekf.line_anchors``), ``fej`` (``ekf.jacobians fej``), ``fej+anchored``. Columns per variant
and offset, over the seeds: the median and smallest share of steps whose pose NEES against the
truth lies inside the 99% χ²(3) bound, the median of the runs' mean NEES (3 when consistent),
the median position error and σ (m).

Measured (session 6, 8 seeds, 60 × 24 m, 1.5 laps, 1,544 steps; median / min share, mean NEES):
global 0.79 / 0.53, 7.0; anchored 0.99 / 0.96, 3.3; fej 0.82 / 0.50, 7.0; fej+anchored 0.99 /
0.96, 3.2. With the origin 424 m away (offset 300): global 0.20, 47; fej 0.07, 1,110 (final
error 0.49 m); anchored and fej+anchored unchanged (0.99, 3.3 / 3.2). 150 × 60 m (4 seeds):
global 0.21, 59; anchored 0.98 (one seed 0.28), 3.5; fej 0.11, 547; fej+anchored 0.99 / 0.98,
2.9. With the lines extracted from simulated scans (``--set sim.scans=true --set
sim.observations=false``, 60 × 24 m, 4 seeds): global 0.60 / 0.46, 9.6; anchored 0.88 / 0.84,
4.6; fej 0.70 / 0.35, 29; fej+anchored 0.92 / 0.87, 4.0.

The end-beam trim (session 7, 8 seeds, extracted lines, ``--offsets 0``; median / min share,
mean NEES, wrong pairings summed over the seeds), without → with ``--set
extraction.end_trim_sigmas=3``: global 0.758 / 0.464, 7.05, 137 → 0.833 / 0.521, 5.74, 4;
anchored 0.990 / 0.837, 2.96, 256 → 0.982 / 0.889, 2.99, 2; fej+anchored 0.993 / 0.872, 2.55,
340 → 0.984 / 0.898, 3.16, 2.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402 (after the thread settings, which numpy reads on import)

VARIANTS: dict[str, dict[str, Any]] = {
    "global": {},
    "anchored": {"ekf": {"line_anchors": True}},
    "fej": {"ekf": {"jacobians": "fej"}},
    "fej+anchored": {"ekf": {"jacobians": "fej", "line_anchors": True}},
}


def ring_world(length: float, height: float, width: float, offset: float) -> tuple[Any, Any]:
    """The ring corridor and its centre-line route, both moved by (offset, offset)."""
    from lineslam.sim.robot import Route
    from lineslam.sim.world import Wall, World

    o = np.array([offset, offset])

    def wall(a: tuple[float, float], b: tuple[float, float], name: str) -> Wall:
        return Wall(tuple(o + a), tuple(o + b), name)

    lo, hi_x, hi_y = width, length - width, height - width
    walls = [
        wall((0, 0), (length, 0), "outer_south"),
        wall((length, 0), (length, height), "outer_east"),
        wall((length, height), (0, height), "outer_north"),
        wall((0, height), (0, 0), "outer_west"),
        wall((lo, lo), (hi_x, lo), "inner_south"),
        wall((hi_x, lo), (hi_x, hi_y), "inner_east"),
        wall((hi_x, hi_y), (lo, hi_y), "inner_north"),
        wall((lo, hi_y), (lo, lo), "inner_west"),
    ]
    stub = 0.6  # no two stubs collinear: north ones 2.5 m along, east/west ones 2.4 m apart
    for k, x in enumerate(np.arange(5.0, length - 4.0, 5.0)):
        walls.append(wall((x, 0), (x, stub), f"stub_south_{k}"))
        walls.append(wall((x + 2.5, height), (x + 2.5, height - stub), f"stub_north_{k}"))
    for k, y in enumerate(np.arange(5.0, height - 4.0, 5.0)):
        walls.append(wall((0, y + 1.2), (stub, y + 1.2), f"stub_west_{k}"))
        walls.append(wall((length, y - 1.2), (length - stub, y - 1.2), f"stub_east_{k}"))
    radius, centre = 1.0, width / 2
    quarter = (0.5 * np.pi * radius, 1.0 / radius)
    along_x = (length - 2 * centre - 2 * radius, 0.0)
    along_y = (height - 2 * centre - 2 * radius, 0.0)
    route = Route(
        start=(offset + centre + radius, offset + centre, 0.0),
        pieces=(along_x, quarter, along_y, quarter, along_x, quarter, along_y, quarter),
    )
    return World(walls), route


def run_seed(task: tuple[dict[str, Any], float, float, float, float, int]) -> dict[str, float]:
    """One seeded run: its NEES share inside the 99% bound, mean NEES, errors and σ."""
    from scipy.stats import chi2

    from lineslam.config import Config, merge_overrides
    from lineslam.evaluate import pose_errors, step_nees, truth_at_steps
    from lineslam.jobs.montecarlo import with_seed
    from lineslam.jobs.runner import run
    from lineslam.sim import SimulatedSource

    overrides, length, height, laps, offset, seed = task
    world, route = ring_world(length, height, 3.0, offset)
    overrides = merge_overrides({"sim": {"laps": laps}}, overrides)
    base = merge_overrides(Config().model_dump(), overrides)
    config = with_seed(Config.model_validate(base), seed)
    source = SimulatedSource(config.sim, world=world, route=route)
    result = run(source, config, source_kind="sim")
    nees = step_nees(result)[1:]
    nees = nees[np.isfinite(nees)]
    err = pose_errors(result.poses, truth_at_steps(result))
    cov = result.covariances
    return {
        "inside": float(np.mean(nees <= chi2.ppf(0.99, 3))),
        "mean_nees": float(np.mean(nees)),
        "error_m": float(np.nanmedian(np.hypot(err[:, 0], err[:, 1]))),
        "sigma_m": float(np.median(np.sqrt(cov[:, 0, 0] + cov[:, 1, 1]))),
        "steps": float(result.steps),
        # Pairings of a sighting with a feature of another wall (the simulator's labels).
        "wrong": float(result.associations.wrong) if result.associations is not None else 0.0,
    }


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from buildings import _parse_set
    from lineslam.config import merge_overrides

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--offsets", default="0,300")
    parser.add_argument("--length", type=float, default=60.0)
    parser.add_argument("--height", type=float, default=24.0)
    parser.add_argument("--laps", type=float, default=1.5)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], help="config key=value")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    extra = _parse_set(args.set)
    rows: list[dict[str, Any]] = []
    print(
        "| variant | offset m | steps | NEES≤99% median | min | mean NEES | error m | σ m "
        "| wrong pairings |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for offset in (float(v) for v in args.offsets.split(",")):
        for name in args.variants.split(","):
            overrides = merge_overrides(VARIANTS[name], extra)
            tasks = [
                (overrides, args.length, args.height, args.laps, offset, s)
                for s in range(args.seeds)
            ]
            if args.jobs > 1:
                from multiprocessing import get_context

                with get_context("spawn").Pool(args.jobs) as pool:
                    runs = pool.map(run_seed, tasks, chunksize=1)
            else:
                runs = [run_seed(t) for t in tasks]
            row = {
                "variant": name,
                "offset_m": offset,
                "steps": int(runs[0]["steps"]),
                "inside_median": float(np.median([r["inside"] for r in runs])),
                "inside_min": float(min(r["inside"] for r in runs)),
                "mean_nees_median": float(np.median([r["mean_nees"] for r in runs])),
                "error_m": float(np.median([r["error_m"] for r in runs])),
                "sigma_m": float(np.median([r["sigma_m"] for r in runs])),
                "wrong_pairings": int(sum(r["wrong"] for r in runs)),
            }
            rows.append(row)
            print(
                f"| {name} | {offset:g} | {row['steps']} | {row['inside_median']:.3f} | "
                f"{row['inside_min']:.3f} | {row['mean_nees_median']:.2f} | "
                f"{row['error_m']:.3f} | {row['sigma_m']:.3f} | {row['wrong_pairings']} |",
                flush=True,
            )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
