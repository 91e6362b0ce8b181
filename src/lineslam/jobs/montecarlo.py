"""Monte Carlo consistency of the filter on the simulated world (Bar-Shalom et al. 2001, §5.4).

N seeded runs of the same simulated world differ only in their noise. At each step t:

* ANEES(t) = (1/N) Σ_runs e_tᵀ P_t⁻¹ e_t of the robot pose (3 dof). For a consistent filter
  N·ANEES(t) ~ χ²(3N), so ANEES(t) lies in ``evaluate.chi2_band(3, N)`` with 95 % probability.
* The average normalized NIS(t) = Σ_runs NIS_t / Σ_runs dof_t. Σ NIS ~ χ²(D) with D = Σ dof_t,
  so its band is [χ²_D(α/2), χ²_D(1 − α/2)] / D, different at every step (the dof vary).
* Position and heading RMSE(t) across runs.

The summary also gives the time average of ANEES(t) (the usual single number; compare it with
the same N-run band), the fraction of steps whose ANEES(t) is inside the band (≈ 95 % when
consistent) and the runs' map errors. The standard EKF drifts above the band in long runs
(Bailey et al. 2006; Huang & Dissanayake 2007); ``ekf.jacobians: fej`` is the remedy to compare.

No files here: plots are in ``montecarlo_plots``, the command in ``cli``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from lineslam.config import Config
from lineslam.evaluate import chi2_band, pose_errors, run_metrics, step_nees, truth_at_steps
from lineslam.features.base import FloatArray
from lineslam.jobs.parallel import ExecutorSpec, map_tasks

POSE_DOF = 3


@dataclass(frozen=True)
class RunTrace:
    """The per-step errors of one seeded run: what Monte Carlo statistics are made of."""

    seed: int
    time_s: FloatArray  # (K,) since the first step
    nees: FloatArray  # (K,) robot NEES, NaN where undefined (step 0: P = 0)
    nis: FloatArray  # (K,) joint NIS of the step's update, NaN without update
    nis_dof: NDArray[np.int_]  # (K,)
    position_error_m: FloatArray  # (K,)
    heading_error_rad: FloatArray  # (K,) signed, wrapped
    metrics: dict[str, Any] = field(default_factory=dict)  # evaluate.run_metrics


def with_seed(config: Config, seed: int) -> Config:
    """The same config with the simulated world's noise seed replaced."""
    return config.model_copy(update={"sim": config.sim.model_copy(update={"seed": int(seed)})})


def trace_run(task: tuple[Config, int]) -> RunTrace:
    """Run the filter on the simulated world with one seed (module level: picklable)."""
    from lineslam.jobs.runner import run
    from lineslam.sim import SimulatedSource

    config, seed = task
    cfg = with_seed(config, seed)
    result = run(SimulatedSource(cfg.sim), cfg, source_kind="sim")
    truth = truth_at_steps(result)
    err = pose_errors(result.poses, truth)
    return RunTrace(
        seed=int(seed),
        time_s=result.stamps - (result.stamps[0] if result.steps else 0.0),
        nees=step_nees(result),
        nis=np.asarray(result.nis, dtype=float),
        nis_dof=np.asarray(result.nis_dof, dtype=int),
        position_error_m=np.hypot(err[:, 0], err[:, 1]),
        heading_error_rad=err[:, 2],
        metrics=run_metrics(result),
    )


