"""Rerun recordings of a run (.rrd), to scrub through afterwards in the Rerun viewer.

Per filter step, on the timelines ``step`` (sequence) and ``data_time`` (the record stamps:
a timestamp for epoch-like stamps, else a duration), under ``/world``: the scan, the extracted
lines (green matched, orange not), the association links, the line map with its ±2σ(ρ) band,
tentative and spurious features, point features with 95% ellipses, the robot with its heading
and 95% ellipse, and the estimated / odometry / true paths; under ``/metrics`` and
``/timings`` the scalar series (3σ position, map size, NEES, NIS, per-part step times).
The true map is logged once, static. The geometry comes from viz/shapes.py, so the recording
shows exactly what the video shows, without matplotlib.

rerun-sdk is an optional extra (``pip install lineslam[rerun]``), imported only when a
recording is asked for. The file is written to a partial name and renamed on close.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lineslam.errors import OutputError, require
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.viz.shapes import (
    association_links,
    band_segments,
    decimate,
    ellipse_polyline,
    ellipse_polylines,
    feature_segments,
    position_sigma,
    scan_in_world,
    tentative_segments,
    world_segments,
)

if TYPE_CHECKING:
    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import StepOutput

#: Stamps above this are seconds since the epoch (real logs); below, simulated time.
EPOCH_LIKE_S = 1e8

RGB_MAP = (31, 119, 180)
RGB_SPURIOUS = (255, 0, 255)
RGB_TENTATIVE = (148, 103, 189)
RGB_MATCHED = (44, 160, 44)
RGB_NEW = (255, 127, 14)
RGB_SCAN = (90, 90, 90)
RGB_TRUTH_MAP = (184, 184, 184)
RGB_ESTIMATE = (214, 39, 40)
RGB_ODOMETRY = (255, 127, 14)
RGB_TRUTH = (20, 20, 20)


def import_rerun() -> Any:
    """The rerun module, or a DependencyError with the install hint."""
    return require("rerun", "rerun")


def _blueprint(rr: Any) -> Any:
    """The default layout: the 2-D world on the left, metrics and timings on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/world", name="map"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/metrics", name="metrics"),
                rrb.TimeSeriesView(origin="/timings", name="step time [ms]"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunRecorder:
    """The Rerun observer: logs every step into an .rrd file."""

    def __init__(
        self,
        path: str | Path,
        truth_map: TruthMap | None = None,
        *,
        application_id: str = "lineslam",
        scan_params: LineExtractionParams | None = None,
        max_path_points: int = 500,
    ) -> None:
        rr = import_rerun()
        self._rr = rr
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise OutputError(f"{self.path}: folder {self.path.parent} does not exist")
        self._partial = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self.scan_params = scan_params
        self.max_path_points = max_path_points
        self.recording_id = str(uuid.uuid4())
        self._rec = rr.RecordingStream(application_id, recording_id=self.recording_id)
        try:
            self._rec.save(self._partial, default_blueprint=_blueprint(rr))
        except Exception as err:  # rerun raises its own error types for I/O
            raise OutputError(f"{self.path}: cannot write the recording: {err}") from err
        self._paths: dict[str, list[FloatArray]] = {"estimate": [], "odometry": [], "truth": []}
        self._labelled = False
        self.steps = 0
        self._closed = False
        if truth_map is not None:
            self._log_truth_map(truth_map)

    def _log_truth_map(self, truth_map: TruthMap) -> None:
        rr = self._rr
        if truth_map.segments.size:
            self._rec.log(
                "world/truth/map",
                rr.LineStrips2D(
                    list(truth_map.segments), colors=RGB_TRUTH_MAP, radii=0.04, draw_order=0.0
                ),
                static=True,
            )
        if truth_map.points.size:
            self._rec.log(
                "world/truth/landmarks",
                rr.Points2D(truth_map.points, colors=RGB_TRUTH_MAP, radii=0.08),
                static=True,
            )

    def _set_time(self, step: StepOutput) -> None:
        self._rec.set_time("step", sequence=step.index)
        if step.stamp > EPOCH_LIKE_S:
            self._rec.set_time("data_time", timestamp=step.stamp)
        else:
            self._rec.set_time("data_time", duration=step.stamp)

    def on_step(self, step: StepOutput) -> None:
        self._set_time(step)
        self.steps += 1
        obs = step.observations
        if obs is not None and obs.truth_ids is not None:
            self._labelled = True
        self._log_robot(step)
        drawn, spurious = self._log_map(step)
        self._log_observations(step, drawn)
        self._log_paths(step)
        self._log_scalars(step, spurious)

    def _log_robot(self, step: StepOutput) -> None:
        rr, rec = self._rr, self._rec
        pose, cov = step.pose, step.pose_covariance
        rec.log("world/robot/position", rr.Points2D([pose[:2]], colors=RGB_ESTIMATE, radii=0.06))
        heading = 0.4 * np.array([np.cos(pose[2]), np.sin(pose[2])])
        rec.log(
            "world/robot/heading",
            rr.Arrows2D(origins=[pose[:2]], vectors=[heading], colors=RGB_ESTIMATE),
        )
        rec.log(
            "world/robot/ellipse_95",
            rr.LineStrips2D([ellipse_polyline(pose[:2], cov[:2, :2])], colors=RGB_ESTIMATE),
        )

    def _log_map(self, step: StepOutput) -> tuple[FloatArray, np.ndarray]:
        """The map's lines, bands, tentative lines and points; returns the drawn segments of
        every feature and which lines are spurious."""
        rr, rec = self._rr, self._rec
        pose, m = step.pose, step.map
        lines = m.kinds == FeatureKind.LINE
        drawn = feature_segments(m.kinds, m.values, m.extents)
        line_segs = drawn[lines]
        ids = m.ids[lines]
        spurious = (m.truth_ids[lines] < 0) if self._labelled else np.zeros(len(ids), dtype=bool)
        colors = np.where(spurious[:, None], RGB_SPURIOUS, RGB_MAP).astype(np.uint8)
        rec.log(
            "world/map/lines",
            rr.LineStrips2D(
                list(line_segs),
                colors=colors,
                radii=0.025,
                labels=[f"#{i}" for i in ids],
                show_labels=False,
                draw_order=10.0,
            ),
        )
        rec.log(
            "world/map/uncertainty",
            rr.LineStrips2D(
                list(band_segments(line_segs, m.values[lines], m.covariances[lines])),
                colors=RGB_MAP,
                radii=0.006,
            ),
        )
        rec.log(
            "world/map/tentative",
            rr.LineStrips2D(list(tentative_segments(m.tentative, pose)), colors=RGB_TENTATIVE),
        )
        pts = ~lines
        if pts.any() or self.steps == 1:
            rec.log(
                "world/map/points",
                rr.Points2D(
                    m.values[pts], colors=RGB_MAP, radii=0.06, labels=[f"#{i}" for i in m.ids[pts]]
                ),
            )
            rec.log(
                "world/map/point_ellipses",
                rr.LineStrips2D(list(ellipse_polylines(m.values[pts], m.covariances[pts]))),
            )
        return drawn, spurious

    def _log_observations(self, step: StepOutput, drawn: FloatArray) -> None:
        rr, rec = self._rr, self._rec
        pose, m, obs = step.pose, step.map, step.observations
        n_lines = 0 if obs is None else len(obs)
        obs_world = np.zeros((0, 2, 2)) if obs is None else world_segments(pose, obs.endpoints)
        line_assoc = step.associations[step.associations[:, 0] < n_lines]
        links, matched = association_links(obs_world, line_assoc, m.ids, drawn)
        is_matched = np.zeros(n_lines, dtype=bool)
        is_matched[matched] = True
        rec.log(
            "world/observations",
            rr.LineStrips2D(
                list(obs_world),
                colors=np.where(is_matched[:, None], RGB_MATCHED, RGB_NEW).astype(np.uint8),
                radii=0.04,
                draw_order=20.0,
            ),
        )
        rec.log(
            "world/associations",
            rr.LineStrips2D(list(links), colors=RGB_MATCHED, radii=0.01, draw_order=21.0),
        )
        rec.log("world/scan", rr.Points2D(self._scan_world(step), colors=RGB_SCAN, radii=0.02))

    def _log_paths(self, step: StepOutput) -> None:
        rr, rec = self._rr, self._rec
        pose = step.pose
        self._paths["estimate"].append(pose[:2].copy())
        self._paths["odometry"].append(step.odometry_pose[:2].copy())
        if step.truth_pose is not None:
            self._paths["truth"].append(step.truth_pose[:2].copy())
        for name, color in (
            ("estimate", RGB_ESTIMATE),
            ("odometry", RGB_ODOMETRY),
            ("truth", RGB_TRUTH),
        ):
            path = self._paths[name]
            if len(path) >= 2:
                rec.log(
                    f"world/paths/{name}",
                    rr.LineStrips2D(
                        [decimate(np.asarray(path), self.max_path_points)],
                        colors=color,
                        radii=0.015,
                    ),
                )

    def _log_scalars(self, step: StepOutput, spurious: np.ndarray) -> None:
        rr, rec = self._rr, self._rec
        pose, cov, m = step.pose, step.pose_covariance, step.map
        rec.log("metrics/position_3sigma_m", rr.Scalars(3.0 * position_sigma(cov)))
        rec.log("metrics/features", rr.Scalars(float(len(m))))
        rec.log("metrics/tentative", rr.Scalars(float(len(m.tentative))))
        if self._labelled:
            rec.log("metrics/spurious", rr.Scalars(float(np.count_nonzero(spurious))))
        if step.truth_pose is not None:
            err = float(np.hypot(*(pose[:2] - step.truth_pose[:2])))
            rec.log("metrics/position_error_m", rr.Scalars(err))
        if np.isfinite(step.nees):
            rec.log("metrics/nees", rr.Scalars(step.nees))
        if np.isfinite(step.nis) and step.nis_dof > 0:
            rec.log("metrics/nis_per_dof", rr.Scalars(step.nis / step.nis_dof))
        for key, seconds in step.timings.items():
            rec.log(f"timings/{key}", rr.Scalars(1e3 * seconds))

    def _scan_world(self, step: StepOutput) -> FloatArray:
        return scan_in_world(step.scan, step.pose, self.scan_params)

    def close(self) -> Path | None:
        """Flush, close the file and move it into place."""
        if self._closed:
            return self.path
        self._closed = True
        self._rec.flush()
        self._rec.disconnect()
        try:
            os.replace(self._partial, self.path)
        except OSError as err:
            raise OutputError(f"{self.path}: cannot write the recording: {err}") from err
        return self.path

    def abort(self) -> None:
        self._closed = True
        self._rec.disconnect()
        self._partial.unlink(missing_ok=True)

    def describe(self) -> str:
        size = self.path.stat().st_size if self.path.exists() else 0
        return f"{self.steps} steps, {size / 1e6:.1f} MB; open with: rerun {self.path}"


def recording_summary(path: str | Path) -> dict[str, int]:
    """Rows per entity of an .rrd file, read back with rerun's own reader (rerun.chunk)."""
    import_rerun()
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).store()
    rows: dict[str, int] = {}
    for line in store.summary().splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1].startswith("rows="):
            rows[parts[0]] = rows.get(parts[0], 0) + int(parts[1].removeprefix("rows="))
    return rows
