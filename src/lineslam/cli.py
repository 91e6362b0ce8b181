"""The `lineslam` command: a thin typer layer over the pipeline.

Parse options → build a validated Config → open the source → pipeline.run → write the results
folder → report. Known errors (LineslamError) become one line on stderr and exit code 2;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.markup import escape

from lineslam.configure import build_config
from lineslam.errors import LineslamError

app = typer.Typer(
    name="lineslam",
    help="Feature-based EKF-SLAM for 2D wheeled robots (line and point maps).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
console = Console(stderr=True)


def _print_version(value: bool) -> None:
    if value:
        from lineslam import __version__

        sys.stdout.write(f"lineslam {__version__}\n")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            "-V",
            callback=_print_version,
            is_eager=True,
            help="Print the version and exit.",
            metavar="",
        ),
    ] = False,
) -> None:
    """Feature-based EKF-SLAM for 2D wheeled robots (line and point maps).

    Defaults that depend on the source (the association gate, min_observations, the motion
    model, the odometry noise) are shown by `lineslam config SOURCE`.
    """


EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130


EXIT_TERMINATED = 143  # 128 + SIGTERM, what `timeout` and systemd report


@contextmanager
def _terminate_as_interrupt() -> Iterator[list[bool]]:
    """SIGTERM (timeout, systemd, docker, roslaunch) stops a run like Ctrl-C: the results of
    the steps so far are written. Yields a flag list that holds True once SIGTERM came."""
    import signal

    terminated: list[bool] = []

    def on_term(_signum: int, _frame: Any) -> None:
        terminated.append(True)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield terminated
    finally:
        signal.signal(signal.SIGTERM, previous)


def fail(message: str) -> NoReturn:
    # The message holds the user's text (paths, --set keys): never rich markup.
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(EXIT_USER_ERROR)


@contextmanager
def known_errors(out: Path | None = None) -> Iterator[None]:
    """A known error (LineslamError) in the block becomes one line on stderr and exit code 2;
    with ``out``, the line says when that folder still holds an earlier run's results."""
    try:
        yield
    except LineslamError as err:
        kept = ""
        if out is not None:
            from lineslam.output import earlier_results

            if earlier_results(out):
                kept = f"; the earlier results in {out} are unchanged"
        fail(f"{err}{kept}")


def _path(text: str | None) -> Path | None:
    return None if text is None else Path(text)


def _recorded_source(config_file: Path) -> Path | None:
    """The source a run's config.yaml recorded (source.path), for `lineslam run -c FILE`."""
    from lineslam.config import load_config

    recorded = load_config(config_file).source.path
    return None if recorded is None else Path(recorded)


_FLAG_WORDS = frozenset({"true", "false", "yes", "no", "on", "off"})


def _not_a_flag_value(source: Path | None) -> None:
    """`--plots false` makes "false" the SOURCE argument: say that flags take no value."""
    if source is not None and str(source).lower() in _FLAG_WORDS and not source.exists():
        fail(
            f"{str(source)!r} is not a data source: flags take no value "
            "(write --plots or --no-plots, --view or --no-view, ...)"
        )


ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file.")]
StageOpt = Annotated[str | None, typer.Option(help="predict | augment | slam (the lab's stages).")]
_PER_SOURCE = " Default per source; `lineslam config SOURCE` shows it."
MinObsOpt = Annotated[
    int | None,
    typer.Option(
        "--min-observations",
        help="Sightings before a feature enters the map: 1 on the simulated world, 3 on laser "
        "logs and bags." + _PER_SOURCE,
    ),
]
ConfidenceOpt = Annotated[
    float | None,
    typer.Option(
        help="χ² gate confidence in (0, 1) (the lab's chi_thres): 0.999 on the simulated "
        "world, 0.95 on real logs." + _PER_SOURCE
    ),
]
SeedOpt = Annotated[int | None, typer.Option(help="Seed of the simulated world's noise.")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Any config value, e.g. --set motion.sigma_xy_m=0.03."),
]