@dataclass(frozen=True)
class MonteCarloSummary:
    """Consistency and accuracy statistics over N runs (arrays are per step, length K)."""

    label: str
    seeds: tuple[int, ...]
    confidence: float
    time_s: FloatArray
    anees_t: FloatArray  # ANEES(t), NaN where no run has a NEES
    nees_band: tuple[float, float]  # band of ANEES(t) for N runs
    nis_t: FloatArray  # average normalized NIS(t), NaN where no update
    nis_band_t: FloatArray  # (K, 2) its band at each step
    position_rmse_t: FloatArray
    heading_rmse_t: FloatArray  # radians
    per_run: list[dict[str, Any]]

    @property
    def runs(self) -> int:
        return len(self.seeds)

    @property
    def steps(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def anees(self) -> float:
        """Time average of ANEES(t) over the steps where it is defined."""
        ok = np.isfinite(self.anees_t)
        return float(self.anees_t[ok].mean()) if ok.any() else float("nan")

    @property
    def median_run_anees(self) -> float:
        """Median over runs of each run's own time-averaged NEES.

        Robust to the few runs that lose track (a failed association makes one run's NEES
        explode and dominate the mean): a median near 3 with a large ANEES says "a few runs
        fail", not "every run is overconfident".
        """
        values = [m["anees"] for m in self.per_run if m.get("anees") is not None]
        return float(np.median(values)) if values else float("nan")

    @property
    def nees_fraction_in_band(self) -> float:
        """Share of steps with ANEES(t) inside the band (≈ confidence when consistent)."""
        ok = np.isfinite(self.anees_t)
        if not ok.any():
            return float("nan")
        lo, hi = self.nees_band
        a = self.anees_t[ok]
        return float(np.mean((a >= lo) & (a <= hi)))

    @property
    def mean_normalized_nis(self) -> float:
        ok = np.isfinite(self.nis_t)
        return float(self.nis_t[ok].mean()) if ok.any() else float("nan")

    @property
    def nis_fraction_in_band(self) -> float:
        ok = np.isfinite(self.nis_t)
        if not ok.any():
            return float("nan")
        n, b = self.nis_t[ok], self.nis_band_t[ok]
        return float(np.mean((n >= b[:, 0]) & (n <= b[:, 1])))

    @property
    def consistent(self) -> bool:
        """The time-averaged ANEES lies inside the N-run band."""
        lo, hi = self.nees_band
        return bool(lo <= self.anees <= hi)

    @property
    def position_rmse_m(self) -> float:
        """RMSE of position over all runs and steps."""
        return _rms(self.position_rmse_t)

    @property
    def heading_rmse_deg(self) -> float:
        return float(np.rad2deg(_rms(self.heading_rmse_t)))

    def map_error(self) -> dict[str, float]:
        """Mean over runs of each run's map errors (line ρ/φ RMSE, point RMSE)."""
        out: dict[str, float] = {}
        for key in ("map_rmse_rho_m", "map_rmse_phi_deg", "map_rmse_m"):
            values = [m[key] for m in self.per_run if m.get(key) is not None]
            if values:
                out[key] = float(np.mean(values))
        return out

    def to_json(self, series: bool = True) -> dict[str, Any]:
        """A JSON-ready summary (NaN → null); ``series`` adds the per-step arrays."""
        lo, hi = self.nees_band
        out: dict[str, Any] = {
            "label": self.label,
            "runs": self.runs,
            "seeds": list(self.seeds),
            "steps": self.steps,
            "confidence": self.confidence,
            "anees": _finite(self.anees),
            "nees_band": [lo, hi],
            "consistent": self.consistent,
            "median_run_anees": _finite(self.median_run_anees),
            "nees_fraction_in_band": _finite(self.nees_fraction_in_band),
            "mean_normalized_nis": _finite(self.mean_normalized_nis),
            "nis_fraction_in_band": _finite(self.nis_fraction_in_band),
            "position_rmse_m": _finite(self.position_rmse_m),
            "heading_rmse_deg": _finite(self.heading_rmse_deg),
            "final_position_rmse_m": _finite(float(self.position_rmse_t[-1]))
            if self.steps
            else None,
            **{k: _finite(v) for k, v in self.map_error().items()},
        }
        if series:
            out["series"] = {
                "time_s": self.time_s.tolist(),
                "anees": [_finite(v) for v in self.anees_t],
                "nis": [_finite(v) for v in self.nis_t],
                "nis_band": [[_finite(a), _finite(b)] for a, b in self.nis_band_t],
                "position_rmse_m": [_finite(v) for v in self.position_rmse_t],
                "heading_rmse_deg": [_finite(v) for v in np.rad2deg(self.heading_rmse_t)],
            }
        return out


def _finite(value: float) -> float | None:
    return float(value) if value is not None and np.isfinite(value) else None


def _rms(per_step: FloatArray) -> float:
    ok = np.isfinite(per_step)
    return float(np.sqrt(np.mean(per_step[ok] ** 2))) if ok.any() else float("nan")


def normalized_chi2_band(total_dof: NDArray[np.int_], confidence: float = 0.95) -> FloatArray:
    """Band (k, 2) of Σχ²/D for sums of χ² values with D = ``total_dof`` degrees of freedom.

    NaN where D = 0 (no update at that step in any run).
    """
    d = np.asarray(total_dof, dtype=float)
    alpha = 1.0 - confidence
    band = np.full((d.shape[0], 2), np.nan)
    ok = d > 0
    band[ok, 0] = chi2.ppf(alpha / 2, d[ok]) / d[ok]
    band[ok, 1] = chi2.ppf(1 - alpha / 2, d[ok]) / d[ok]
    return band


def summarize(
    traces: Sequence[RunTrace], label: str = "", confidence: float = 0.95
) -> MonteCarloSummary:
    """Statistics across runs, step by step (runs of unequal length are cut to the shortest)."""
    if not traces:
        raise ValueError("summarize needs at least one run")
    k = min(t.nees.shape[0] for t in traces)
    nees = np.array([t.nees[:k] for t in traces])  # (N, K)
    nis = np.array([t.nis[:k] for t in traces])
    dof = np.array([t.nis_dof[:k] for t in traces])
    pos = np.array([t.position_error_m[:k] for t in traces])
    head = np.array([t.heading_error_rad[:k] for t in traces])
    n_runs = len(traces)
    # A step enters ANEES(t) only when every run has its NEES there: the band assumes N terms.
    all_nees = np.all(np.isfinite(nees), axis=0)
    anees_t = np.full(k, np.nan)
    anees_t[all_nees] = nees[:, all_nees].mean(axis=0)
    has_nis = np.isfinite(nis) & (dof > 0)
    total_dof = np.where(has_nis, dof, 0).sum(axis=0)
    total_nis = np.where(has_nis, nis, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        nis_t = np.where(total_dof > 0, total_nis / np.maximum(total_dof, 1), np.nan)
    return MonteCarloSummary(
        label=label,
        seeds=tuple(t.seed for t in traces),
        confidence=confidence,
        time_s=traces[0].time_s[:k].copy(),
        anees_t=anees_t,
        nees_band=chi2_band(POSE_DOF, n_runs, confidence),
        nis_t=nis_t,
        nis_band_t=normalized_chi2_band(total_dof, confidence),
        position_rmse_t=np.sqrt(np.nanmean(pos**2, axis=0)),
        heading_rmse_t=np.sqrt(np.nanmean(head**2, axis=0)),
        per_run=[t.metrics for t in traces],
    )


def evaluate_runs(
    config: Config,
    seeds: Sequence[int],
    *,
    executor: ExecutorSpec | None = None,
    label: str = "",
    confidence: float = 0.95,
    on_done: Callable[[int], None] | None = None,
) -> MonteCarloSummary:
    """N seeded runs of the simulated world with ``config`` → their Monte Carlo summary.

    Runs go to ``executor`` (default: sequential, in this process); the summary does not depend
    on where they ran.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate_runs needs at least one seed")
    spec = executor or ExecutorSpec(kind="sequential")
    traces = map_tasks(trace_run, [(config, s) for s in seeds], spec, on_done=on_done)
    return summarize(traces, label=label, confidence=confidence)
