"""Run a source end to end and write its results folder: the job behind `lineslam run`.

``run`` drives every record of a source through the filter (lineslam.slam.step.Slam) and
returns its Result; it decides what the filter is told about the source (front end, the line
observer's limits), so the filter itself never reads the simulator's settings. Kept apart from
the filter so the core stays free of files and terminals; the CLI, the `stages` command and the
sweeps all call ``run_and_write``.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np

from lineslam.config import Config
from lineslam.errors import SourceError
from lineslam.evaluate import (
    T_MAX_DIFF_S,
    PathTrack,
    ate_rmse_aligned,
    dead_reckoning_tracks,
    match_stamps,
    matched_reference,
    relation_errors,
    run_metrics,
    wheel_odometry_at,
)
from lineslam.features.base import FloatArray
from lineslam.frontend.line_batch import batch_size, extract_lines_batch, retain_freed_memory
from lineslam.geometry import compose
from lineslam.jobs.motion_process import MotionProcess, MotionWorker, motion_process_wanted
from lineslam.output import check_out_folder, write_results
from lineslam.records import (
    MotionRecord,
    OdometryRecord,
    Record,
    ScanRecord,
    TruthMap,
)
from lineslam.slam.map import ObserverLimits
from lineslam.slam.step import Slam
from lineslam.slam.telemetry import Result, StepOutput
from lineslam.sources import Source, SourceWrapper, open_source

if TYPE_CHECKING:
    from collections.abc import Iterable
    from contextlib import AbstractContextManager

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
    config: Config | None = None,
    *,
    source_kind: str | None = None,
    truth_map: TruthMap | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
    source_name: str = "",
    reopen: Callable[[], AbstractContextManager[Iterable[Record]]] | None = None,
    motion_process: MotionProcess = "off",
) -> Result:
    """Run the filter over every record of ``source`` and return the Result.

    The kind of source (which front end, which defaults) is ``source_kind``, else the
    source's own ``kind`` (every reader of lineslam.sources names it), else "sim" for a
    bare iterable of records. ``config`` None takes the defaults recommended for that kind —
    the ones `lineslam run` applies — so ``run(open_source("intel-raw.clf"))`` extracts
    lines from the scans and matches them with ICP odometry, as the CLI does.

    ``on_step`` is called after every filter step (progress bars, viewers, recorders). If it
    raises KeyboardInterrupt the run stops and the Result of the steps so far is returned.

    ``reopen``: opens the same records again (an offline log); with it, ``motion_process``
    "on" (or "auto": see motion_process_wanted) computes the motion input in a second process
    reading them ahead of the filter (jobs/motion_process.py): the same results, in less
    wall time.
    """
    kind = source_kind or str(getattr(source, "kind", "sim"))
    if config is None:
        from lineslam.configure import layered_config

        config = layered_config(kind)
    slam = slam_for(
        config,
        kind,
        truth_map=truth_map if truth_map is not None else getattr(source, "truth_map", None),
        on_step=on_step,
    )
    slam.step_maps = on_step is not None  # no one else sees the steps' maps
    interrupted = False
    records = _lines_extracted_ahead(source, slam) if slam.frontend == "scan" else source
    worker = None
    try:
        with interrupts_between_records() as deliver:
            if reopen is not None and motion_process_wanted(motion_process, config, slam.frontend):
                worker = MotionWorker(reopen, config, slam.frontend)
                slam.motion.ahead = worker.calls()
            for record in records:
                slam.process(record)
                deliver()
            slam.flush()
            deliver()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if worker is not None:
            worker.stop()
    result = slam.result(source_name or getattr(source, "name", ""))
    result.interrupted = interrupted
    return result


@contextmanager
def interrupts_between_records() -> Iterator[Callable[[], None]]:
    """Ctrl-C (and SIGTERM, where the CLI turns it into one) waits for the record being
    processed: an interrupt in the middle of a filter step would leave the joint state half
    changed (a feature's rows added and not its bookkeeping, or the reverse), and the steps so
    far could then not be written. Yields ``deliver``: call it between records to raise the
    interrupt that came meanwhile (through the handler it was meant for). Signals whose
    handler is not Python's (SIGTERM's default ends the process) and runs off the main
    thread are left as they are."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    pending: list[tuple[int, FrameType | None]] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        pending.append((signum, frame))

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    held: dict[int, Callable[[int, FrameType | None], Any]] = {
        int(sig): handler for sig, handler in previous.items() if callable(handler)
    }
    for sig in held:
        signal.signal(sig, hold)

    def deliver() -> None:
        if pending:
            signum, frame = pending.pop(0)
            held[signum](signum, frame)

    try:
        yield deliver
    finally:
        for sig, handler in held.items():
            signal.signal(sig, handler)