@app.command()
def run(
    source: Annotated[
        Path | None,
        typer.Argument(help="Log, bag or dataset folder. None: the built-in simulated world."),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Results folder.")] = Path("results/run"),
    config_file: ConfigOpt = None,
    stage: StageOpt = None,
    min_observations: MinObsOpt = None,
    confidence: ConfidenceOpt = None,
    association: Annotated[str | None, typer.Option(help="nn | jcbb.")] = None,
    motion: Annotated[
        str | None,
        typer.Option(
            help="odometry | icp | scan_to_map: odometry on the simulated world, MRCLAM and "
            "Victoria Park, "
            "icp (scan matching seeded by the odometry) on laser logs and bags." + _PER_SOURCE
        ),
    ] = None,
    known_association: Annotated[
        bool | None,
        typer.Option(
            "--known-association/--unknown-association",
            help="Pair point observations by their ids (barcodes, landmark ids).",
            metavar="",
        ),
    ] = None,
    seed: SeedOpt = None,
    laps: Annotated[float | None, typer.Option(help="Simulated world: laps to drive.")] = None,
    sigma_xy: Annotated[
        float | None, typer.Option("--odom-sigma-xy", help="Odometry σ per step (m)." + _PER_SOURCE)
    ] = None,
    sigma_theta: Annotated[
        float | None,
        typer.Option("--odom-sigma-theta", help="Odometry σ per step (degrees)." + _PER_SOURCE),
    ] = None,
    frontend: Annotated[
        str | None, typer.Option(help="auto | lines (simulator's) | scan (extract from scans).")
    ] = None,
    scan_topic: Annotated[str | None, typer.Option(help="Bag scan topic.")] = None,
    odom_topic: Annotated[str | None, typer.Option(help="Bag odometry topic.")] = None,
    robot: Annotated[int | None, typer.Option(help="MRCLAM robot number.")] = None,
    max_scans: Annotated[int | None, typer.Option(help="Stop after this many scans.")] = None,
    reference: Annotated[
        Path | None,
        typer.Option(
            help="Reference poses (TUM) to compare with: reference_ate_rmse_m in metrics.json "
            "is the ATE after an SE(2) alignment (ate_rmse_m, against a simulator's or "
            "dataset's truth, is not aligned)."
        ),
    ] = None,
    relations: Annotated[
        Path | None, typer.Option(help="Kümmerle relations file to evaluate against.")
    ] = None,
    t_max_diff: Annotated[
        float | None,
        typer.Option(
            "--t-max-diff",
            help="Largest stamp difference (s) for matching poses to --reference and "
            "--relations (like evo's --t_max_diff; the default 0.5 ms matches stamps rounded "
            "to ms).",
        ),
    ] = None,
    skip_bad_records: Annotated[
        bool | None,
        typer.Option(
            "--skip-bad-records",
            help="Skip and count corrupt records in the middle of a log instead of stopping "
            "(a record cut off at the end is always skipped with a warning).",
            metavar="",
        ),
    ] = None,
    sets: SetOpt = None,
    plots: Annotated[bool, typer.Option(help="Write PNG plots.", metavar="")] = True,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar.", metavar="")
    ] = False,
    view: Annotated[
        bool,
        typer.Option(
            help="Live view: a window, or OUT/view.png when there is no display.", metavar=""
        ),
    ] = False,
    video: Annotated[
        Path | None, typer.Option(help="Write a video of the run (.mp4; GIF without ffmpeg).")
    ] = None,
    video_every: Annotated[int, typer.Option(help="Video: keep every K-th step.")] = 1,
    video_fps: Annotated[float, typer.Option(help="Video: frames per second.")] = 20.0,
    rerun: Annotated[
        Path | None, typer.Option("--rerun", help="Write a Rerun recording (.rrd).")
    ] = None,
    rate: Annotated[
        float | None, typer.Option(help="Play at R× data time (view, video and recording).")
    ] = None,
    pause: Annotated[
        bool,
        typer.Option(help="Start paused: n / → one step, space run/pause, q stop.", metavar=""),
    ] = False,
    motion_process: Annotated[
        str,
        typer.Option(
            "--motion-process",
            help="auto | on | off: scan matching in a second process, ahead of the filter "
            "(same results, less wall time; auto: on with ICP and ≥ 2 CPUs; always off with "
            "--view, --video, --rerun).",
        ),
    ] = "auto",
) -> None:
    """Run EKF-SLAM on SOURCE (default: the simulated world) and write the results folder."""
    if motion_process not in ("auto", "on", "off"):
        fail(f"--motion-process {motion_process!r}: expected auto, on or off")
    _not_a_flag_value(source)
    if t_max_diff is not None and not (0.0 <= t_max_diff < float("inf")):
        fail(f"--t-max-diff {t_max_diff!r}: expected a finite number of seconds ≥ 0")
    with known_errors(out):
        if source is None and config_file is not None:
            source = _recorded_source(config_file)
        config, kind = build_config(
            config_file,
            source,
            {
                "stage": stage,
                "map.min_observations": min_observations,
                "association.confidence": confidence,
                "association.method": association,
                "motion.model": motion,
                "association.known": known_association,
                "motion.sigma_xy_m": sigma_xy,
                "motion.sigma_theta_deg": sigma_theta,
                "sim.seed": seed,
                "sim.laps": laps,
                "frontend": frontend,
                "source.scan_topic": scan_topic,
                "source.odom_topic": odom_topic,
                "source.robot": robot,
                "source.max_scans": max_scans,
                "source.skip_bad_records": skip_bad_records,
                "source.path": None if source is None else str(source.resolve()),
                "evaluation.reference": None if reference is None else str(reference.resolve()),
                "evaluation.relations": None if relations is None else str(relations.resolve()),
                "evaluation.t_max_diff_s": t_max_diff,
                # The simulator's scans are only drawn (the filter uses its line observations).
                "sim.scans": True if source is None and (view or video or rerun) else None,
            },
            sets,
        )
        if not plots:
            config = config.model_copy(
                update={"output": config.output.model_copy(update={"plots": False})}
            )
        from lineslam.jobs.runner import run_and_write
        from lineslam.viz.observers import ObserverOptions, observing

        watch = ObserverOptions(
            view=view,
            video=video,
            video_every=video_every,
            video_fps=video_fps,
            rerun=rerun,
            rate=rate,
            pause=pause,
        )
        with (
            _terminate_as_interrupt() as terminated,
            observing(watch, source, config, out) as observers,
        ):
            summary = run_and_write(
                source,
                kind,
                config,
                out,
                reference=_path(config.evaluation.reference),
                relations=_path(config.evaluation.relations),
                t_max_diff_s=config.evaluation.t_max_diff_s,
                progress=not quiet,
                console=console,
                on_step=observers,
                # Viewers and recorders see the run as it goes: one process, as before.
                motion_process="off" if (view or video or rerun) else motion_process,  # type: ignore[arg-type]
            )
    console.print(summary, highlight=False)
    for name, written, note in observers.reports if observers is not None else []:
        console.print(escape(f"{name}: {written or ''} ({note})"), highlight=False)
    if summary.interrupted:
        raise typer.Exit(EXIT_TERMINATED if terminated else EXIT_INTERRUPTED)


