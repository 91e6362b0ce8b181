"""The picture of one filter step, shared by the live view (a window) and the videos (Agg).

``Frame`` owns a matplotlib Figure with a map panel (:class:`MapScene`: true map, line map over
each feature's observed extent with its ±2σ(ρ) band, tentative and spurious features, the scan,
the extracted lines coloured by whether they matched, association links, the three paths and
the robot with its 95% ellipse) and three telemetry panels (:class:`Telemetry`: 3σ position vs
error, map size, NEES in its χ² band or the step time).

Artists are created once and only their data change per frame: a 1280×720 frame of a map with
thousands of features renders in tens of milliseconds. Works with the object-oriented API only
(no pyplot), so rendering never needs a display; the live view passes its own pyplot figure.
``record(step)`` is cheap (history only) and must see every step; ``show(step)`` updates the
artists and is only needed for the steps that are drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.artist import Artist
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon
from matplotlib.text import Text

from lineslam.evaluate import chi2_band
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import transform_points
from lineslam.viz.shapes import (
    association_links,
    band_segments,
    ellipse_polyline,
    ellipse_polylines,
    feature_segments,
    position_sigma,
    robot_triangle,
    scan_in_world,
    tentative_segments,
    world_segments,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from lineslam.frontend.line_extraction import LineExtractionParams
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import StepOutput

DEFAULT_SIZE = (1280, 720)
DPI = 100

C_MAP = "tab:blue"
C_SPURIOUS = "magenta"
C_TENTATIVE = "tab:purple"
C_MATCHED = "tab:green"
C_NEW = "tab:orange"
C_SCAN = "0.1"
C_TRUTH_MAP = "0.72"
C_ESTIMATE = "tab:red"
C_ODOMETRY = "tab:orange"
C_TRUTH = "black"

NEES_BAND = chi2_band(3, 1, 0.95)
#: Scan points farther than this from the robot do not widen the view.
SCAN_BOUNDS_M = 10.0


# -- history ----------------------------------------------------------------------------------


class _Buffer:
    """A growable (n, width) float array (amortised O(1) append)."""

    def __init__(self, width: int) -> None:
        self._data = np.full((64, width), np.nan)
        self._n = 0

    def append(self, row: FloatArray | list[float]) -> None:
        if self._n == len(self._data):
            grown = np.full((2 * len(self._data), self._data.shape[1]), np.nan)
            grown[: self._n] = self._data
            self._data = grown
        self._data[self._n] = row
        self._n += 1

    @property
    def values(self) -> FloatArray:
        return self._data[: self._n]

    def __len__(self) -> int:
        return self._n


@dataclass
class Trail:
    """What a frame needs from past steps: the paths and the telemetry series."""

    estimate: _Buffer = field(default_factory=lambda: _Buffer(3))
    odometry: _Buffer = field(default_factory=lambda: _Buffer(3))
    truth: _Buffer = field(default_factory=lambda: _Buffer(3))
    # t, 3σ position, position error, features, tentative, spurious, NEES, step ms
    series: _Buffer = field(default_factory=lambda: _Buffer(8))
    t0: float | None = None
    labelled: bool = False  # the source labels observations with true walls (simulator)

    def add(self, step: StepOutput) -> None:
        if self.t0 is None:
            self.t0 = step.stamp
        obs = step.observations
        if obs is not None and obs.truth_ids is not None:
            self.labelled = True
        truth = step.truth_pose
        self.estimate.append(step.pose)
        self.odometry.append(step.odometry_pose)
        self.truth.append(np.full(3, np.nan) if truth is None else truth)
        err = np.nan if truth is None else float(np.hypot(*(step.pose[:2] - truth[:2])))
        m = step.map
        lines = m.kinds == FeatureKind.LINE
        spurious = int(np.count_nonzero(m.truth_ids[lines] < 0)) if self.labelled else np.nan
        self.series.append(
            [
                step.stamp - self.t0,
                3.0 * position_sigma(step.pose_covariance),
                err,
                len(m),
                len(m.tentative),
                spurious,
                step.nees,
                1e3 * step.timings.get("step", np.nan),
            ]
        )

    def __len__(self) -> int:
        return len(self.estimate)


# -- the map panel ------------------------------------------------------------------------------


class _Bounds:
    """View limits that only grow (with a margin), so a video does not jitter."""

    def __init__(self, margin: float = 0.2) -> None:
        self.margin = margin
        self.box: FloatArray | None = None  # x0, x1, y0, y1

    def expand(self, points: FloatArray) -> bool:
        pts = points[np.all(np.isfinite(points), axis=1)]
        if len(pts) == 0:
            return False
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if self.box is not None:
            x0, x1, y0, y1 = self.box
            if lo[0] >= x0 and hi[0] <= x1 and lo[1] >= y0 and hi[1] <= y1:
                return False
            lo = np.minimum(lo, [x0, y0])
            hi = np.maximum(hi, [x1, y1])
        span = max(float(np.max(hi - lo)), 4.0)
        pad = self.margin * span
        self.box = np.array([lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad])
        return True

    @property
    def span(self) -> float:
        if self.box is None:
            return 10.0
        return float(max(self.box[1] - self.box[0], self.box[3] - self.box[2]))


def _segments_or_empty(segs: FloatArray) -> FloatArray:
    return segs if len(segs) else np.zeros((0, 2, 2))


class MapScene:
    """The map panel: every artist is made once; ``update`` only changes data."""

    def __init__(
        self,
        ax: Axes,
        truth_map: TruthMap | None = None,
        scan_params: LineExtractionParams | None = None,
        bounds: _Bounds | None = None,
    ) -> None:
        self.ax = ax
        self.truth_map = truth_map
        self.scan_params = scan_params
        self.bounds = bounds if bounds is not None else _Bounds()
        ax.grid(alpha=0.25, lw=0.5)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x [m]", fontsize=8, labelpad=1)
        ax.set_ylabel("y [m]", fontsize=8, labelpad=1)
        if truth_map is not None:
            if truth_map.segments.size:
                ax.add_collection(
                    LineCollection(
                        list(truth_map.segments), colors=C_TRUTH_MAP, lw=4.5, alpha=0.6, zorder=0
                    )
                )
                self.bounds.expand(truth_map.segments.reshape(-1, 2))
            if truth_map.points.size:
                ax.plot(*truth_map.points.T, "x", color="0.45", ms=6, zorder=0)
                self.bounds.expand(truth_map.points)
        self.bands = LineCollection([], colors=C_MAP, lw=0.6, alpha=0.55, zorder=2)
        self.lines = LineCollection([], colors=C_MAP, lw=2.0, zorder=3, capstyle="butt")
        self.tentative = LineCollection(
            [], colors=C_TENTATIVE, lw=1.3, linestyles=(0, (3, 2)), zorder=3
        )
        self.point_ellipses = LineCollection([], colors=C_MAP, lw=0.8, zorder=3)
        self.obs = LineCollection([], lw=3.0, alpha=0.75, zorder=4, capstyle="round")
        self.links = LineCollection([], colors=C_MATCHED, lw=0.9, linestyles=":", zorder=4)
        for coll in (self.bands, self.lines, self.tentative, self.point_ellipses):
            ax.add_collection(coll)
        ax.add_collection(self.obs)
        ax.add_collection(self.links)
        (self.points,) = ax.plot([], [], "o", color=C_MAP, ms=3.5, zorder=3)
        (self.point_obs,) = ax.plot([], [], "+", color=C_MATCHED, ms=6, zorder=4)
        (self.scan,) = ax.plot([], [], ".", color=C_SCAN, ms=2.4, mew=0, zorder=1)
        (self.truth_path,) = ax.plot([], [], "-", color=C_TRUTH, lw=0.9, zorder=2)
        (self.odom_path,) = ax.plot([], [], "--", color=C_ODOMETRY, lw=0.9, zorder=2)
        (self.est_path,) = ax.plot([], [], "-", color=C_ESTIMATE, lw=1.2, zorder=5)
        (self.ellipse,) = ax.plot([], [], "-", color=C_ESTIMATE, lw=1.3, zorder=6)
        self.robot = Polygon(np.zeros((4, 2)), closed=True, color=C_ESTIMATE, zorder=7)
        ax.add_patch(self.robot)
        self.info: Text = ax.text(
            0.01,
            0.99,
            "",
            transform=ax.transAxes,
            va="top",
            ha="left",
            fontsize=8,
            family="monospace",
            zorder=10,
            bbox={"facecolor": "white", "alpha": 0.75, "edgecolor": "0.8", "pad": 3},
        )
        # Drawn in this order (blitting ignores zorder): scan points on top of the lines.
        self.dynamic: list[Artist] = [
            self.bands,
            self.lines,
            self.tentative,
            self.point_ellipses,
            self.points,
            self.truth_path,
            self.odom_path,
            self.est_path,
            self.obs,
            self.scan,
            self.links,
            self.point_obs,
            self.ellipse,
            self.robot,
            self.info,
        ]
        for artist in self.dynamic:
            artist.set_animated(True)
        self.layout_changed = True
        self.apply_bounds()

    def apply_bounds(self) -> None:
        """Limits holding the bounds at one scale on both axes (equal aspect, fixed box)."""
        if self.bounds.box is None:
            return
        x0, x1, y0, y1 = self.bounds.box
        fig_w, fig_h = self.ax.get_figure(root=True).get_size_inches()  # type: ignore[union-attr]
        pos = self.ax.get_position()
        box_ratio = (pos.width * fig_w) / max(pos.height * fig_h, 1e-9)  # width / height
        w, h = x1 - x0, y1 - y0
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        if w / h < box_ratio:
            w = h * box_ratio
        else:
            h = w / box_ratio
        self.ax.set_xlim(cx - 0.5 * w, cx + 0.5 * w)
        self.ax.set_ylim(cy - 0.5 * h, cy + 0.5 * h)
        self.layout_changed = True

    def update(self, step: StepOutput, trail: Trail) -> None:
        m = step.map
        pose = step.pose
        lines = m.kinds == FeatureKind.LINE
        drawn = feature_segments(m.kinds, m.values, m.extents)
        line_segs = drawn[lines]
        self.lines.set_segments(list(_segments_or_empty(line_segs)))
        if trail.labelled and lines.any():
            spurious = m.truth_ids[lines] < 0
            self.lines.set_colors([C_SPURIOUS if s else C_MAP for s in spurious])
            self.lines.set_linewidth(np.where(spurious, 2.6, 2.0).tolist())
        else:
            self.lines.set_colors(C_MAP)
            self.lines.set_linewidth(2.0)
        self.bands.set_segments(
            list(band_segments(line_segs, m.values[lines], m.covariances[lines]))
        )
        pts = ~lines
        self.points.set_data(m.values[pts, 0], m.values[pts, 1])
        self.point_ellipses.set_segments(list(ellipse_polylines(m.values[pts], m.covariances[pts])))
        self.tentative.set_segments(
            list(tentative_segments(m.tentative, pose, half=max(0.6, 0.04 * self.bounds.span)))
        )

        # Observations of this step, in the world frame through the estimated pose.
        obs = step.observations
        n_lines = 0 if obs is None else len(obs)
        obs_world = np.zeros((0, 2, 2)) if obs is None else world_segments(pose, obs.endpoints)
        line_assoc = step.associations[step.associations[:, 0] < n_lines]
        links, matched = association_links(obs_world, line_assoc, m.ids, drawn)
        is_matched = np.zeros(n_lines, dtype=bool)
        is_matched[matched] = True
        self.obs.set_segments(list(obs_world))
        self.obs.set_colors([C_MATCHED if k else C_NEW for k in is_matched])
        point_links = self._point_observations(step, n_lines, drawn)
        self.links.set_segments(list(links) + point_links)

        scan_world = self._scan_world(step)
        self.scan.set_data(scan_world[:, 0], scan_world[:, 1])

        est = trail.estimate.values
        self.est_path.set_data(est[:, 0], est[:, 1])
        odo = trail.odometry.values
        self.odom_path.set_data(odo[:, 0], odo[:, 1])
        tru = trail.truth.values
        self.truth_path.set_data(tru[:, 0], tru[:, 1])

        # Far scan points (80 m no-returns of real lasers) would zoom the view out for nothing.
        near = scan_world[np.hypot(*(scan_world - pose[:2]).T) <= SCAN_BOUNDS_M]
        grown = self.bounds.expand(
            np.vstack(
                (
                    pose[None, :2],
                    tru[-1:, :2],
                    line_segs.reshape(-1, 2),
                    near,
                    m.values[pts],
                )
            )
        )
        if grown:
            self.apply_bounds()
        self.ellipse.set_data(*ellipse_polyline(pose[:2], step.pose_covariance[:2, :2]).T)
        self.robot.set_xy(robot_triangle(pose, max(0.25, 0.025 * self.bounds.span)))
        self.info.set_text(self._describe(step, is_matched, trail.t0))

    def _point_observations(self, step: StepOutput, n_lines: int, drawn: FloatArray) -> list:
        pobs = step.point_observations
        if pobs is None or len(pobs) == 0:
            self.point_obs.set_data([], [])
            return []
        r, b = pobs.measurements[:, 0], pobs.measurements[:, 1]
        world = transform_points(step.pose, np.column_stack((r * np.cos(b), r * np.sin(b))))
        self.point_obs.set_data(world[:, 0], world[:, 1])
        index = {int(fid): i for i, fid in enumerate(step.map.ids)}
        out = []
        for oi, fid in step.associations:
            j = index.get(int(fid))
            k = int(oi) - n_lines
            if j is not None and 0 <= k < len(world):
                out.append(np.array([world[k], drawn[j, 0]]))
        return out

    def _scan_world(self, step: StepOutput) -> FloatArray:
        return scan_in_world(step.scan, step.pose, self.scan_params)

    @staticmethod
    def _describe(step: StepOutput, is_matched: np.ndarray, t0: float | None) -> str:
        m = step.map
        n_obs = len(is_matched)
        matched = int(is_matched.sum())
        elapsed = step.stamp - (t0 if t0 is not None else step.stamp)
        text = (
            f"step {step.index:5d}   t = {elapsed:.1f} s\n"
            f"map {len(m):4d} features (+{len(m.tentative)} tentative)  "
            f"state {3 + 2 * len(m)}\n"
            f"lines seen {n_obs:3d}: {matched} matched, {n_obs - matched} not\n"
            f"3σ position {3.0 * position_sigma(step.pose_covariance):.3f} m"
        )
        if np.isfinite(step.nees):
            text += f"   NEES {step.nees:.2f}"
        return text


def legend_handles(labelled: bool = True, truth: bool = True) -> list[Line2D | Patch]:
    """Proxy artists for the legend of a map panel."""
    handles: list[Line2D | Patch] = []
    if truth:
        handles.append(Line2D([], [], color=C_TRUTH_MAP, lw=4.5, alpha=0.6, label="true map"))
    handles += [
        Line2D([], [], color=C_MAP, lw=2, label="line map (±2σ ρ)"),
        Line2D([], [], color=C_TENTATIVE, lw=1.3, ls=(0, (3, 2)), label="tentative"),
    ]
    if labelled:
        handles.append(Line2D([], [], color=C_SPURIOUS, lw=2.6, label="spurious (clutter)"))
    handles += [
        Line2D([], [], color=C_MATCHED, lw=3, label="line seen: matched"),
        Line2D([], [], color=C_NEW, lw=3, label="line seen: not matched"),
        Line2D([], [], color=C_MATCHED, lw=0.9, ls=":", label="association"),
        Line2D([], [], color=C_SCAN, marker=".", ls="", label="scan"),
    ]
    if truth:
        handles.append(Line2D([], [], color=C_TRUTH, lw=0.9, label="true path"))
    handles += [
        Line2D([], [], color=C_ODOMETRY, lw=0.9, ls="--", label="odometry only"),
        Line2D([], [], color=C_ESTIMATE, lw=1.2, label="estimate, 95% ellipse"),
    ]
    return handles


# -- telemetry --------------------------------------------------------------------------------


class Telemetry:
    """Three small time series: 3σ position vs error, map size, NEES (or step time)."""

    def __init__(self, axes: list[Axes]) -> None:
        self.axes = axes
        a0, a1, a2 = axes
        for ax in axes:
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.25, lw=0.5)
        a2.set_xlabel("data time [s]", fontsize=8, labelpad=1)
        a0.set_title("pose uncertainty", fontsize=9, pad=3)
        (self.sigma,) = a0.plot([], [], color=C_ESTIMATE, lw=1.2, label="3σ position")
        (self.error,) = a0.plot([], [], color=C_TRUTH, lw=0.9, label="|position error|")
        a0.set_ylabel("[m]", fontsize=8, labelpad=1)
        a0.legend(loc="upper left", fontsize=7)
        a1.set_title("map size", fontsize=9, pad=3)
        (self.features,) = a1.plot([], [], color=C_MAP, lw=1.2, label="features in the state")
        (self.tentative,) = a1.plot([], [], color=C_TENTATIVE, lw=1.0, label="tentative")
        (self.spurious,) = a1.plot([], [], color=C_SPURIOUS, lw=1.2, label="spurious in the map")
        a1.legend(loc="upper left", fontsize=7)
        self._nees_mode: bool | None = None
        (self.third,) = a2.plot([], [], color="tab:gray", lw=0.8)
        self._band = a2.axhspan(*NEES_BAND, color="tab:green", alpha=0.15, lw=0)
        self._band.set_visible(False)
        self.dynamic: list[Artist] = [
            self.sigma,
            self.error,
            self.features,
            self.tentative,
            self.spurious,
            self.third,
        ]
        for artist in self.dynamic:
            artist.set_animated(True)
        self.layout_changed = True
        self._limits = [_Limits(a) for a in axes]

    def _set_mode(self, nees: bool) -> None:
        if self._nees_mode == nees:
            return
        self._nees_mode = nees
        a2 = self.axes[2]
        if nees:
            a2.set_title("pose NEES (3 dof) and its 95% χ² band", fontsize=9, pad=3)
            a2.set_yscale("log")
            a2.set_ylabel("")
            self._band.set_visible(True)
        else:
            a2.set_title("time per filter step", fontsize=9, pad=3)
            a2.set_yscale("linear")
            a2.set_ylabel("[ms]", fontsize=8, labelpad=1)
        self._limits[2] = _Limits(a2, log=nees)
        self.layout_changed = True

    def update(self, trail: Trail) -> None:
        s = trail.series.values
        if len(s) == 0:
            return
        t = s[:, 0]
        t_max = max(float(t[-1]), 1.0)
        self.sigma.set_data(t, s[:, 1])
        self.error.set_data(t, s[:, 2])
        self.features.set_data(t, s[:, 3])
        self.tentative.set_data(t, s[:, 4])
        self.spurious.set_data(t, s[:, 5])
        nees_known = bool(np.isfinite(s[:, 6]).any())
        self._set_mode(nees_known)
        third = s[:, 6] if nees_known else s[:, 7]
        self.third.set_data(t, third)
        changed = False
        for lim in self._limits:
            changed |= lim.fit_x(t_max)
        changed |= self._limits[0].fit_y(s[:, 1:3], floor=0.05)
        changed |= self._limits[1].fit_y(s[:, 3:6], floor=5.0)
        changed |= self._limits[2].fit_y(third[:, None], floor=20.0 if nees_known else 1.0)
        self.layout_changed |= changed


def _top(values: FloatArray) -> float:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 1.0
    return max(float(finite.max()) * 1.1, 1e-3)


class _Limits:
    """Axis limits that grow in coarse steps, so the (cached) ticks change rarely."""

    def __init__(self, ax: Axes, log: bool = False) -> None:
        self.ax = ax
        self.log = log
        self.x_max = 0.0
        self.y: tuple[float, float] | None = None

    def fit_x(self, t_max: float) -> bool:
        if t_max <= self.x_max:
            return False
        self.x_max = _nice_ceil(1.3 * t_max)
        self.ax.set_xlim(0.0, self.x_max)
        return True

    def fit_y(self, values: FloatArray, floor: float = 1.0) -> bool:
        finite = values[np.isfinite(values)]
        if self.log:
            finite = finite[finite > 0]
            lo = min(float(finite.min()), 0.05) if finite.size else 0.05
            hi = max(float(finite.max()), floor) if finite.size else floor
            if self.y is not None and lo >= self.y[0] and hi <= self.y[1]:
                return False
            self.y = (10.0 ** np.floor(np.log10(lo)), 10.0 ** np.ceil(np.log10(hi) + 0.3))
        else:
            hi = max(float(finite.max()), 0.0) if finite.size else 0.0
            hi = max(hi, 1e-3 * floor)
            if self.y is not None and hi <= self.y[1]:
                return False
            self.y = (0.0, max(_nice_ceil(1.6 * hi), floor if hi <= floor else 0.0))
        self.ax.set_ylim(*self.y)
        return True


def _nice_ceil(value: float) -> float:
    """The smallest of 1, 1.25, 1.5, 2, 2.5, 3, 4, 5, 6, 7.5, 8 × 10^k that is ≥ value."""
    if value <= 0:
        return 1.0
    exp = np.floor(np.log10(value))
    for mantissa in (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.5, 8.0, 10.0):
        candidate = mantissa * 10.0**exp
        if candidate >= value * (1 - 1e-12):
            return float(candidate)
    return float(10.0 ** (exp + 1))


# -- frames -----------------------------------------------------------------------------------


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    w, h = int(size[0]), int(size[1])
    if w < 320 or h < 240 or w % 2 or h % 2:
        raise ValueError(f"frame size must be even and at least 320×240, got {w}×{h}")
    return w, h


def _agg_figure(size: tuple[int, int]) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    w, h = size
    fig = Figure(figsize=(w / DPI, h / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


class _Blitter:
    """Draw a figure as a cached background (axes, ticks, legends) plus its animated artists.

    Text is what costs in matplotlib (tick labels, legends): drawing it once and re-using the
    pixels until some limits change makes a frame ~10× cheaper.
    """

    def __init__(self, fig: Figure) -> None:
        self.fig = fig
        self._background: object | None = None
        self._size: tuple[int, int] | None = None
        self.full_draws = 0

    def draw(self, dynamic: list[Artist], layout_changed: bool) -> None:
        canvas = self.fig.canvas
        size = canvas.get_width_height()
        if layout_changed or self._background is None or size != self._size:
            canvas.draw()
            self._background = canvas.copy_from_bbox(self.fig.bbox)  # type: ignore[attr-defined]
            self._size = size
            self.full_draws += 1
        else:
            canvas.restore_region(self._background)  # type: ignore[attr-defined]
        for artist in dynamic:
            self.fig.draw_artist(artist)

    def invalidate(self) -> None:
        self._background = None


def canvas_rgb(fig: Figure) -> np.ndarray:
    """The pixels of ``fig``'s (drawn) Agg canvas as an (h, w, 3) uint8 array."""
    buf = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
    return np.ascontiguousarray(buf[:, :, :3])