def _lines_extracted_ahead(source: Iterable[Record], slam: Slam) -> Iterator[Record]:
    """The records of ``source`` in order, with the lines of each chunk of scans extracted
    together into ``slam.lines_ahead`` before the chunk's records are handed on. Offline logs
    only: it reads up to a chunk of scans ahead of the filter.
    """
    buffered: list[Record] = []
    scans: list[ScanRecord] = []
    size = 1
    for record in source:
        buffered.append(record)
        if isinstance(record, ScanRecord):
            if not scans:
                size = batch_size(int(record.ranges.shape[0]))
                if size > 1:
                    retain_freed_memory()
            scans.append(record)
            if len(scans) >= size:
                _extract_chunk(scans, slam)
                yield from buffered
                buffered, scans = [], []
    _extract_chunk(scans, slam)
    yield from buffered


def _extract_chunk(scans: list[ScanRecord], slam: Slam) -> None:
    if len(scans) < 2:
        return  # one scan: the filter extracts it as it comes
    for scan, lines in zip(scans, extract_lines_batch(scans, slam.config.extraction), strict=True):
        slam.lines_ahead[id(scan)] = (scan, lines)


@dataclass
class RunSummary:
    """What `lineslam run` reports: the key metrics and where the files went."""

    out_dir: Path
    metrics: dict[str, Any]
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False

    def __rich__(self) -> Any:
        from rich.markup import escape
        from rich.table import Table

        table = Table(title=escape(f"lineslam results → {self.out_dir}"), show_header=False)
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
        extra = [k for k in self.metrics if "_dead_reckoning_" in k and k.endswith("_m")]
        keys[keys.index("map_rmse_rho_m") : keys.index("map_rmse_rho_m")] = extra
        for key in keys:
            if key in self.metrics and self.metrics[key] is not None:
                value = self.metrics[key]
                shown = f"{value:.4g}" if isinstance(value, float) else str(value)
                table.add_row(key, escape(shown))
        relations = [k for k in self.metrics if k.endswith("relations")]
        for key in ("associations", *relations):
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
    """A reference trajectory and/or relations, read before a run so a bad file fails fast.

    Poses are matched by stamp like evo's ``--t_max_diff``: the nearest reference stamp within
    ``t_max_diff_s`` of a step's stamp.
    """

    stamps: FloatArray | None = None
    poses: FloatArray | None = None
    relations: FloatArray | None = None  # (k, 5): t1, t2, dx, dy, dθ
    t_max_diff_s: float = T_MAX_DIFF_S
    reference_path: Path | None = None
    relations_path: Path | None = None

    @classmethod
    def load(
        cls,
        reference: Path | None,
        relations: Path | None,
        t_max_diff_s: float = T_MAX_DIFF_S,
    ) -> References:
        from lineslam.sources.tum import read_relations, read_tum

        stamps = poses = table = None
        if reference is not None:
            stamps, poses = read_tum(reference)
        if relations is not None:
            rel = read_relations(relations)
            table = np.column_stack([rel.t1, rel.t2, rel.delta])
        return cls(stamps, poses, table, t_max_diff_s, reference, relations)

    @property
    def given(self) -> bool:
        return self.stamps is not None or self.relations is not None

    def check_overlap(self, run_stamps: FloatArray) -> None:
        """Raise SourceError (one line) when the reference or the relations cannot match any
        of ``run_stamps`` (the stamps the run will have): found before the run, not after."""
        t = np.asarray(run_stamps, dtype=float)
        span = f"{float(t.min())!r} … {float(t.max())!r}" if t.size else "none"
        tol = f"{self.t_max_diff_s:g} s"
        if self.stamps is not None:
            matched = int(np.count_nonzero(match_stamps(self.stamps, t, self.t_max_diff_s) >= 0))
            if matched < 2:
                raise SourceError(
                    f"{self.reference_path}: {matched} of the run's {t.size} scan stamps "
                    f"({span}) have a reference pose within {tol}; the aligned ATE needs 2 "
                    "(wrong file, or raise --t-max-diff)"
                )
        if self.relations is not None and t.size:
            # A window that holds no whole relation is a correct input (count 0, null errors);
            # relations that lie entirely outside the run's time are the wrong file.
            stamps = self.relations[:, :2].reshape(-1)
            lo, hi = t.min() - self.t_max_diff_s, t.max() + self.t_max_diff_s
            if not np.any((stamps >= lo) & (stamps <= hi)):
                raise SourceError(
                    f"{self.relations_path}: none of its {self.relations.shape[0]} relations "
                    f"has a stamp within the run's time span ({span}, {t.size} scans); wrong "
                    "file?"
                )

    def metrics(self, result: Result, tracks: list[PathTrack] | None = None) -> dict[str, Any]:
        """SE(2)-aligned ATE against the reference (with the number of poses matched) and
        Kümmerle's relation errors, of the estimate and of each dead-reckoning path
        (``{name}_reference_ate_rmse_m``, ``{name}_relations``); None where nothing matched
        (never NaN)."""
        out: dict[str, Any] = {}
        tol = self.t_max_diff_s
        tracks = dead_reckoning_tracks(result, None) if tracks is None else tracks
        if self.stamps is not None and self.poses is not None:
            ref = matched_reference(self.stamps, self.poses, result.stamps, tol)
            matched = int(np.count_nonzero(np.all(np.isfinite(ref), axis=1)))
            out["reference_matched_poses"] = matched
            out["reference_t_max_diff_s"] = tol
            out["reference_ate_rmse_m"] = _finite(ate_rmse_aligned(result.poses, ref))
            for track in tracks:
                out[f"{track.name}_reference_ate_rmse_m"] = _finite(
                    ate_rmse_aligned(track.poses, ref)
                )
        if self.relations is not None:
            rel = self.relations
            out["relations"] = relation_errors(result.stamps, result.poses, rel, tol)
            for track in tracks:
                out[f"{track.name}_relations"] = relation_errors(
                    result.stamps, track.poses, rel, tol
                )
        return out