@app.command()
def stages(
    source: Annotated[
        Path | None,
        typer.Argument(help="Log, bag or dataset folder. None: the built-in simulated world."),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the videos.")] = Path(
        "results/stages"
    ),
    config_file: ConfigOpt = None,
    seed: SeedOpt = None,
    laps: Annotated[float | None, typer.Option(help="Simulated world: laps to drive.")] = None,
    max_scans: Annotated[int | None, typer.Option(help="Stop after this many scans.")] = None,
    every: Annotated[int, typer.Option(help="Keep every K-th step as a frame.")] = 1,
    fps: Annotated[float, typer.Option(help="Frames per second of the videos.")] = 20.0,
    min_observations: Annotated[
        int, typer.Option("--min-observations", help="Optional part: compared with 1.")
    ] = 3,
    clutter_rate: Annotated[
        float, typer.Option(help="Optional part, simulator: spurious lines per scan.")
    ] = 1.0,
    augment_max_scans: Annotated[
        int, typer.Option(help="Real logs: cut the augmentation run at this many scans.")
    ] = 300,
    only: Annotated[
        str | None, typer.Option(help="Comma-separated subset, e.g. prediction,slam.")
    ] = None,
    results: Annotated[
        bool, typer.Option(help="Also write each run's results folder.", metavar="")
    ] = True,
    reference: Annotated[
        Path | None, typer.Option(help="Reference poses (TUM) for an aligned ATE per run.")
    ] = None,
    sets: SetOpt = None,
) -> None:
    """The lab's four stages on SOURCE as videos: prediction, state_augmentation, slam,
    slam_with_optional_part (min_observations 1 vs M side by side)."""
    from lineslam.jobs.stages import STAGE_VIDEOS, StagesOptions, run_stages

    chosen = tuple(s.strip() for s in only.split(",") if s.strip()) if only else STAGE_VIDEOS
    unknown = [s for s in chosen if s not in STAGE_VIDEOS]
    if unknown:
        fail(f"--only: unknown {', '.join(unknown)}; expected some of {', '.join(STAGE_VIDEOS)}")
    if every < 1 or not fps > 0 or min_observations < 2 or clutter_rate < 0:
        fail("--every ≥ 1, --fps > 0, --min-observations ≥ 2 and --clutter-rate ≥ 0 please")
    with known_errors():
        config, kind = build_config(
            config_file,
            source,
            {"sim.seed": seed, "sim.laps": laps, "source.max_scans": max_scans},
            sets,
        )
        options = StagesOptions(
            every=every,
            fps=fps,
            min_observations=min_observations,
            clutter_rate=clutter_rate,
            augment_max_scans=augment_max_scans,
            results=results,
        )
        summary = run_stages(source, kind, config, out, options, only=chosen, reference=reference)
    console.print(summary, highlight=False)
    if summary.interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)


