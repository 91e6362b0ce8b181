"""The `stages` job: the lab's four stages on one source, each as a video of what it must show.

==========================  ===============================  ===================================
video                       configuration                    what the lab expects to see
==========================  ===============================  ===================================
prediction.mp4              stage = predict                  the pose uncertainty growing
                                                             without bound (odometry only)
state_augmentation.mp4      stage = augment                  the state growing at every step
                                                             (every observation a new feature)
slam.mp4                    stage = slam, min_observations 1 a bounded, correct map and a
                                                             bounded pose uncertainty
slam_with_optional_part.mp4 slam, min_observations 1 vs M    spurious lines entering the map
                            side by side (simulator: with    with 1 and kept out by M ≥ 2
                            clutter lines)                   (tentative features)
==========================  ===============================  ===================================

Each run also writes its results folder (metrics, plots) next to the video, and the summary
(``stages.json``) records, per video, its frames, duration, size and the numbers that back up
what it shows. On a real log the augmentation run is cut at ``augment_max_scans`` scans: its
covariance grows by two rows and columns per observed line and would not fit in memory.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lineslam.config import Config
from lineslam.evaluate import run_metrics
from lineslam.files import atomic_write, prepare_folder

if TYPE_CHECKING:
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import Result, StepOutput

STAGE_VIDEOS = ("prediction", "state_augmentation", "slam", "slam_with_optional_part")


@dataclass(frozen=True)
class StagesOptions:
    """How the stage videos are made."""

    every: int = 1  # keep every K-th step as a frame
    fps: float = 20.0
    size: tuple[int, int] = (1280, 720)
    min_observations: int = 3  # the optional part's threshold (compared with 1)
    clutter_rate: float = 1.0  # simulator only: spurious lines per scan in the optional part
    augment_max_scans: int | None = 300  # real logs: cut the augmentation run here
    results: bool = True  # also write each run's results folder
    suffix: str = ".mp4"


@dataclass
class StageVideo:
    """One video of the summary: the file, its shape, and what it shows (with numbers)."""

    name: str
    path: str
    frames: int
    duration_s: float
    fps: float
    width: int
    height: int
    bytes: int
    steps: int
    shows: str
    facts: dict[str, Any] = field(default_factory=dict)


@dataclass
class StagesSummary:
    out_dir: Path
    source: str
    videos: list[StageVideo] = field(default_factory=list)
    interrupted: bool = False

    def to_json(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "interrupted": self.interrupted,
            "videos": [asdict(v) for v in self.videos],
        }

    def __rich__(self) -> Any:
        from rich.table import Table

        table = Table(title=f"lineslam stages ({self.source}) → {self.out_dir}")
        for col in ("video", "frames", "duration", "size", "MB", "shows"):
            table.add_column(col, overflow="fold")
        for v in self.videos:
            table.add_row(
                Path(v.path).name,
                str(v.frames),
                f"{v.duration_s:.1f} s",
                f"{v.width}×{v.height}",
                f"{v.bytes / 1e6:.1f}",
                v.shows,
            )
        return table


# -- the four configurations -------------------------------------------------------------------


def _with(config: Config, top: dict[str, Any] | None = None, **sections: dict[str, Any]) -> Config:
    """A copy of ``config`` with top-level fields and fields of sections replaced (validated)."""
    data = config.model_dump()
    data.update(top or {})
    for section, values in sections.items():
        data[section] = {**data[section], **values}
    return Config.model_validate(data)


def stage_configs(config: Config, kind: str, options: StagesOptions) -> dict[str, list[Config]]:
    """The configuration(s) of each video (the optional part has two: 1 vs M)."""
    sim = kind == "sim"
    # The simulator's scans are only drawn (the filter uses its direct line observations).
    base = _with(config, sim={"scans": True}) if sim else config
    augment = base
    if not sim and options.augment_max_scans is not None:
        limit = options.augment_max_scans
        if config.source.max_scans is not None:
            limit = min(limit, config.source.max_scans)
        augment = _with(base, source={"max_scans": limit})
    slam = _with(base, {"stage": "slam"}, map={"min_observations": 1})
    optional = _with(slam, sim={"clutter_rate": options.clutter_rate}) if sim else slam
    return {
        "prediction": [_with(base, {"stage": "predict"})],
        "state_augmentation": [_with(augment, {"stage": "augment"})],
        "slam": [slam],
        "slam_with_optional_part": [
            optional,
            _with(optional, map={"min_observations": options.min_observations}),
        ],
    }


# -- running ----------------------------------------------------------------------------------


def run_stages(
    source_path: Path | None,
    kind: str,
    config: Config,
    out_dir: Path,
    options: StagesOptions | None = None,
    only: tuple[str, ...] = STAGE_VIDEOS,
    reference: Path | None = None,
) -> StagesSummary:
    """Run the stages and write their videos (and results folders) into ``out_dir``.

    ``reference`` (TUM poses, e.g. a GMapping trajectory of a real log) adds the aligned ATE
    of each run to its facts.
    """
    from lineslam.viz.observers import source_truth_map

    options = options or StagesOptions()
    out = prepare_folder(out_dir)
    configs = stage_configs(config, kind, options)
    truth_map = source_truth_map(source_path, configs["slam"][0])
    name = source_path.name if source_path is not None else "simulated world"
    summary = StagesSummary(out, name)
    for stage in only:
        if stage not in configs:
            raise ValueError(f"unknown stage video {stage!r}; expected one of {STAGE_VIDEOS}")
        cfgs = configs[stage]
        if len(cfgs) == 1:
            video, interrupted = _single(
                stage, source_path, kind, cfgs[0], truth_map, out, options, reference
            )
        else:
            video, interrupted = _comparison(
                stage, source_path, kind, (cfgs[0], cfgs[1]), truth_map, out, options, reference
            )
        summary.videos.append(video)
        if interrupted:
            summary.interrupted = True
            break
    atomic_write(out / "stages.json", json.dumps(summary.to_json(), indent=2) + "\n")
    return summary


_TITLES = {  # the stage, and what the lab expects it to show
    "prediction": "prediction only (expected: the uncertainty grows without bound)",
    "state_augmentation": "state augmentation (expected: the state grows at every step)",
    "slam": "SLAM (expected: a bounded, correct map)",
    "slam_with_optional_part": "optional part (expected: min_observations keeps spurious "
    "lines out)",
}


def _single(
    stage: str,
    source_path: Path | None,
    kind: str,
    config: Config,
    truth_map: TruthMap | None,
    out: Path,
    options: StagesOptions,
    reference: Path | None,
) -> tuple[StageVideo, bool]:
    from lineslam.jobs.runner import run_source
    from lineslam.viz.video import VideoRecorder

    recorder = VideoRecorder(
        out / f"{stage}{options.suffix}",
        truth_map,
        every=options.every,
        fps=options.fps,
        size=options.size,
        title=f"{_source_label(source_path)}: {_TITLES[stage]}",
        scan_params=config.extraction,
    )
    try:
        result = run_source(source_path, kind, config, on_step=recorder.on_step)
    except BaseException:
        recorder.abort()
        raise
    recorder.close()
    if options.results:
        _write_results(result, out / stage, reference)
    facts = _facts(stage, result, reference)
    return _video_entry(stage, recorder.writer, result.steps, facts), result.interrupted


def _comparison(
    stage: str,
    source_path: Path | None,
    kind: str,
    configs: tuple[Config, Config],
    truth_map: TruthMap | None,
    out: Path,
    options: StagesOptions,
    reference: Path | None,
) -> tuple[StageVideo, bool]:
    """Two filters on the same records in lockstep, drawn side by side."""
    from lineslam.jobs.runner import interrupts_between_records, slam_for
    from lineslam.sources import open_source
    from lineslam.viz.scene import ComparisonFrame
    from lineslam.viz.video import FramePicker, VideoWriter

    a, b = configs
    titles = (
        f"min_observations = {a.map.min_observations}",
        f"min_observations = {b.map.min_observations}",
    )
    clutter = f", {a.sim.clutter_rate:g} clutter lines per scan" if kind == "sim" else ""
    frame = ComparisonFrame(
        truth_map,
        titles,
        size=options.size,
        title=f"{_source_label(source_path)}: {_TITLES[stage]}{clutter}",
        scan_params=a.extraction,
    )
    writer = VideoWriter(out / f"{stage}{options.suffix}", options.fps)
    picker = FramePicker(options.every, options.fps)
    queues: tuple[list[StepOutput], list[StepOutput]] = ([], [])
    slams = [
        slam_for(cfg, kind, truth_map=truth_map, on_step=q.append)
        for cfg, q in zip(configs, queues, strict=True)
    ]
    last: tuple[StepOutput, StepOutput] | None = None
    last_drawn = True
    interrupted = False

    def drain() -> None:
        nonlocal last, last_drawn
        while queues[0] and queues[1]:
            pair = (queues[0].pop(0), queues[1].pop(0))
            frame.record(pair)
            last, last_drawn = pair, False
            copies = picker.copies(pair[0].stamp)
            if copies:
                frame.show(pair)
                image = frame.render()
                for _ in range(copies):
                    writer.append(image)
                last_drawn = True

    name = kind
    try:
        with open_source(source_path, a.source, a.sim) as source:
            name = source.name
            try:
                with interrupts_between_records() as deliver:
                    for record in source:
                        for slam in slams:
                            slam.process(record)
                        deliver()
                        drain()
                    for slam in slams:
                        slam.flush()
                    deliver()
                    drain()
            except KeyboardInterrupt:
                interrupted = True
        if last is not None and not last_drawn:
            frame.show(last)
            writer.append(frame.render())
    except BaseException:
        writer.abort()
        raise
    writer.close()
    results = [slam.result(name) for slam in slams]
    if options.results:
        for cfg, result in zip(configs, results, strict=True):
            folder = out / stage / f"min_observations_{cfg.map.min_observations}"
            _write_results(result, folder, reference)
    facts = _comparison_facts(results, configs, reference)
    return _video_entry(stage, writer, results[0].steps, facts), interrupted


def _source_label(source_path: Path | None) -> str:
    return source_path.name if source_path is not None else "simulated world"


def _metrics(result: Result, reference: Path | None) -> dict[str, Any]:
    from lineslam.jobs.runner import reference_metrics

    metrics = run_metrics(result)
    if reference is not None and result.steps:
        metrics.update(reference_metrics(result, reference, None))
    return metrics


def _write_results(result: Result, folder: Path, reference: Path | None) -> None:
    from lineslam.output import write_results

    write_results(result, folder, _metrics(result, reference))


def _video_entry(stage: str, writer: Any, steps: int, facts: dict[str, Any]) -> StageVideo:
    w, h = writer.size or (0, 0)
    path = Path(writer.path)
    return StageVideo(
        name=stage,
        path=str(path),
        frames=writer.frames,
        duration_s=round(writer.duration_s, 2),
        fps=writer.fps,
        width=w,
        height=h,
        bytes=path.stat().st_size if path.exists() else 0,
        steps=steps,
        shows=_shows(stage, facts),
        facts=facts,
    )


# -- what each video shows, in numbers ---------------------------------------------------------


def _sigma3(result: Result) -> np.ndarray:
    p = result.covariances[:, :2, :2]
    if len(p) == 0:
        return np.zeros(0)
    return np.asarray(3.0 * np.sqrt(np.clip(np.linalg.eigvalsh(p)[:, -1], 0.0, None)))


def _round(value: Any, digits: int = 4) -> Any:
    if value is None:
        return None
    if isinstance(value, float | np.floating):
        return None if not np.isfinite(value) else round(float(value), digits)
    return value


def _facts(stage: str, result: Result, reference: Path | None = None) -> dict[str, Any]:
    metrics = _metrics(result, reference)
    sigma = _sigma3(result)
    n = result.n_features
    facts: dict[str, Any] = {
        "steps": result.steps,
        "sigma3_first_m": _round(float(sigma[1]) if len(sigma) > 1 else float("nan")),
        "sigma3_last_m": _round(float(sigma[-1]) if len(sigma) else float("nan")),
        "sigma3_max_m": _round(float(sigma.max()) if len(sigma) else float("nan")),
        "features_final": int(n[-1]) if len(n) else 0,
        "features_max": int(n.max()) if len(n) else 0,
    }
    for key in (
        "ate_rmse_m",
        "odometry_ate_rmse_m",
        "truth_features",
        "map_rmse_rho_m",
        "map_rmse_phi_deg",
        "anees",
        "spurious",
        "reference_ate_rmse_m",
        "odometry_reference_ate_rmse_m",
    ):
        if metrics.get(key) is not None:
            facts[key] = _round(metrics[key])
    if stage == "prediction" and len(sigma) > 2:
        # The ellipse's longest axis may shrink for a while (heading error undone when the
        # robot drives back), but det P cannot: P' = F P Fᵀ + G Q Gᵀ with det F = 1.
        det = np.linalg.det(result.covariances[1:])
        facts["det_p_nondecreasing_fraction"] = _round(
            float(np.mean(np.diff(det) >= -1e-12 * np.abs(det[1:])))
        )
        facts["det_p_growth"] = _round(float(det[-1] / det[0]), 1) if det[0] > 0 else None
        facts["heading_sigma3_last_deg"] = _round(
            float(3.0 * np.rad2deg(np.sqrt(result.covariances[-1, 2, 2]))), 2
        )
        facts["sigma3_at_half_m"] = _round(float(sigma[len(sigma) // 2]))
    if stage == "state_augmentation" and len(n) > 1:
        dn = np.diff(n)
        facts["state_dim_final"] = 3 + 2 * int(n[-1])
        facts["steps_state_grew_fraction"] = _round(float(np.mean(dn > 0)))
        facts["features_per_step_mean"] = _round(float(np.mean(dn)))
        facts["state_never_shrinks"] = bool(np.all(dn >= 0))
    if stage == "slam" and len(n) > 1:
        half = len(n) // 2
        facts["features_at_half"] = int(n[half])
        facts["sigma3_second_half_max_m"] = _round(float(sigma[half:].max()))
    return facts


def _comparison_facts(
    results: list[Result], configs: tuple[Config, Config], reference: Path | None = None
) -> dict[str, Any]:
    facts: dict[str, Any] = {}
    for result, cfg in zip(results, configs, strict=True):
        key = f"min_observations_{cfg.map.min_observations}"
        metrics = _metrics(result, reference)
        facts[key] = {
            "features_final": int(result.n_features[-1]) if result.steps else 0,
            "features_max": int(result.n_features.max()) if result.steps else 0,
            "spurious_final": metrics.get("spurious"),
            "ate_rmse_m": _round(metrics.get("ate_rmse_m")),
            "reference_ate_rmse_m": _round(metrics.get("reference_ate_rmse_m")),
            "anees": _round(metrics.get("anees")),
        }
    facts["clutter_rate"] = configs[0].sim.clutter_rate
    return facts


def _shows(stage: str, f: dict[str, Any]) -> str:
    if stage == "prediction":
        return (
            f"odometry only, no map: the 3σ position ellipse grows from "
            f"{f['sigma3_first_m']} m to {f['sigma3_last_m']} m (max {f['sigma3_max_m']} m) "
            f"over {f['steps']} steps, 3σ heading {f.get('heading_sigma3_last_deg')}°; "
            f"det P grows at {100 * f.get('det_p_nondecreasing_fraction', 0):.0f}% of steps"
        )
    if stage == "state_augmentation":
        return (
            f"every observation becomes a new feature: the state grows at "
            f"{100 * f.get('steps_state_grew_fraction', 0):.0f}% of steps "
            f"(+{f.get('features_per_step_mean', 0)} features per step) to "
            f"{f['features_final']} features, state dimension {f.get('state_dim_final', 3)}"
        )
    if stage == "slam":
        truth = f" (true lines seen: {f['truth_features']})" if "truth_features" in f else ""
        ate = (
            f"; ATE {f['ate_rmse_m']} m vs odometry {f['odometry_ate_rmse_m']} m"
            if "ate_rmse_m" in f
            else ""
        )
        if "reference_ate_rmse_m" in f:
            ate += (
                f"; ATE vs reference (aligned) {f['reference_ate_rmse_m']} m, odometry "
                f"{f.get('odometry_reference_ate_rmse_m')} m"
            )
        half, final = f.get("features_at_half", 0), f["features_final"]
        if final <= 1.2 * half + 2:
            growth = f"the map levels off at {final} features{truth}, {half} at half time"
        else:
            growth = (
                f"the map keeps growing: {half} features at half time, {final} at the "
                f"end{truth} (not bounded: duplicates of walls already mapped)"
            )
        return f"{growth}; 3σ position stays ≤ {f['sigma3_max_m']} m{ate}"
    keys = [k for k in f if k.startswith("min_observations_")]
    parts = []
    for key in keys:
        v = f[key]
        spur = f", {v['spurious_final']} spurious" if v.get("spurious_final") is not None else ""
        if v.get("reference_ate_rmse_m") is not None:
            spur += f", ATE vs reference {v['reference_ate_rmse_m']} m"
        parts.append(f"{key.replace('_', ' ')}: {v['features_final']} features{spur}")
    if f.get("clutter_rate"):
        parts.append(f"{f['clutter_rate']:g} clutter lines per scan")
    return "; ".join(parts)