def _finite(value: float | None) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def reference_metrics(
    result: Result,
    reference: Path | None,
    relations: Path | None,
    t_max_diff_s: float = T_MAX_DIFF_S,
) -> dict[str, Any]:
    """Metrics against a reference trajectory file (aligned ATE) and a relations file."""
    return References.load(reference, relations, t_max_diff_s).metrics(result)


def scan_stamps(source_path: Path | None, config: Config) -> FloatArray:
    """The stamps of the exteroceptive records a run over the source will step at (one quick
    pass of the reader, no filter)."""
    from lineslam.sources.base import EXTEROCEPTIVE

    with open_source(source_path, config.source, config.sim) as source:
        return np.array([r.stamp for r in source if isinstance(r, EXTEROCEPTIVE)], dtype=float)


class OdometryTap(SourceWrapper):
    """A source passed through unchanged while its wheel odometry is kept: the poses of its
    OdometryRecords, or its MotionRecords compounded (the sources that give increments)."""

    def __init__(self, inner: Source) -> None:
        super().__init__(inner)
        self.stamps: list[float] = []
        self.poses: list[FloatArray] = []

    def __iter__(self) -> Iterator[Record]:
        self.stamps, self.poses = [], []
        pose = np.zeros(3)
        for record in self.inner:
            if isinstance(record, OdometryRecord):
                self.stamps.append(record.stamp)
                self.poses.append(np.asarray(record.pose, dtype=float))
            elif isinstance(record, MotionRecord):
                pose = compose(pose, record.delta)
                self.stamps.append(record.stamp)
                self.poses.append(pose.copy())
            yield record

    def wheel_odometry(self, result: Result) -> FloatArray | None:
        """The wheel odometry at the run's steps, from the run's start pose (None: none seen)."""
        if not self.stamps or result.steps == 0:
            return None
        return wheel_odometry_at(
            result.stamps, np.array(self.stamps), np.array(self.poses), result.odometry_poses[0]
        )