@app.command("config")
def show_config(
    source: Annotated[Path | None, typer.Argument(help="Source whose defaults apply.")] = None,
    config_file: ConfigOpt = None,
    stage: StageOpt = None,
    min_observations: MinObsOpt = None,
    confidence: ConfidenceOpt = None,
    seed: SeedOpt = None,
    sets: SetOpt = None,
) -> None:
    """Print the effective config (YAML) for SOURCE and the given options."""
    from lineslam.config import dump_config

    with known_errors():
        config, _ = build_config(
            config_file,
            source,
            {
                "stage": stage,
                "map.min_observations": min_observations,
                "association.confidence": confidence,
                "sim.seed": seed,
            },
            sets,
        )
    sys.stdout.write(dump_config(config))


@app.command()
def bench(
    json_output: Annotated[
        bool, typer.Option("--json", help="Print JSON instead of tables.", metavar="")
    ] = False,
    repeats: Annotated[int, typer.Option(help="Timed repetitions per size.")] = 30,
    sizes: Annotated[
        str, typer.Option(help="Comma-separated feature counts n.")
    ] = "50,100,200,400,1000",
    only: Annotated[
        str | None,
        typer.Option(help="Comma-separated sections: filter, extraction, realtime, jcbb, icp."),
    ] = None,
    intel: Annotated[
        Path | None,
        typer.Option(help="Intel CARMEN log for the real-time factor (default: shared data)."),
    ] = None,
) -> None:
    """Speed: per-step filter cost vs a bare rank-10 update, line extraction rate, the
    real-time factor of SLAM on Intel, JCBB vs NN and ICP per scan, each measured in this run."""
    import json

    from lineslam.jobs.bench import run_benchmarks

    try:
        ns = [int(s) for s in sizes.split(",") if s.strip()]
    except ValueError:
        fail(f"--sizes {sizes!r}: expected comma-separated integers")
        return
    sections = None if only is None else {s.strip() for s in only.split(",") if s.strip()}
    with known_errors():
        tables = run_benchmarks(ns, repeats=repeats, sections=sections, intel=intel)
    if json_output:
        sys.stdout.write(json.dumps({k: v.rows for k, v in tables.items()}, indent=2) + "\n")
        return
    out = Console()
    for table in tables.values():
        out.print(table.render())


