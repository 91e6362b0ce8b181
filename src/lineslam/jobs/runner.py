"""Run a source end to end and write its results folder: the job behind `lineslam run`.

``run`` drives every record of a source through the filter (lineslam.slam.step.Slam) and
returns its Result; it decides what the filter is told about the source (front end, the line
observer's limits), so the filter itself never reads the simulator's settings. Kept apart from
the filter so the core stays free of files and terminals; the CLI, the `stages` command and the
sweeps all call ``run_and_write``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lineslam.config import Config
from lineslam.evaluate import ate_rmse_aligned, interpolate_poses, relation_errors, run_metrics
from lineslam.features.base import FloatArray
from lineslam.output import write_results
from lineslam.records import Record, TruthMap
from lineslam.slam.map import ObserverLimits
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import Result, StepOutput
from lineslam.sources import open_source

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

    from rich.console import Console


def resolve_frontend(config: Config, source_kind: str) -> str:
    """'auto' means: the simulator's direct line observations, else lines extracted from scans."""
    if config.frontend != "auto":
        return config.frontend
    if source_kind == "sim" and config.sim.observations:
        return "lines"
    return "scan"


def observer_limits(config: Config, frontend: str) -> ObserverLimits:
    """The line observer's own limits: the simulator's ("lines"), or the extractor's."""
    if frontend == "lines":
        return ObserverLimits(config.sim.min_length_m, config.sim.min_points)
    return ObserverLimits(config.extraction.min_length_m, config.extraction.min_points)


def slam_for(
    config: Config,
    source_kind: str,
    truth_map: TruthMap | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
) -> Slam:
    """The filter set up for a kind of source: its front end and its line observer's limits."""
    frontend = resolve_frontend(config, source_kind)
    return Slam(
        config,
        truth_map=truth_map,
        frontend=frontend,
        on_step=on_step,
        observer=observer_limits(config, frontend),
    )


def run(
    source: Iterable[Record],
    config: Config,
    *,
    source_kind: str = "sim",
    truth_map: TruthMap | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
    source_name: str = "",
) -> Result:
    """Run the filter over every record of ``source`` and return the Result.

    ``on_step`` is called after every filter step (progress bars, viewers, recorders). If it
    raises KeyboardInterrupt the run stops and the Result of the steps so far is returned.
    """
    slam = slam_for(
        config,
        source_kind,
        truth_map=truth_map if truth_map is not None else getattr(source, "truth_map", None),
        on_step=on_step,
    )
    interrupted = False
    try:
        for record in source:
            slam.process(record)
        slam.flush()
    except KeyboardInterrupt:
        interrupted = True
    result = slam.result(source_name or getattr(source, "name", ""))
    result.interrupted = interrupted
    return result


@dataclass
class RunSummary:
    """What `lineslam run` reports: the key metrics and where the files went."""

    out_dir: Path
    metrics: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False

    def __rich__(self) -> Any:
        from rich.table import Table

        table = Table(title=f"lineslam results → {self.out_dir}", show_header=False)
        keys = [
            "steps",
            "features",
            "truth_features",
            "truth_landmarks",
            "ate_rmse_m",
            "odometry_ate_rmse_m",
            "reference_ate_rmse_m",
            "odometry_reference_ate_rmse_m",
            "map_rmse_rho_m",
            "map_rmse_phi_deg",
            "map_rmse_m",
            "anees",
            "runtime_s",
            "realtime_factor",
        ]
        for key in keys:
            if key in self.metrics and self.metrics[key] is not None:
                value = self.metrics[key]
                table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
        for key in ("associations", "relations", "odometry_relations"):
            if key in self.metrics:
                table.add_row(
                    key,
                    ", ".join(
                        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in self.metrics[key].items()
                    ),
                )
        if self.interrupted:
            table.add_row("interrupted", "yes: results hold the steps done so far")
        return table


@dataclass(frozen=True)
class References:
    """A reference trajectory and/or relations, read before a run so a bad file fails fast."""

    stamps: FloatArray | None = None
    poses: FloatArray | None = None
    relations: FloatArray | None = None  # (k, 5): t1, t2, dx, dy, dθ

    @classmethod
    def load(cls, reference: Path | None, relations: Path | None) -> References:
        from lineslam.sources.tum import read_relations, read_tum

        stamps = poses = table = None
        if reference is not None:
            stamps, poses = read_tum(reference)
        if relations is not None:
            rel = read_relations(relations)
            table = np.column_stack([rel.t1, rel.t2, rel.delta])
        return cls(stamps, poses, table)

    def metrics(self, result: Result) -> dict[str, Any]:
        """Aligned ATE against the reference and Kümmerle's relation errors."""
        out: dict[str, Any] = {}
        if self.stamps is not None and self.poses is not None:
            ref = interpolate_poses(self.stamps, self.poses, result.stamps, max_gap_s=1.0)
            out["reference_ate_rmse_m"] = ate_rmse_aligned(result.poses, ref)
            out["odometry_reference_ate_rmse_m"] = ate_rmse_aligned(result.odometry_poses, ref)
        if self.relations is not None:
            rel = self.relations
            out["relations"] = relation_errors(result.stamps, result.poses, rel)
            out["odometry_relations"] = relation_errors(result.stamps, result.odometry_poses, rel)
        return out


def reference_metrics(
    result: Result, reference: Path | None, relations: Path | None
) -> dict[str, Any]:
    """Metrics against a reference trajectory file (aligned ATE) and a relations file."""
    return References.load(reference, relations).metrics(result)


def run_source(
    source_path: Path | None,
    kind: str,
    config: Config,
    on_step: Callable[[StepOutput], None] | None = None,
) -> Result:
    """Open a source and run the filter over it (no files)."""
    with open_source(source_path, config.source, config.sim) as source:
        return run(
            source,
            config,
            source_kind=kind,
            on_step=on_step,
            source_name=getattr(source, "name", kind),
        )


def run_and_write(
    source_path: Path | None,
    kind: str,
    config: Config,
    out_dir: Path,
    *,
    reference: Path | None = None,
    relations: Path | None = None,
    progress: bool = False,
    console: Console | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
) -> RunSummary:
    """Run and write the results folder. Ctrl-C stops the run and still writes what it has.

    The reference and relations files are read first: a bad one fails before the run.
    """
    references = References.load(reference, relations)
    callbacks: list[Callable[[StepOutput], None]] = [] if on_step is None else [on_step]
    bar = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(
            TextColumn("[bold]lineslam[/] {task.description}"),
            BarColumn(),
            TextColumn("{task.completed} steps, {task.fields[features]} features"),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        )
        total = _expected_steps(kind, config)
        task = bar.add_task(kind, total=total, features=0)

        def advance(step: StepOutput) -> None:
            bar.update(task, advance=1, features=len(step.map))

        callbacks.append(advance)

    def on_each(step: StepOutput) -> None:
        for cb in callbacks:
            cb(step)

    if bar is not None:
        bar.start()
    try:
        result = run_source(source_path, kind, config, on_step=on_each)
    finally:
        if bar is not None:
            bar.stop()
    interrupted = result.interrupted
    metrics = run_metrics(result)
    metrics.update(references.metrics(result))
    files = write_results(result, out_dir, metrics, plots=config.output.plots)
    return RunSummary(out_dir, metrics, files, interrupted)


def _expected_steps(kind: str, config: Config) -> int | None:
    if kind != "sim":
        return config.source.max_scans
    from lineslam.sim.robot import default_route, step_count

    return step_count(config.sim, default_route()) + 1
