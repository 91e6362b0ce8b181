"""Static plots written with every run (PNG). Headless: the Agg backend, no display needed."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from lineslam.evaluate import truth_at_steps
from lineslam.viz.drawing import covariance_ellipse, draw_line_map, draw_truth_map

if TYPE_CHECKING:
    from lineslam.pipeline import Result


def _save(fig: plt.Figure, path: Path) -> Path:
    import io

    from lineslam.files import atomic_write

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return atomic_write(path, buf.getvalue())


def plot_map(result: Result, path: Path, ellipses: int = 30) -> Path:
    """The estimated map with uncertainty, the true map when known, and the three paths."""
    fig, ax = plt.subplots(figsize=(9, 8))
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
    return _save(fig, path)


def write_run_plots(result: Result, out_dir: Path) -> list[Path]:
    """Every plot of a run's results folder."""
    return [plot_map(result, out_dir / "map.png")]