@app.command("export-bag")
def export_bag(
    source: Annotated[
        Path | None,
        typer.Argument(help="Log or dataset to convert. None: the simulated world with scans."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="The ROS 1 bag to write.")] = None,
    lab_datasets: Annotated[
        bool,
        typer.Option(
            "--lab-datasets",
            help="Write the launch file's dataset1 (Intel) and dataset3 (simulated) bags "
            "into --cache (default $LINESLAM_CACHE or ~/.cache/lineslam).",
            metavar="",
        ),
    ] = False,
    cache: Annotated[Path | None, typer.Option(help="Folder for --lab-datasets.")] = None,
    data: Annotated[
        Path | None, typer.Option(help="Shared data folder (default $LINESLAM_DATA).")
    ] = None,
    config_file: ConfigOpt = None,
    seed: SeedOpt = None,
    laps: Annotated[float | None, typer.Option(help="Simulated world: laps to drive.")] = None,
    sets: SetOpt = None,
) -> None:
    """Write a ROS 1 bag (/scan, /odom, /tf, /tf_static, ground truth on /lineslam/truth)."""
    from lineslam.jobs.export import default_cache_dir, default_data_dir, export_lab_datasets
    from lineslam.jobs.export import export_bag as export

    with known_errors():
        config, kind = build_config(config_file, source, {"sim.seed": seed, "sim.laps": laps}, sets)
        if lab_datasets:
            written = export_lab_datasets(
                cache or default_cache_dir(), data or default_data_dir(), config
            )
        else:
            if out is None:
                fail("give --out FILE.bag (or --lab-datasets)")
                return
            written = [export(source, kind, config, out)]
    for path in written:
        console.print(escape(f"wrote {path}"), highlight=False)


# -- Monte Carlo evaluation, sweeps and the smoothing baseline (lineslam.jobs.studies) ---------

RunsOpt = Annotated[int, typer.Option(help="Number of seeded runs of the simulated world.")]
FirstSeedOpt = Annotated[int, typer.Option(help="Seed of the first run (then +1 per run).")]
WorkersOpt = Annotated[
    int | None, typer.Option(help="Parallel workers (default: one per CPU; 1: sequential).")
]
RayOpt = Annotated[
    str | None,
    typer.Option(
        "--ray",
        help="Run on Ray: 'auto' starts a local Ray for this run, else a cluster address "
        "(e.g. ray://head:10001) to connect to. Needs the ray extra.",
    ),
]


def _sim_config(config_file: Path | None, laps: float | None, sets: list[str] | None) -> Any:
    config, kind = build_config(config_file, None, {"sim.laps": laps}, sets)
    if kind != "sim":
        fail("Monte Carlo runs and sweeps use the simulated world (source.kind sim)")
    return config


def _table_console() -> Console:
    """stdout for tables: wide enough for them when stdout is a file or a pipe (rich: 80)."""
    return Console() if sys.stdout.isatty() else Console(width=160)


