"""Static plots written with every run (PNG): map, pose error with ±3σ, NEES, map size, step time.

Uses matplotlib's object-oriented API on Agg canvases (``Figure``, never pyplot), so plotting
needs no display and never switches the process-wide backend: a live view window opened in the
same process keeps working.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lineslam.evaluate import chi2_band, pose_errors, step_nees, truth_at_steps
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


def plot_map(result: Result, path: Path, ellipses: int = 30) -> Path:
    """The estimated map with uncertainty, the true map when known, and the three paths."""
    fig = new_figure(9, 8)
    ax = fig.add_subplot()
    tm = result.truth_map
    if tm is not None:
        draw_truth_map(ax, tm.segments, tm.points)
    m = result.map
    draw_line_map(ax, m.kinds, m.values, m.covariances, m.extents)
    truth = truth_at_steps(result)
    if np.isfinite(truth).any():
        ax.plot(truth[:, 0], truth[:, 1], "-", color="k", lw=1.0, label="true path")
    ax.plot(
        result.odometry_poses[:, 0],
        result.odometry_poses[:, 1],
        "--",
        color="tab:orange",
        lw=1.0,
        label="odometry",
    )
    ax.plot(result.poses[:, 0], result.poses[:, 1], "-", color="tab:red", lw=1.2, label="EKF-SLAM")
    if result.steps:
        for k in np.linspace(0, result.steps - 1, min(ellipses, result.steps)).astype(int):
            ax.add_patch(
                covariance_ellipse(
                    result.poses[k, :2],
                    result.covariances[k, :2, :2],
                    fill=False,
                    color="tab:red",
                    lw=0.6,
                )
            )
    ax.plot([], [], "-", color="tab:blue", lw=2, label=f"line map ({len(m)} features, ±2σ ρ)")
    if tm is not None and tm.segments.size:
        ax.plot([], [], "-", color="0.6", lw=4, alpha=0.5, label="true map")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{result.source_name or 'run'} — {result.config.stage}, {result.steps} steps")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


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
    running = np.convolve(values[ok], np.ones(window) / window, mode="same")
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


def write_run_plots(result: Result, out_dir: Path) -> list[Path]:
    """Every plot of a run's results folder (the truth-based ones only when truth is known)."""
    out_dir = Path(out_dir)
    written = [plot_map(result, out_dir / "map.png")]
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
