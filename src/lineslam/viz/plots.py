"""Static plots written with every run (PNG): map, pose error with ±3σ, NEES, map size, step time.

Uses matplotlib's object-oriented API on Agg canvases (``Figure``, never pyplot), so plotting
needs no display and never switches the process-wide backend: a live view window opened in the
same process keeps working.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lineslam.evaluate import (
    PathTrack,
    chi2_band,
    dead_reckoning_tracks,
    pose_errors,
    step_nees,
    truth_at_steps,
)
from lineslam.viz.drawing import covariance_ellipse, draw_line_map, draw_truth_map

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from lineslam.slam.telemetry import Result


def new_figure(width: float, height: float) -> Figure:
    """A figure on its own Agg canvas: no pyplot, so no global backend switch."""
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: Path, dpi: int = 120) -> Path:
    """Render to PNG in memory, then write atomically."""
    from lineslam.files import atomic_write

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write(path, buf.getvalue())


def _elapsed(result: Result) -> np.ndarray:
    """Data time of each step since the first one [s]."""
    return result.stamps - result.stamps[0] if result.steps else result.stamps


def _map_label(kinds: np.ndarray) -> str:
    """The legend entry of the estimated map: what it holds (lines, points or both)."""
    from lineslam.features.base import FeatureKind

    lines = int(np.count_nonzero(kinds == int(FeatureKind.LINE)))
    points = int(np.count_nonzero(kinds == int(FeatureKind.POINT)))
    parts = []
    if lines or not points:
        parts.append(f"{lines} lines, ±2σ ρ")
    if points:
        parts.append(f"{points} point landmarks, 95% ellipses")
    kind = "line map" if not points else "point map" if not lines else "map"
    return f"{kind} ({'; '.join(parts)})"


def truth_label(source_kind: str) -> str:
    """The source's own poses, named for what they are: a simulator's and Vicon's are the true
    path; a real log's (a corrected log, a noise-added log's original poses) are a reference
    with errors of their own."""
    if source_kind == "sim":
        return "true path"
    if source_kind == "mrclam":
        return "true path (Vicon)"
    return "reference path (the log's own poses)"


def plot_map(
    result: Result,
    path: Path,
    ellipses: int = 30,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
    tracks: list[PathTrack] | None = None,
) -> Path:
    """The estimated map with uncertainty, the true map when known, and the paths: truth,
    the reference (``(stamps, poses)``, SE(2)-aligned to the estimate, as the aligned ATE
    is measured), the wheel odometry, the motion input's dead reckoning when it is another
    (ICP), and the estimate with 95% pose ellipses. The legend sits beside the axes, off the
    data."""
    from matplotlib.lines import Line2D

    fig = new_figure(12, 8)
    ax = fig.add_subplot()
    handles: list[object] = []
    tm = result.truth_map
    if tm is not None:
        draw_truth_map(ax, tm.segments, tm.points)
        if tm.segments.size:
            handles.append(Line2D([], [], color="0.6", lw=4, alpha=0.5, label="true walls"))
        if tm.points.size:
            handles.append(
                Line2D([], [], ls="", marker="x", color="0.3", ms=6, label="true landmarks")
            )
    m = result.map
    draw_line_map(ax, m.kinds, m.values, m.covariances, m.extents)
    from lineslam.features.base import FeatureKind

    only_points = m.kinds.size > 0 and bool(np.all(m.kinds == int(FeatureKind.POINT)))
    style: dict[str, Any] = {"ls": "", "marker": "o", "ms": 4} if only_points else {"lw": 2}
    handles.append(Line2D([], [], color="tab:blue", label=_map_label(m.kinds), **style))
    truth = truth_at_steps(result)
    if np.isfinite(truth).any():
        label = truth_label(result.config.source.kind)
        (h,) = ax.plot(truth[:, 0], truth[:, 1], "-", color="k", lw=1.0, label=label)
        handles.append(h)
    if reference is not None:
        handles += _draw_reference(ax, result, reference)
    for label, poses, line, color in path_layers(result, tracks):
        (h,) = ax.plot(poses[:, 0], poses[:, 1], line, color=color, lw=1.0, label=label)
        handles.append(h)
    (h,) = ax.plot(
        result.poses[:, 0], result.poses[:, 1], "-", color="tab:red", lw=1.2, label="EKF-SLAM"
    )
    handles.append(h)
    handles += _draw_pose_ellipses(ax, result, ellipses)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{result.source_name or 'run'} — {result.config.stage}, {result.steps} steps")
    ax.legend(
        handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, borderaxespad=0.0
    )
    ax.grid(alpha=0.3)
    fig.subplots_adjust(left=0.07, right=0.70, top=0.94, bottom=0.07)
    return save_figure(fig, path)


def _draw_reference(
    ax: Axes, result: Result, reference: tuple[np.ndarray, np.ndarray]
) -> list[object]:
    """The reference at the run's stamps, SE(2)-aligned to the estimate (as the aligned ATE)."""
    from lineslam.evaluate import align_se2, matched_reference

    if result.steps < 2:
        return []
    ref = matched_reference(reference[0], reference[1], result.stamps)
    ok = np.all(np.isfinite(ref), axis=1)
    if ok.sum() < 2:
        return []
    rot, t = align_se2(ref[ok], result.poses[ok])
    moved = ref[ok, :2] @ rot.T + t
    (h,) = ax.plot(
        moved[:, 0], moved[:, 1], "-", color="tab:green", lw=1.0,
        label="reference (SE(2)-aligned)",
    )  # fmt: skip
    return [h]