def run_source_tracked(
    source_path: Path | None,
    kind: str,
    config: Config,
    on_step: Callable[[StepOutput], None] | None = None,
    motion_process: MotionProcess = "off",
) -> tuple[Result, list[PathTrack]]:
    """Open a source, run the filter over it (no files), and return the Result with its
    dead-reckoning paths: the wheel odometry and, for another motion input, that input's.
    ``motion_process``: see ``run`` (the worker opens the source again)."""
    with open_source(source_path, config.source, config.sim) as source:
        tap = OdometryTap(source)
        result = run(
            tap,
            config,
            source_kind=kind,
            on_step=on_step,
            source_name=getattr(source, "name", kind),
            reopen=partial(open_source, source_path, config.source, config.sim),
            motion_process=motion_process,
        )
    return result, dead_reckoning_tracks(result, tap.wheel_odometry(result))


def run_source(
    source_path: Path | None,
    kind: str,
    config: Config,
    on_step: Callable[[StepOutput], None] | None = None,
    motion_process: MotionProcess = "off",
) -> Result:
    """Open a source and run the filter over it (no files)."""
    return run_source_tracked(source_path, kind, config, on_step, motion_process)[0]


def run_and_write(
    source_path: Path | None,
    kind: str,
    config: Config,
    out_dir: Path,
    *,
    reference: Path | None = None,
    relations: Path | None = None,
    t_max_diff_s: float = T_MAX_DIFF_S,
    progress: bool = False,
    console: Console | None = None,
    on_step: Callable[[StepOutput], None] | None = None,
    motion_process: MotionProcess = "off",
) -> RunSummary:
    """Run and write the results folder. Ctrl-C stops the run and still writes what it has.
    ``motion_process``: see ``run``.

    The reference and relations files are read first, and checked against the source's scan
    stamps: a bad one, or one with no stamp in common with the run, fails before the run.
    """
    references = References.load(reference, relations, t_max_diff_s)
    check_out_folder(out_dir)
    if references.given and source_path is not None:
        references.check_overlap(scan_stamps(source_path, config))
    callbacks: list[Callable[[StepOutput], None]] = [] if on_step is None else [on_step]
    bar = None
    if progress:
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        bar = Progress(
            TextColumn("[bold]lineslam[/] {task.description}"),
            BarColumn(),
            TextColumn("{task.completed} steps, {task.fields[features]} features"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=True,
        )
        total = _expected_steps(kind, config, source_path)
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
        result, tracks = run_source_tracked(
            source_path,
            kind,
            config,
            on_step=on_each if callbacks else None,
            motion_process=motion_process,
        )
    finally:
        if bar is not None:
            bar.stop()
    interrupted = result.interrupted
    metrics = run_metrics(result, tracks)
    metrics["interrupted"] = interrupted
    metrics.update(references.metrics(result, tracks))
    reference_path = None
    if references.stamps is not None and references.poses is not None:
        reference_path = (references.stamps, references.poses)
    files = write_results(
        result,
        out_dir,
        metrics,
        plots=config.output.plots,
        reference=reference_path,
        tracks=tracks,
    )
    return RunSummary(out_dir, metrics, files, interrupted)


def _expected_steps(kind: str, config: Config, source_path: Path | None = None) -> int | None:
    if kind != "sim":
        from lineslam.sources import count_scans

        return count_scans(source_path, config.source)
    from lineslam.sim.robot import default_route, step_count

    return step_count(config.sim, default_route()) + 1
