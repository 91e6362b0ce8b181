"""The results folder of a run: TUM trajectories, map.json, config.yaml, metrics.json, PNG plots.

Every file is written atomically (whole or not at all); metrics.json is written last but one,
before the plots, so an interrupted plotting step still leaves the numbers.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from lineslam.config import dump_config
from lineslam.errors import OutputError
from lineslam.evaluate import PathTrack, dead_reckoning_tracks, truth_at_steps
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.files import atomic_write, prepare_folder
from lineslam.slam.telemetry import MapSnapshot, Result
from lineslam.sources.tum import write_tum

#: Version of the map.json layout; raised when a field changes meaning or goes away.
MAP_SCHEMA = "lineslam.map/1"
#: Version of the metrics.json layout.
METRICS_SCHEMA = "lineslam.metrics/1"

MAP_CONVENTIONS = {
    "frame": "map: the frame of the first pose (or of the truth, when the source has one)",
    "line": (
        "rho_m ≥ 0 (m), phi_rad in (−π, π] (rad): the line {p : p·(cos φ, sin φ) = ρ}, "
        "φ the direction of its normal from the map origin"
    ),
    "point": "x_m, y_m (m) in the map frame",
    "covariance": (
        "2×2 marginal covariance, row-major, in the order and units of the feature's values: "
        "lines (rho [m], phi [rad]) → [[m², m·rad], [m·rad, rad²]]; points (x [m], y [m]) → m²"
    ),
    "extent": (
        "lines only: [[x1, y1], [x2, y2]] (m, map frame), the two ends of the part of the "
        "line observed so far (the union of the segments associated with it, projected on "
        "the line); null before any segment was associated"
    ),
    "observed": "times the feature was observed (associated), including its first sighting",
    "truth_id": "simulator/dataset only: the true wall or landmark it was created from",
}


def map_to_json(snapshot: MapSnapshot, source: str = "") -> dict[str, Any]:
    """The map as plain data: each feature's value, covariance, observed extent and count,
    with the schema version, the source and the conventions (order and units of the
    covariance, the line convention, the meaning of ``extent``)."""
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
    return {
        "schema": MAP_SCHEMA,
        "source": source,
        "frame": "map",
        "conventions": MAP_CONVENTIONS,
        "features": features,
    }


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, ±inf) replaced by None.

    The rule for every JSON file lineslam writes: JSON has no NaN, and a number that could not
    be measured (an ATE without any matched pose) is ``null``, never a made-up value. Metrics
    that promise a number are computed so that they are finite; null marks "not measurable".
    numpy scalars and arrays become plain numbers and lists.
    """
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    return value


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as JSON, atomically; non-finite numbers become null (see json_safe)."""
    return atomic_write(path, json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")


#: The files of a results folder that belong to the run that wrote it (see replace_results).
MANIFEST = ".lineslam-files"
#: Result files of lineslam versions that wrote no manifest: removed when a run reuses the folder.
_LEGACY_NAMES = (
    "trajectory.tum",
    "odometry.tum",
    "truth.tum",
    "map.json",
    "config.yaml",
    "metrics.json",
    "map.png",
    "pose_error.png",
    "nees.png",
    "map_size.png",
    "step_time.png",
)


def check_out_folder(out_dir: str | Path) -> Path:
    """Create the results folder and prove it writable, before a run (not after it).

    Raises OutputError when the path is a file, cannot be created, or cannot be written.
    """
    out = prepare_folder(out_dir)
    try:
        fd, probe = tempfile.mkstemp(prefix=".lineslam-probe-", dir=out)
    except OSError as err:
        raise OutputError(f"{out}: cannot write the results here: {err.strerror or err}") from err
    os.close(fd)
    Path(probe).unlink(missing_ok=True)
    return out


def earlier_results(out_dir: str | Path) -> bool:
    """Whether ``out_dir`` holds the results of an earlier run."""
    out = Path(out_dir)
    return (out / MANIFEST).is_file() or (out / "metrics.json").is_file()


def replace_results(out: Path, staged: Path, names: list[str]) -> list[Path]:
    """Swap the lineslam files of ``out`` for the ``names`` in ``staged``, as one piece: the
    files an earlier run listed in its manifest (or, without one, lineslam's result names)
    are removed first, so no earlier run's truth.tum or nees.png stays beside the new
    results; other files in the folder are left alone. metrics.json and the manifest go last.
    """
    old: tuple[str, ...] = _LEGACY_NAMES
    manifest = out / MANIFEST
    if manifest.is_file():
        old = tuple(n for n in manifest.read_text().splitlines() if n and "/" not in n)
    try:
        for name in old:
            if name not in names:
                (out / name).unlink(missing_ok=True)
        ordered = sorted(names, key=lambda n: n == "metrics.json")
        for name in ordered:
            os.replace(staged / name, out / name)
    except OSError as err:
        raise OutputError(f"{out}: cannot write: {err.strerror or err}") from err
    atomic_write(manifest, "".join(f"{n}\n" for n in names))
    return [out / n for n in names]


def write_results(
    result: Result,
    out_dir: str | Path,
    metrics: dict[str, Any],
    plots: bool = True,
    reference: tuple[FloatArray, FloatArray] | None = None,
    tracks: list[PathTrack] | None = None,
) -> list[Path]:
    """Write the whole results folder; returns the files written.

    Everything is written into a hidden staging folder first and then swapped in with
    :func:`replace_results`, so the folder holds this run's files only, and a run that fails
    while writing leaves the earlier results as they were. Ctrl-C while plotting keeps the
    files written so far (the numbers come before the plots).
    """
    out = prepare_folder(out_dir)
    try:
        staged = Path(tempfile.mkdtemp(prefix=".lineslam-staging-", dir=out))
    except OSError as err:
        raise OutputError(f"{out}: cannot write the results: {err.strerror or err}") from err
    try:
        tracks = dead_reckoning_tracks(result, None) if tracks is None else tracks
        written = _write_files(result, staged, metrics, plots, reference, tracks)
        names = [p.name for p in written]
        return replace_results(out, staged, names)
    finally:
        shutil.rmtree(staged, ignore_errors=True)


def _write_files(
    result: Result,
    out: Path,
    metrics: dict[str, Any],
    plots: bool,
    reference: tuple[FloatArray, FloatArray] | None,
    tracks: list[PathTrack],
) -> list[Path]:
    written = [write_tum(out / "trajectory.tum", result.stamps, result.poses)]
    for track in tracks:  # odometry.tum (the wheel odometry), {model}_dead_reckoning.tum
        written.append(write_tum(out / f"{track.name}.tum", result.stamps, track.poses))
    truth = truth_at_steps(result)
    known = np.all(np.isfinite(truth), axis=1)
    if known.any():
        written.append(write_tum(out / "truth.tum", result.stamps[known], truth[known]))
    written.append(write_json(out / "map.json", map_to_json(result.map, result.source_name)))
    written.append(atomic_write(out / "config.yaml", dump_config(result.config)))
    from lineslam.evaluate import describe_metrics

    described = {"schema": METRICS_SCHEMA, **metrics, "descriptions": describe_metrics(metrics)}
    written.append(write_json(out / "metrics.json", described))
    if plots:
        from lineslam.viz.plots import write_run_plots

        try:
            written += write_run_plots(result, out, reference, tracks)
        except KeyboardInterrupt:  # keep the numbers and the plots done so far
            written += [p for p in out.glob("*.png") if p not in written]
    return written