def _draw_pose_ellipses(ax: Axes, result: Result, count: int) -> list[object]:
    """95% position ellipses at ``count`` steps spread over the run, and their legend entry."""
    from matplotlib.patches import Ellipse

    if not result.steps:
        return []
    for k in np.linspace(0, result.steps - 1, min(count, result.steps)).astype(int):
        ax.add_patch(
            covariance_ellipse(
                result.poses[k, :2],
                result.covariances[k, :2, :2],
                fill=False,
                color="tab:red",
                lw=0.6,
            )
        )
    proxy = Ellipse(
        (0, 0), 1, 0.5, fill=False, color="tab:red", lw=0.6,
        label="EKF-SLAM 95% position ellipses",
    )  # fmt: skip
    return [proxy]


def path_layers(
    result: Result, tracks: list[PathTrack] | None = None
) -> list[tuple[str, np.ndarray, str, str]]:
    """(label, poses, line style, colour) of the dead-reckoning paths drawn on the map: the
    wheel odometry, and the motion input's own dead reckoning when it is another."""
    tracks = dead_reckoning_tracks(result, None) if tracks is None else tracks
    styles = [("--", "tab:orange"), (":", "tab:purple"), ("-.", "tab:brown")]
    return [(t.label, t.poses, *styles[i % len(styles)]) for i, t in enumerate(tracks)]


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Centred running mean whose window shrinks at both ends (no zero padding, so the curve
    does not fall towards the ends as ``np.convolve(mode="same")`` does)."""
    v = np.asarray(values, dtype=float)
    n = v.size
    if n == 0:
        return v
    half = max(0, int(window) // 2)
    csum = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(n)
    lo = np.clip(i - half, 0, n)
    hi = np.clip(i + half + 1, 0, n)
    return (csum[hi] - csum[lo]) / (hi - lo)


def plot_pose_error(result: Result, path: Path) -> Path | None:
    """x, y and heading error over time with the filter's own ±3σ bounds (needs truth).

    A consistent filter keeps its error inside ±3σ almost always; an error that leaves the
    bounds and stays out is the classic sign of overconfidence.
    """
    truth = truth_at_steps(result)
    ok = np.all(np.isfinite(truth), axis=1)
    if not ok.any():
        return None
    t = _elapsed(result)[ok]
    err = pose_errors(result.poses[ok], truth[ok])
    sigma = np.sqrt(np.clip(np.diagonal(result.covariances[ok], axis1=1, axis2=2), 0.0, None))
    fig = new_figure(9, 7)
    axes = fig.subplots(3, 1, sharex=True)
    names = ("x error [m]", "y error [m]", "heading error [deg]")
    scale = (1.0, 1.0, float(np.rad2deg(1.0)))
    for k, ax in enumerate(axes):
        e, s = err[:, k] * scale[k], 3.0 * sigma[:, k] * scale[k]
        ax.fill_between(t, -s, s, color="tab:red", alpha=0.15, lw=0, label="±3σ")
        ax.plot(t, s, color="tab:red", lw=0.8)
        ax.plot(t, -s, color="tab:red", lw=0.8)
        ax.plot(t, e, color="k", lw=0.9, label="error")
        inside = float(np.mean(np.abs(e) <= s)) if len(e) else float("nan")
        ax.set_ylabel(names[k])
        ax.set_title(f"inside ±3σ: {100 * inside:.1f}% of steps", fontsize=8, loc="right")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("data time [s]")
    fig.suptitle(f"{result.source_name or 'run'} — pose error and ±3σ ({result.config.stage})")
    return save_figure(fig, path)


def plot_nees(result: Result, path: Path, confidence: float = 0.95) -> Path | None:
    """Pose NEES per step with the two-sided χ²(3) band of one run (needs truth)."""
    values = step_nees(result)
    ok = np.isfinite(values)
    if not ok.any():
        return None
    t = _elapsed(result)
    lo, hi = chi2_band(3, 1, confidence)
    fig = new_figure(9, 4.5)
    ax = fig.add_subplot()
    ax.axhspan(lo, hi, color="tab:green", alpha=0.15, lw=0, label=f"{confidence:.0%} χ²(3) band")
    ax.plot(t[ok], values[ok], color="0.3", lw=0.7, label="NEES")
    window = max(1, min(50, int(ok.sum()) // 10))
    running = running_mean(values[ok], window)
    ax.plot(t[ok], running, color="tab:blue", lw=1.4, label=f"running mean ({window} steps)")
    ax.axhline(3.0, color="tab:green", lw=0.8, ls="--", label="expected (3)")
    positive = values[ok][values[ok] > 0]
    if positive.size:
        ax.set_yscale("log")
    inside = float(np.mean((values[ok] >= lo) & (values[ok] <= hi)))
    anees = float(np.mean(values[ok]))
    ax.set_title(
        f"{result.source_name or 'run'} — pose NEES: mean {anees:.2f}, "
        f"{100 * inside:.1f}% of steps inside the band"
    )
    ax.set_xlabel("data time [s]")
    ax.set_ylabel("NEES")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return save_figure(fig, path)


def plot_map_size(result: Result, path: Path) -> Path:
    """Confirmed features after each step: grows without bound in the augmentation stage,
    levels off once SLAM has seen the whole environment."""
    fig = new_figure(9, 4)
    ax = fig.add_subplot()
    t = _elapsed(result)
    ax.plot(t, result.n_features, color="tab:blue", lw=1.2, label="features in the state")
    tm = result.truth_map
    if tm is not None and tm.lines.size:
        from lineslam.evaluate import distinct_lines

        ax.axhline(
            distinct_lines(tm.lines),
            color="0.5",
            ls="--",
            lw=0.9,
            label="distinct true lines",
        )
    ax.set_xlabel("data time [s]")
    ax.set_ylabel("features")
    final = int(result.n_features[-1]) if result.steps else 0
    ax.set_title(f"{result.source_name or 'run'} — map size (final {final})")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_step_time(result: Result, path: Path) -> Path:
    """Wall-clock time of each filter step and its parts (the filter's real-time budget)."""
    fig = new_figure(9, 4.5)
    ax: Axes = fig.add_subplot()
    t = _elapsed(result)
    colors = {
        "predict": "tab:orange",
        "associate": "tab:green",
        "update": "tab:red",
        "augment": "tab:purple",
    }
    for key, color in colors.items():
        values = result.timings.get(key)
        if values is not None and len(values) and np.any(values > 0):
            ax.plot(t, 1e3 * values, color=color, lw=0.6, alpha=0.8, label=key)
    step = result.timings.get("step")
    if step is not None and len(step):
        ax.plot(t, 1e3 * step, color="k", lw=0.9, label="whole step")
        positive = step[step > 0]
        if positive.size:
            ax.set_yscale("log")
        ax.set_title(
            f"{result.source_name or 'run'} — time per filter step: "
            f"mean {1e3 * float(np.mean(step)):.2f} ms, max {1e3 * float(np.max(step)):.2f} ms"
        )
    ax.set_xlabel("data time [s]")
    ax.set_ylabel("time [ms]")
    ax.legend(loc="upper left", fontsize=8, ncol=5)
    ax.grid(alpha=0.3, which="both")
    return save_figure(fig, path)


def write_run_plots(
    result: Result,
    out_dir: Path,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
    tracks: list[PathTrack] | None = None,
) -> list[Path]:
    """Every plot of a run's results folder (the truth-based ones only when truth is known);
    ``reference`` (stamps, poses) and the dead-reckoning ``tracks`` are drawn on the map."""
    out_dir = Path(out_dir)
    written = [plot_map(result, out_dir / "map.png", reference=reference, tracks=tracks)]
    if result.steps == 0:
        return written
    for extra in (
        plot_pose_error(result, out_dir / "pose_error.png"),
        plot_nees(result, out_dir / "nees.png"),
        plot_map_size(result, out_dir / "map_size.png"),
        plot_step_time(result, out_dir / "step_time.png"),
    ):
        if extra is not None:
            written.append(extra)
    return written