class Frame:
    """A map panel and three telemetry panels; one per view or video."""

    def __init__(
        self,
        truth_map: TruthMap | None = None,
        *,
        size: tuple[int, int] = DEFAULT_SIZE,
        title: str = "",
        scan_params: LineExtractionParams | None = None,
        figure: Figure | None = None,
    ) -> None:
        self.size = _check_size(size)
        self.figure = figure if figure is not None else _agg_figure(self.size)
        fig = self.figure
        fig.set_facecolor("white")
        map_ax = fig.add_axes((0.045, 0.15, 0.56, 0.78))
        tele = [fig.add_axes((0.67, 0.70 - 0.30 * k, 0.31, 0.22)) for k in range(3)]
        self.trail = Trail()
        self.scene = MapScene(map_ax, truth_map, scan_params)
        self.telemetry = Telemetry(tele)
        self.title = fig.text(0.045, 0.955, title, fontsize=11, weight="bold", va="bottom")
        self._truth = truth_map is not None
        self._legend_labelled: bool | None = None
        self._blitter = _Blitter(fig)
        self._legend_changed = True

    def record(self, step: StepOutput) -> None:
        """Keep the history (every step, drawn or not)."""
        self.trail.add(step)

    def show(self, step: StepOutput) -> None:
        """Update every artist to ``step`` (after ``record(step)``)."""
        self.scene.update(step, self.trail)
        self.telemetry.update(self.trail)
        if self._legend_labelled != self.trail.labelled:
            self._legend_labelled = self.trail.labelled
            self._legend_changed = True
            for old in list(self.figure.legends):
                old.remove()
            self.figure.legend(
                handles=legend_handles(self.trail.labelled, self._truth),
                loc="lower left",
                bbox_to_anchor=(0.04, 0.0),
                ncol=6,
                fontsize=7,
                frameon=False,
                handlelength=2.0,
                columnspacing=1.2,
            )

    def update(self, step: StepOutput) -> None:
        self.record(step)
        self.show(step)

    def draw(self) -> None:
        """Draw the current picture onto the figure's canvas (background cached)."""
        changed = self.scene.layout_changed or self.telemetry.layout_changed
        self._blitter.draw(
            self.scene.dynamic + self.telemetry.dynamic, changed or self._legend_changed
        )
        self.scene.layout_changed = self.telemetry.layout_changed = False
        self._legend_changed = False

    def invalidate(self) -> None:
        """Forget the cached background (e.g. the window was resized)."""
        self._blitter.invalidate()

    @property
    def full_draws(self) -> int:
        return self._blitter.full_draws

    def render(self) -> np.ndarray:
        """The current picture as (h, w, 3) uint8."""
        self.draw()
        return canvas_rgb(self.figure)


