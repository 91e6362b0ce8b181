"""The results folder of a run: TUM trajectories, map.json, config.yaml, metrics.json, PNG plots.

Every file is written atomically (whole or not at all); metrics.json is written last but one,
before the plots, so an interrupted plotting step still leaves the numbers.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lineslam.config import dump_config
from lineslam.evaluate import truth_at_steps
from lineslam.features.base import FeatureKind
from lineslam.files import atomic_write, prepare_folder
from lineslam.slam.telemetry import MapSnapshot, Result
from lineslam.sources.tum import write_tum


def map_to_json(snapshot: MapSnapshot) -> dict[str, Any]:
    """The map as plain data: each feature's value, covariance, observed extent and count."""
    features = []
    for i in range(len(snapshot)):
        kind = FeatureKind(int(snapshot.kinds[i]))
        value = snapshot.values[i]
        entry: dict[str, Any] = {"id": int(snapshot.ids[i]), "kind": kind.name.lower()}
        if kind == FeatureKind.LINE:
            entry["rho_m"] = float(value[0])
            entry["phi_rad"] = float(value[1])
            ext = snapshot.extents[i]
            entry["extent"] = ext.tolist() if np.all(np.isfinite(ext)) else None
        else:
            entry["x_m"] = float(value[0])
            entry["y_m"] = float(value[1])
        entry["covariance"] = snapshot.covariances[i].tolist()
        entry["observed"] = int(snapshot.observed[i])
        if snapshot.truth_ids[i] >= 0:
            entry["truth_id"] = int(snapshot.truth_ids[i])
        features.append(entry)
    return {"frame": "map", "features": features}


def write_json(path: Path, data: dict[str, Any]) -> Path:
    return atomic_write(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def write_results(
    result: Result, out_dir: str | Path, metrics: dict[str, Any], plots: bool = True
) -> list[Path]:
    """Write the whole results folder; returns the files written."""
    out = prepare_folder(out_dir)
    written = [
        write_tum(out / "trajectory.tum", result.stamps, result.poses),
        write_tum(out / "odometry.tum", result.stamps, result.odometry_poses),
    ]
    truth = truth_at_steps(result)
    known = np.all(np.isfinite(truth), axis=1)
    if known.any():
        written.append(write_tum(out / "truth.tum", result.stamps[known], truth[known]))
    written.append(write_json(out / "map.json", map_to_json(result.map)))
    written.append(atomic_write(out / "config.yaml", dump_config(result.config)))
    written.append(write_json(out / "metrics.json", metrics))
    if plots:
        from lineslam.viz.plots import write_run_plots

        written += write_run_plots(result, out)
    return written
