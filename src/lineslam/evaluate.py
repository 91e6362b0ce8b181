"""Accuracy and consistency: ATE, relation errors (Kümmerle et al. 2009), NEES/NIS, map error.

Pure functions on arrays and Results; nothing here reads or writes files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.stats import chi2

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import between, wrap_angle
from lineslam.slam.telemetry import nees, pose_errors

if TYPE_CHECKING:
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import MapSnapshot, Result


# -- trajectories ---------------------------------------------------------------------------


def interpolate_poses(
    stamps: FloatArray, poses: FloatArray, query: FloatArray, max_gap_s: float = 0.5
) -> FloatArray:
    """Poses at ``query`` stamps by linear interpolation (angles wrapped); NaN where the
    query is outside the reference or between samples more than ``max_gap_s`` apart."""
    stamps = np.asarray(stamps, dtype=float)
    out = np.full((len(query), 3), np.nan)
    if stamps.size == 0:
        return out
    q = np.asarray(query, dtype=float)
    k = np.searchsorted(stamps, q, side="left")
    exact = (k < stamps.size) & (stamps[np.minimum(k, stamps.size - 1)] == q)
    out[exact] = poses[k[exact]]
    inside = ~exact & (k > 0) & (k < stamps.size)
    i1 = k[inside]
    i0 = i1 - 1
    t0, t1 = stamps[i0], stamps[i1]
    ok = (t1 - t0) <= max_gap_s
    a = ((q[inside] - t0) / np.where(t1 > t0, t1 - t0, 1.0))[:, None]
    d = poses[i1] - poses[i0]
    d[:, 2] = wrap_angle(d[:, 2])
    interp = poses[i0] + a * d
    interp[:, 2] = wrap_angle(interp[:, 2])
    interp[~ok] = np.nan
    out[inside] = interp
    return out


def position_errors(estimate: FloatArray, reference: FloatArray) -> FloatArray:
    """Euclidean position error per pose (NaN rows of the reference are skipped by callers)."""
    return np.asarray(np.hypot(*(estimate[:, :2] - reference[:, :2]).T))


def ate_rmse(estimate: FloatArray, reference: FloatArray) -> float:
    """Absolute trajectory error (RMSE of position), no alignment, over rows with a reference."""
    ok = np.all(np.isfinite(reference), axis=1)
    if not ok.any():
        return float("nan")
    e = position_errors(estimate[ok], reference[ok])
    return float(np.sqrt(np.mean(e**2)))


def align_se2(estimate: FloatArray, reference: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rigid 2D alignment (rotation R, translation t) minimizing Σ|R p_est + t − p_ref|²."""
    a = estimate[:, :2]
    b = reference[:, :2]
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ma).T @ (b - mb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return rot, mb - rot @ ma


def ate_rmse_aligned(estimate: FloatArray, reference: FloatArray) -> float:
    """ATE after the best rigid 2D alignment (for references in another frame, e.g. GMapping)."""
    ok = np.all(np.isfinite(reference), axis=1)
    if ok.sum() < 2:
        return float("nan")
    rot, t = align_se2(estimate[ok], reference[ok])
    moved = estimate[ok, :2] @ rot.T + t
    return float(np.sqrt(np.mean(np.sum((moved - reference[ok, :2]) ** 2, axis=1))))


def relation_errors(
    stamps: FloatArray, poses: FloatArray, relations: FloatArray, tolerance_s: float = 1e-6
) -> dict[str, float | int]:
    """The relation-based metric of Kümmerle et al. (2009).

    ``relations`` rows are (t1, t2, dx, dy, dθ): the reference motion from t1 to t2 in the frame
    of t1. For each relation whose two stamps match poses, ε = ⊖δ_ref ⊕ δ_est with
    δ_est = ⊖x(t1) ⊕ x(t2); reported are mean and std of |ε_trans| (m) and |ε_rot| (deg).
    """
    stamps = np.asarray(stamps, dtype=float)
    order = np.argsort(stamps)
    s_sorted = stamps[order]
    trans, rot = [], []
    for t1, t2, dx, dy, dth in np.asarray(relations, dtype=float).reshape(-1, 5):
        idx = []
        for t in (t1, t2):
            k = int(np.searchsorted(s_sorted, t))
            best = None
            for c in (k - 1, k):
                if 0 <= c < s_sorted.size and abs(s_sorted[c] - t) <= tolerance_s:
                    best = order[c]
            idx.append(best)
        if idx[0] is None or idx[1] is None:
            continue
        est = between(poses[idx[0]], poses[idx[1]])
        err = between(np.array([dx, dy, dth]), est)
        trans.append(float(np.hypot(err[0], err[1])))
        rot.append(abs(float(np.rad2deg(wrap_angle(err[2])))))
    if not trans:
        return {
            "count": 0,
            "trans_mean_m": float("nan"),
            "trans_std_m": float("nan"),
            "rot_mean_deg": float("nan"),
            "rot_std_deg": float("nan"),
        }
    return {
        "count": len(trans),
        "trans_mean_m": float(np.mean(trans)),
        "trans_std_m": float(np.std(trans)),
        "rot_mean_deg": float(np.mean(rot)),
        "rot_std_deg": float(np.std(rot)),
    }


# -- consistency (NEES and pose errors: lineslam.slam.telemetry, shared with the filter) -------


def chi2_band(dof: int, runs: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the average of ``runs`` independent χ²(dof) values (e.g. ANEES).

    The sum of N such values is χ²(N·dof), so the average lies in
    [χ²_{N·dof}(α/2) / N, χ²_{N·dof}(1 − α/2) / N] with probability ``confidence``.
    """
    alpha = 1.0 - confidence
    n = runs * dof
    return float(chi2.ppf(alpha / 2, n) / runs), float(chi2.ppf(1 - alpha / 2, n) / runs)


def step_nees(result: Result) -> FloatArray:
    """Robot-pose NEES (3 dof) at each step with truth; NaN where no truth or P is singular."""
    truth = truth_at_steps(result)
    out = np.full(result.steps, np.nan)
    ok = np.all(np.isfinite(truth), axis=1)
    ok &= np.linalg.det(result.covariances) > 1e-300
    if ok.any():
        out[ok] = nees(pose_errors(result.poses[ok], truth[ok]), result.covariances[ok])
    return out


def truth_at_steps(result: Result) -> FloatArray:
    """Truth at each step: the step's own truth, else interpolated from the truth trajectory."""
    truth = result.step_truth.copy()
    missing = ~np.all(np.isfinite(truth), axis=1)
    if missing.any() and result.truth_stamps.size:
        truth[missing] = interpolate_poses(
            result.truth_stamps, result.truth_poses, result.stamps[missing]
        )
    return truth


# -- maps -----------------------------------------------------------------------------------


def distinct_lines(lines: FloatArray, ids: list[int] | None = None) -> int:
    """Number of distinct infinite lines among walls (collinear walls are one line feature)."""
    chosen = lines if ids is None else lines[[i for i in ids if 0 <= i < len(lines)]]
    keys = {(round(float(r), 6), round(float(wrap_angle(p)), 6)) for r, p in chosen}
    return len(keys)


def line_map_errors(snapshot: MapSnapshot, truth: TruthMap) -> dict[str, float | int]:
    """RMSE of ρ and φ of confirmed line features against the true lines.

    A feature is compared with the wall it was created from when known (simulator), else with
    the nearest true line; features created from clutter count as spurious.
    """
    mask = snapshot.kinds == FeatureKind.LINE
    values, tids = snapshot.values[mask], snapshot.truth_ids[mask]
    true_lines = truth.lines
    if values.size == 0 or true_lines.size == 0:
        return {"map_rmse_rho_m": float("nan"), "map_rmse_phi_deg": float("nan"), "spurious": 0}
    drho, dphi, spurious = [], [], 0
    for value, tid in zip(values, tids, strict=True):
        if tid >= 0:
            ref = true_lines[tid]
        elif np.all(tids < 0):
            cost = np.abs(true_lines[:, 0] - value[0]) + np.abs(
                wrap_angle(true_lines[:, 1] - value[1])
            )
            ref = true_lines[int(np.argmin(cost))]
        else:
            spurious += 1
            continue
        drho.append(value[0] - ref[0])
        dphi.append(float(wrap_angle(value[1] - ref[1])))
    return {
        "map_rmse_rho_m": float(np.sqrt(np.mean(np.square(drho)))) if drho else float("nan"),
        "map_rmse_phi_deg": float(np.rad2deg(np.sqrt(np.mean(np.square(dphi)))))
        if dphi
        else float("nan"),
        "spurious": spurious,
    }


def point_map_errors(
    snapshot: MapSnapshot, truth: TruthMap, max_match_m: float = 2.0
) -> dict[str, float | int]:
    """RMSE of point features against landmark truth: by identity when known, else nearest."""
    mask = snapshot.kinds == FeatureKind.POINT
    values, tids = snapshot.values[mask], snapshot.truth_ids[mask]
    if values.size == 0 or truth.points.size == 0:
        return {"map_rmse_m": float("nan"), "matched_points": 0}
    by_id = {int(i): p for i, p in zip(truth.point_ids, truth.points, strict=True)}
    errs = []
    for value, tid in zip(values, tids, strict=True):
        if int(tid) in by_id:
            errs.append(float(np.hypot(*(value - by_id[int(tid)]))))
            continue
        d = np.hypot(*(truth.points - value).T)
        if d.min() <= max_match_m:
            errs.append(float(d.min()))
    return {
        "map_rmse_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan"),
        "matched_points": len(errs),
    }


# -- the metrics of a run -------------------------------------------------------------------


def _finite(value: float) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def run_metrics(result: Result) -> dict[str, Any]:
    """metrics.json of a run (NaN becomes null)."""
    truth = truth_at_steps(result)
    has_truth = bool(np.all(np.isfinite(truth), axis=1).any())
    step_nees_values = step_nees(result)
    finite_nees = step_nees_values[np.isfinite(step_nees_values)]
    metrics: dict[str, Any] = {
        "source": result.source_name,
        "stage": result.config.stage,
        "steps": result.steps,
        "features": len(result.map),
        "max_features": int(result.n_features.max()) if result.steps else 0,
    }
    tm = result.truth_map
    if tm is not None and tm.lines.size:
        metrics["truth_features"] = distinct_lines(tm.lines, sorted(result.observed_truth_ids))
        metrics["truth_lines_total"] = distinct_lines(tm.lines)
    if tm is not None and tm.points.size:
        metrics["truth_landmarks"] = int(tm.points.shape[0])
    if has_truth:
        metrics["ate_rmse_m"] = _finite(ate_rmse(result.poses, truth))
        metrics["odometry_ate_rmse_m"] = _finite(ate_rmse(result.odometry_poses, truth))
        ok = np.all(np.isfinite(truth), axis=1)
        head = np.abs(pose_errors(result.poses[ok], truth[ok])[:, 2])
        metrics["heading_rmse_deg"] = _finite(float(np.rad2deg(np.sqrt(np.mean(head**2)))))
        metrics["anees"] = _finite(float(finite_nees.mean())) if finite_nees.size else None
    if tm is not None and tm.lines.size:
        for key, value in line_map_errors(result.map, tm).items():
            metrics[key] = _finite(value) if isinstance(value, float) else value
    if tm is not None and tm.points.size:
        for key, value in point_map_errors(result.map, tm).items():
            metrics[key] = _finite(value) if isinstance(value, float) else value
    counts = result.associations
    if has_truth and (counts.correct or counts.wrong or counts.missed):
        metrics["associations"] = {
            "correct": counts.correct,
            "wrong": counts.wrong,
            "missed": counts.missed,
            "duplicates": counts.duplicates,
        }
    finite_nis = np.isfinite(result.nis) & (result.nis_dof > 0)
    if finite_nis.any():
        metrics["mean_normalized_nis"] = float(
            np.mean(result.nis[finite_nis] / result.nis_dof[finite_nis])
        )
    metrics["runtime_s"] = float(result.runtime_s)
    metrics["data_duration_s"] = result.data_duration_s
    metrics["realtime_factor"] = (
        float(result.data_duration_s / result.runtime_s) if result.runtime_s > 0 else None
    )
    step = result.timings.get("step")
    if step is not None and step.size:
        metrics["step_time_ms"] = {"mean": float(step.mean() * 1e3), "max": float(step.max() * 1e3)}
    return metrics