@contextmanager
def _progress(total: int, what: str, quiet: bool) -> Iterator[Any]:
    """A progress bar on stderr while the block runs; yields its on_done(n) callback (None with
    --quiet)."""
    if quiet:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    bar = Progress(
        f"[bold]lineslam[/] {what}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )
    task = bar.add_task(what, total=total)
    with bar:
        yield lambda n: bar.update(task, completed=n)


@app.command("eval")
def evaluate(
    runs: RunsOpt = 20,
    first_seed: FirstSeedOpt = 0,
    laps: Annotated[float | None, typer.Option(help="Laps of each run.")] = 1.0,
    jacobians: Annotated[
        str,
        typer.Option(help="standard, fej, oc, oc_robot, or a list (standard,fej) to compare."),
    ] = "standard",
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Folder for summary.json, runs.csv, plots.")
    ] = None,
    json_output: Annotated[
        bool, typer.Option("--json", help="Print the JSON summary.", metavar="")
    ] = False,
    config_file: ConfigOpt = None,
    sets: SetOpt = None,
    workers: WorkersOpt = None,
    ray: RayOpt = None,
    plots: Annotated[bool, typer.Option(help="Write PNG plots (with --out).", metavar="")] = True,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar.", metavar="")
    ] = False,
) -> None:
    """Monte Carlo consistency (ANEES, NIS with 95 % χ² bands) on the simulated world.

    RUNS seeded runs; also position/heading RMSE and map error; --jacobians standard,fej
    compares the standard EKF with the first-estimates Jacobian EKF (oc, oc_robot: the
    observability-constrained variants, docs/theory.md §12).
    """
    import json

    from lineslam.jobs.studies import executor_spec, run_eval, seed_range

    variants = [j.strip() for j in jacobians.split(",") if j.strip()]
    with known_errors():
        config = _sim_config(config_file, laps, sets)
        seeds = seed_range(runs, first_seed)
        with _progress(runs * len(variants), "Monte Carlo runs", quiet or json_output) as on_done:
            report = run_eval(
                config,
                seeds,
                jacobians=variants,
                executor=executor_spec(workers, ray),
                out_dir=out,
                plots=plots,
                on_done=on_done,
            )
    if json_output:
        sys.stdout.write(json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n")
    else:
        _table_console().print(report)
        if out is not None:
            console.print(escape(f"wrote {len(report.files)} files to {out}"), highlight=False)


@app.command()
def sweep(
    runs: RunsOpt = 10,
    first_seed: FirstSeedOpt = 0,
    laps: Annotated[float | None, typer.Option(help="Laps of each run.")] = 1.0,
    sets: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="A swept parameter and its values, e.g. --set association.confidence=0.9,0.99 "
            "(repeat for a grid; one value: a fixed setting).",
        ),
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for sweep.csv and plots.")] = (
        Path("results/sweep")
    ),
    config_file: ConfigOpt = None,
    workers: WorkersOpt = None,
    ray: RayOpt = None,
    plots: Annotated[bool, typer.Option(help="Write PNG plots.", metavar="")] = True,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar.", metavar="")
    ] = False,
) -> None:
    """Sweep seeds × parameters on the simulated world in parallel (processes or Ray).

    One merged CSV and plots; the results equal a sequential run of the same seeds.
    """
    from lineslam.jobs.studies import executor_spec, parse_grid, run_sweep_job, seed_range

    with known_errors():
        config = _sim_config(config_file, laps, None)
        grid = parse_grid(sets)
        seeds = seed_range(runs, first_seed)
        total = runs
        for values in grid.values():
            total *= len(values)
        with _progress(total, "sweep runs", quiet) as on_done:
            report = run_sweep_job(
                config,
                seeds,
                grid,
                executor=executor_spec(workers, ray),
                out_dir=out,
                plots=plots,
                on_done=on_done,
            )
    _table_console().print(report)


