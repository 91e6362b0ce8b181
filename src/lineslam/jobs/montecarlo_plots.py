"""Plots of Monte Carlo summaries and sweeps (PNG, headless Agg, written atomically).

One figure per quantity so each can be dropped into a report: ANEES(t) against its N-run
χ² band, normalized NIS(t) against its per-step band, position and heading RMSE(t). Several
summaries (e.g. standard vs FEJ) share each figure, which is the comparison users ask for.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lineslam.files import prepare_folder
from lineslam.viz.plots import new_figure, save_figure

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from lineslam.jobs.montecarlo import MonteCarloSummary

COLORS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def _label(summary: MonteCarloSummary, i: int) -> str:
    return summary.label or f"run set {i + 1}"


def plot_nees(summaries: Sequence[MonteCarloSummary], path: Path) -> Path:
    """ANEES(t) of each summary with its N-run 95 % band (log scale: divergence is obvious)."""
    fig = new_figure(9, 4.5)
    ax = fig.subplots()
    for i, s in enumerate(summaries):
        color = COLORS[i % len(COLORS)]
        ax.plot(
            s.time_s,
            s.anees_t,
            color=color,
            lw=0.8,
            alpha=0.75,  # several variants overlap: let the one below show through
            label=f"{_label(s, i)}: ANEES {s.anees:.2f} ({s.runs} runs)",
        )
        lo, hi = s.nees_band
        ax.axhspan(lo, hi, color=color, alpha=0.08)
        ax.axhline(lo, color=color, ls=":", lw=0.8)
        ax.axhline(hi, color=color, ls=":", lw=0.8)
    ax.axhline(3.0, color="k", lw=0.6, label="expected (3 dof)")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("robot ANEES (3 dof)")
    ax.set_title("Robot NEES averaged over runs, with the 95 % χ² band")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_nis(summaries: Sequence[MonteCarloSummary], path: Path) -> Path:
    """Average normalized NIS(t) with its per-step band (it depends on the step's total dof)."""
    fig = new_figure(9, 4.5)
    ax = fig.subplots()
    for i, s in enumerate(summaries):
        color = COLORS[i % len(COLORS)]
        ax.plot(
            s.time_s,
            s.nis_t,
            color=color,
            lw=0.8,
            label=f"{_label(s, i)}: mean {s.mean_normalized_nis:.2f}",
        )
        ax.fill_between(
            s.time_s, s.nis_band_t[:, 0], s.nis_band_t[:, 1], color=color, alpha=0.12, lw=0
        )
    ax.axhline(1.0, color="k", lw=0.6)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("NIS / dof (average over runs)")
    ax.set_title("Normalized innovation squared with its 95 % χ² band")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_rmse(summaries: Sequence[MonteCarloSummary], path: Path) -> Path:
    """Position and heading RMSE across runs over time."""
    fig = new_figure(9, 6)
    ax_p, ax_h = fig.subplots(2, 1, sharex=True)
    for i, s in enumerate(summaries):
        color = COLORS[i % len(COLORS)]
        ax_p.plot(s.time_s, s.position_rmse_t, color=color, lw=1.0, label=_label(s, i))
        ax_h.plot(s.time_s, np.rad2deg(s.heading_rmse_t), color=color, lw=1.0)
    ax_p.set_ylabel("position RMSE [m]")
    ax_h.set_ylabel("heading RMSE [deg]")
    ax_h.set_xlabel("time [s]")
    ax_p.set_title("Accuracy across runs")
    ax_p.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def write_montecarlo_plots(summaries: Sequence[MonteCarloSummary], out_dir: Path) -> list[Path]:
    """nees.png, nis.png and rmse.png in ``out_dir``."""
    out = prepare_folder(out_dir)
    return [
        plot_nees(summaries, out / "nees.png"),
        plot_nis(summaries, out / "nis.png"),
        plot_rmse(summaries, out / "rmse.png"),
    ]


def plot_sweep(rows: Sequence[dict[str, Any]], x: str, y: str, path: Path) -> Path:
    """Metric ``y`` against parameter ``x`` over a sweep: each run a dot, the mean a line.

    Rows with another varied parameter are grouped by it (one line per value), so a two-way
    sweep still reads as one figure.
    """
    fig = new_figure(8, 4.5)
    ax = fig.subplots()
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(str(row.get("group", "")), []).append(row)
    for i, (name, members) in enumerate(sorted(groups.items())):
        color = COLORS[i % len(COLORS)]
        xs = [m[x] for m in members if m.get(y) is not None]
        ys = [float(m[y]) for m in members if m.get(y) is not None]
        if not xs:
            continue
        ax.plot(xs, ys, ".", color=color, alpha=0.4, ms=4)
        levels = sorted(set(xs), key=_sort_key)
        means = [
            float(np.mean([v for u, v in zip(xs, ys, strict=True) if u == lv])) for lv in levels
        ]
        ax.plot(levels, means, "-o", color=color, lw=1.2, ms=4, label=name or "mean")
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(f"{y} over the sweep of {x}")
    if len(groups) > 1 or next(iter(groups), ""):
        ax.legend(fontsize=8)
    return _save(fig, path)


def _sort_key(value: Any) -> tuple[int, Any]:
    return (0, float(value)) if isinstance(value, int | float) else (1, str(value))