class ComparisonFrame:
    """Two runs of the same data side by side (e.g. min_observations 1 vs 3) and the map size
    and spurious features of both over time."""

    def __init__(
        self,
        truth_map: TruthMap | None,
        titles: tuple[str, str],
        *,
        size: tuple[int, int] = DEFAULT_SIZE,
        title: str = "",
        scan_params: LineExtractionParams | None = None,
    ) -> None:
        self.size = _check_size(size)
        self.figure = _agg_figure(self.size)
        fig = self.figure
        fig.set_facecolor("white")
        axes = [fig.add_axes((0.035 + 0.49 * k, 0.33, 0.45, 0.58)) for k in range(2)]
        self.bounds = _Bounds()  # one view for both panels, so they compare at a glance
        self.scenes = [MapScene(ax, truth_map, scan_params, self.bounds) for ax in axes]
        for ax, name in zip(axes, titles, strict=True):
            ax.set_title(name, fontsize=10, pad=3)
        self.trails = [Trail(), Trail()]
        self.size_ax = fig.add_axes((0.06, 0.06, 0.40, 0.15))
        self.spur_ax = fig.add_axes((0.56, 0.06, 0.40, 0.15))
        self.size_ax.set_title("features in the map", fontsize=9, pad=3)
        self.spur_ax.set_title("spurious features in the map", fontsize=9, pad=3)
        self._second_column = 5  # spurious (labelled sources), else tentative (4)
        styles = ("-", "--")
        self.size_lines = [
            self.size_ax.plot([], [], styles[k], color=C_MAP, lw=1.2, label=titles[k])[0]
            for k in range(2)
        ]
        self.spur_lines = [
            self.spur_ax.plot([], [], styles[k], color=C_SPURIOUS, lw=1.2, label=titles[k])[0]
            for k in range(2)
        ]
        for ax in (self.size_ax, self.spur_ax):
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.25, lw=0.5)
            ax.legend(loc="upper left", fontsize=7)
            ax.set_xlabel("data time [s]", fontsize=8, labelpad=1)
        fig.text(0.035, 0.955, title, fontsize=11, weight="bold", va="bottom")
        self._truth = truth_map is not None
        self._legend = False
        for line in self.size_lines + self.spur_lines:
            line.set_animated(True)
        self._limits = [_Limits(self.size_ax), _Limits(self.spur_ax)]
        self._blitter = _Blitter(fig)
        self._changed = True

    def record(self, steps: tuple[StepOutput, StepOutput]) -> None:
        for trail, step in zip(self.trails, steps, strict=True):
            trail.add(step)

    def show(self, steps: tuple[StepOutput, StepOutput]) -> None:
        box = None if self.bounds.box is None else self.bounds.box.copy()
        for scene, trail, step in zip(self.scenes, self.trails, steps, strict=True):
            scene.update(step, trail)
        after = self.bounds.box
        if box is None or after is None or not np.array_equal(box, after):
            for scene in self.scenes:
                scene.apply_bounds()
        if not self.trails[0].labelled and self._second_column == 5:
            # Without labels nothing is known to be spurious: show what waits outside the map.
            self._second_column = 4
            self.spur_ax.set_title("tentative features (waiting outside the map)", fontsize=9)
            for line in self.spur_lines:
                line.set_color(C_TENTATIVE)
            legend = self.spur_ax.get_legend()
            if legend is not None:
                legend.remove()
            self.spur_ax.legend(loc="upper left", fontsize=7)
            self._changed = True
        col = self._second_column
        t_max = 1.0
        sizes, spurious = [], []
        for k, trail in enumerate(self.trails):
            s = trail.series.values
            self.size_lines[k].set_data(s[:, 0], s[:, 3])
            self.spur_lines[k].set_data(s[:, 0], s[:, col])
            t_max = max(t_max, float(s[-1, 0]))
            sizes.append(s[:, 3])
            spurious.append(s[:, col])
        for lim, values in zip(self._limits, (sizes, spurious), strict=True):
            self._changed |= lim.fit_x(t_max)
            self._changed |= lim.fit_y(np.concatenate(values)[:, None], floor=5.0)
        if not self._legend:
            self._legend = True
            self._changed = True
            self.figure.legend(
                handles=legend_handles(self.trails[0].labelled, self._truth),
                loc="lower center",
                bbox_to_anchor=(0.5, 0.235),
                ncol=7,
                fontsize=7,
                frameon=False,
            )

    def render(self) -> np.ndarray:
        """The current picture as (h, w, 3) uint8."""
        changed = self._changed or any(scene.layout_changed for scene in self.scenes)
        dynamic: list[Artist] = [a for scene in self.scenes for a in scene.dynamic]
        dynamic += self.size_lines + self.spur_lines
        self._blitter.draw(dynamic, changed)
        for scene in self.scenes:
            scene.layout_changed = False
        self._changed = False
        return canvas_rgb(self.figure)