@app.command()
def smooth(
    source: Annotated[
        Path | None,
        typer.Argument(help="Dataset (e.g. an MRCLAM folder). None: the simulated world."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Folder for smoothing.json and TUM files.")
    ] = None,
    method: Annotated[str, typer.Option(help="lm (batch Levenberg–Marquardt) | isam2.")] = "lm",
    runs: Annotated[int, typer.Option(help="Simulated world: seeded runs.")] = 1,
    first_seed: FirstSeedOpt = 0,
    laps: Annotated[float | None, typer.Option(help="Simulated world: laps.")] = None,
    max_scans: Annotated[int | None, typer.Option(help="Stop after this many scans.")] = None,
    robot: Annotated[int | None, typer.Option(help="MRCLAM robot number.")] = None,
    config_file: ConfigOpt = None,
    sets: SetOpt = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print JSON.", metavar="")] = False,
) -> None:
    """EKF vs GTSAM smoothing on the same inputs and associations (ATE and time).

    Needs the gtsam extra: pip install 'lineslam[gtsam]'.
    """
    import json

    from lineslam.jobs.studies import run_smooth_job, seed_range

    if method not in ("lm", "isam2"):
        fail(f"--method {method!r}: expected lm or isam2")
    with known_errors():
        config, kind = build_config(
            config_file,
            source,
            {"sim.laps": laps, "source.max_scans": max_scans, "source.robot": robot},
            sets,
        )
        seeds = seed_range(runs, first_seed) if kind == "sim" else []
        report = run_smooth_job(
            source,
            kind,
            config,
            seeds=seeds,
            method="isam2" if method == "isam2" else "lm",
            out_dir=out,
        )
    if json_output:
        sys.stdout.write(json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n")
    else:
        _table_console().print(report)


# --- lineslam ros2 (issue 15): the lab's launch on ROS 2; kept in one block -----------------


@app.command("ros2")
def ros2(
    bag: Annotated[
        Path | None, typer.Option(help="A ROS 1 or ROS 2 bag to play into the node.")
    ] = None,
    rate: Annotated[float, typer.Option(help="Bag playback rate (1: real time).")] = 1.0,
    pause: Annotated[bool, typer.Option(help="Start the bag paused (space, s to step).")] = False,
    simulator: Annotated[
        bool, typer.Option(help="The simulated world driven by /cmd_vel, not a bag.")
    ] = False,
    dataset1: Annotated[bool, typer.Option(help="Intel Research Lab (real).")] = False,
    dataset2: Annotated[bool, typer.Option(help="Mines ParisTech exp1 (real).")] = False,
    dataset3: Annotated[bool, typer.Option(help="The simulated world's bag (default).")] = False,
    rviz: Annotated[bool, typer.Option(help="Start rviz2 when it is installed.")] = False,
    config_file: ConfigOpt = None,
    data: Annotated[Path | None, typer.Option(help="Shared data ($LINESLAM_DATA).")] = None,
    cache: Annotated[Path | None, typer.Option(help="Bag cache ($LINESLAM_CACHE).")] = None,
    autodrive: Annotated[
        bool, typer.Option(help="Simulator: drive the built-in route when /cmd_vel is silent.")
    ] = False,
    exit_when_done: Annotated[
        bool, typer.Option(help="Stop once the played bag has been processed.")
    ] = False,
) -> None:
    """Run the SLAM node on ROS 2 (rclpy), fed by a bag or the simulator (see docs/ros.md)."""
    from lineslam.ros2.launcher import LaunchOptions, launch

    dataset = 1 if dataset1 else 2 if dataset2 else 3
    options = LaunchOptions(
        bag=bag,
        rate=rate,
        pause=pause,
        simulator=simulator,
        dataset=dataset,
        rviz=rviz,
        config=config_file,
        data_dir=data,
        cache_dir=cache,
        autodrive=autodrive,
        exit_when_done=exit_when_done,
    )
    try:
        code = launch(options)
    except LineslamError as err:
        fail(str(err))
        return
    if code != 0:
        raise typer.Exit(code)


# --- end of lineslam ros2 ---------------------------------------------------------------------


def limit_blas_threads() -> None:
    """One BLAS thread unless the user chose otherwise.

    EKF updates are rank-2m products of at most a few thousand rows: extra BLAS threads only
    add synchronization, and on a busy 2-core machine their spinning made updates ~20× slower.
    Must run before numpy is first imported.
    """
    import os

    threads = os.environ.get("LINESLAM_BLAS_THREADS", "1")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, threads)


def command() -> Any:
    """The click command of ``app``, with no ``<bool>`` type hint beside -h/--help (typer
    prints one for its built-in help flag; every other flag sets ``metavar=""``)."""
    from typer.main import get_command

    root = get_command(app)
    stack = [root]
    while stack:
        cmd = stack.pop()
        ctx = type("Ctx", (), {"help_option_names": ["-h", "--help"]})()
        option = cmd.get_help_option(ctx)
        if option is not None:
            option.metavar = ""
        stack.extend(getattr(cmd, "commands", {}).values())
    return root


def main() -> None:
    limit_blas_threads()
    command()(prog_name="lineslam")


if __name__ == "__main__":
    main()
