"""Accuracy and consistency: ATE, relation errors (Kümmerle et al. 2009), NEES/NIS, map error.

Pure functions on arrays and Results; nothing here reads or writes files.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.stats import chi2

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import between, compose, inverse, line_direction, wrap_angle
from lineslam.records import IntArray
from lineslam.slam.telemetry import nees, pose_errors

if TYPE_CHECKING:
    from lineslam.records import TruthMap
    from lineslam.slam.telemetry import MapSnapshot, Result, StepOutput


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


#: Default largest stamp difference for matching poses to a reference or to relations (s), like
#: evo's ``--t_max_diff`` but tighter than evo's 10 ms: it covers stamps rounded to milliseconds
#: (error ≤ 0.5 ms), while Intel's scans can be 5.3 ms apart, and at 10 ms 58 of Intel's
#: relations would pair with scans they were not measured at (148 matched instead of 90).
T_MAX_DIFF_S = 5e-4


def match_stamps(stamps: FloatArray, query: FloatArray, t_max_diff_s: float) -> IntArray:
    """For each ``query`` stamp, the index of the nearest of ``stamps`` within ``t_max_diff_s``
    (−1 when none is that close). ``stamps`` need not be sorted."""
    stamps = np.asarray(stamps, dtype=float).reshape(-1)
    q = np.asarray(query, dtype=float).reshape(-1)
    out = np.full(q.shape[0], -1, dtype=np.int64)
    if stamps.size == 0 or q.size == 0:
        return out
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    k = np.searchsorted(s, q)
    lo = np.clip(k - 1, 0, s.size - 1)
    hi = np.clip(k, 0, s.size - 1)
    pick = np.where(np.abs(s[hi] - q) < np.abs(s[lo] - q), hi, lo)
    close = np.abs(s[pick] - q) <= t_max_diff_s * (1.0 + 1e-9) + 1e-12  # rounding of the bound
    out[close] = order[pick[close]]
    return out


def matched_reference(
    stamps: FloatArray, poses: FloatArray, query: FloatArray, t_max_diff_s: float = T_MAX_DIFF_S
) -> FloatArray:
    """Reference poses (n, 3) at ``query`` stamps by nearest stamp within ``t_max_diff_s`` (evo's
    association), NaN rows where no reference pose is that close."""
    idx = match_stamps(stamps, query, t_max_diff_s)
    out = np.full((idx.shape[0], 3), np.nan)
    ok = idx >= 0
    out[ok] = np.asarray(poses, dtype=float)[idx[ok]]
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
    stamps: FloatArray,
    poses: FloatArray,
    relations: FloatArray,
    tolerance_s: float = T_MAX_DIFF_S,
) -> dict[str, float | int | None]:
    """The relation-based metric of Kümmerle et al. (2009).

    ``relations`` rows are (t1, t2, dx, dy, dθ): the reference motion from t1 to t2 in the frame
    of t1. For each relation whose two stamps match poses (nearest within ``tolerance_s``),
    ε = ⊖δ_ref ⊕ δ_est with δ_est = ⊖x(t1) ⊕ x(t2); reported are ``count`` (relations
    matched) and mean and std of |ε_trans| (m) and |ε_rot| (deg) — None when none matched.
    """
    rel = np.asarray(relations, dtype=float).reshape(-1, 5)
    i1 = match_stamps(stamps, rel[:, 0], tolerance_s)
    i2 = match_stamps(stamps, rel[:, 1], tolerance_s)
    trans, rot = [], []
    for a, b, (_, _, dx, dy, dth) in zip(i1.tolist(), i2.tolist(), rel, strict=True):
        if a < 0 or b < 0:
            continue
        est = between(poses[a], poses[b])
        err = between(np.array([dx, dy, dth]), est)
        trans.append(float(np.hypot(err[0], err[1])))
        rot.append(abs(float(np.rad2deg(wrap_angle(err[2])))))
    if not trans:
        return {
            "count": 0,
            "trans_mean_m": None,
            "trans_std_m": None,
            "rot_mean_deg": None,
            "rot_std_deg": None,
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


# -- dead-reckoning paths -------------------------------------------------------------------


@dataclass(frozen=True)
class PathTrack:
    """A dead-reckoning path of a run, at the run's step stamps, in the map frame.

    ``name`` names its file (``{name}.tum``) and its metrics (``{name}_ate_rmse_m``, ...);
    ``label`` is its legend entry.
    """

    name: str
    label: str
    poses: FloatArray  # (K, 3)


def wheel_odometry_at(
    stamps: FloatArray,
    odometry_stamps: FloatArray,
    odometry_poses: FloatArray,
    start_pose: FloatArray,
) -> FloatArray:
    """The wheel odometry at ``stamps`` (linear interpolation, held at the ends), moved so that
    it starts at ``start_pose``: start ⊕ (⊖odom(t₀) ⊕ odom(t))."""
    t = np.asarray(stamps, dtype=float)
    ts = np.asarray(odometry_stamps, dtype=float)
    p = np.asarray(odometry_poses, dtype=float).reshape(-1, 3)
    if t.size == 0 or ts.size == 0:
        return np.zeros((t.size, 3))
    order = np.argsort(ts, kind="stable")
    ts, p = ts[order], p[order]
    theta = np.unwrap(p[:, 2])
    odom = np.column_stack(
        [np.interp(t, ts, p[:, 0]), np.interp(t, ts, p[:, 1]), np.interp(t, ts, theta)]
    )
    origin = compose(np.asarray(start_pose, dtype=float), inverse(odom[0])[0])
    out = np.array([compose(origin, o) for o in odom])
    out[:, 2] = wrap_angle(out[:, 2])
    return out


#: How the plots name a motion model's dead reckoning ("ICP dead reckoning", not "odometry").
_MOTION_INPUT_NAMES = {"icp": "ICP", "scan_to_map": "scan-to-map"}


def dead_reckoning_tracks(result: Result, wheel_odometry: FloatArray | None) -> list[PathTrack]:
    """``odometry`` — always the wheel odometry — and, when the configured motion model is
    another input (ICP, scan-to-map matching, ...), ``{model}_dead_reckoning``: that motion
    input integrated alone (what the filter predicted with). With the odometry motion model
    the two are one path, and ``wheel_odometry`` None means the same."""
    model = result.config.motion.model
    if model == "odometry" or wheel_odometry is None:
        return [PathTrack("odometry", "odometry", result.odometry_poses)]
    return [
        PathTrack("odometry", "wheel odometry", np.asarray(wheel_odometry, dtype=float)),
        PathTrack(
            f"{model}_dead_reckoning",
            f"{_MOTION_INPUT_NAMES.get(model, model)} dead reckoning (the motion input)",
            result.odometry_poses,
        ),
    ]


# -- the metrics of a run -------------------------------------------------------------------

#: What each metric of metrics.json measures (metrics.json repeats the entries of the keys it
#: holds under "descriptions"). null in metrics.json means "could not be measured".
METRIC_DESCRIPTIONS: dict[str, str] = {
    "source": "the data source (file or folder name; 'sim' for the simulated world)",
    "interrupted": "true when the run was stopped (Ctrl-C, SIGTERM) before the end of the data",
    "steps": "filter steps (one per observation instant)",
    "features": "confirmed features in the final map",
    "ate_rmse_m": "ATE against the ground truth, RMSE of position (m), NOT aligned: truth and "
    "estimate share the map frame",
    "odometry_ate_rmse_m": "the same unaligned ATE for the wheel odometry (m)",
    "heading_rmse_deg": "RMSE of the heading error against the ground truth (degrees)",
    "anees": "mean pose NEES against the ground truth (3 dof: 3 is consistent)",
    "reference_ate_rmse_m": "ATE against --reference after the best SE(2) alignment (rotation + "
    "translation, no scale), RMSE of position (m), over the matched poses",
    "odometry_reference_ate_rmse_m": "the same SE(2)-aligned ATE for the wheel odometry (m)",
    "reference_matched_poses": "steps matched to a --reference pose (nearest stamp within "
    "reference_t_max_diff_s)",
    "reference_t_max_diff_s": "largest stamp difference allowed when matching (s)",
    "relations": "Kümmerle et al. relation errors of the estimate over the relations whose two "
    "stamps were matched (count); translation (m) and rotation (degrees), mean and std",
    "odometry_relations": "the same relation errors for the wheel odometry",
    "map_rmse_rho_m": "line map against the true walls: RMSE of ρ (m) over matched lines",
    "map_rmse_phi_deg": "line map against the true walls: RMSE of φ (degrees)",
    "map_rmse_m": "point map against the surveyed landmarks: RMSE of position (m)",
    "runtime_s": "wall-clock time of the filter (s)",
    "realtime_factor": "data duration / runtime",
}


def describe_metrics(metrics: dict[str, Any]) -> dict[str, str]:
    """The entries of :data:`METRIC_DESCRIPTIONS` for the keys ``metrics`` holds; the metrics
    of a motion input's dead reckoning (``{model}_dead_reckoning_…``) are described like the
    odometry's."""
    out = {k: v for k, v in METRIC_DESCRIPTIONS.items() if k in metrics}
    for key in metrics:
        if "_dead_reckoning_" in key and key not in out:
            model, _, rest = key.partition("_dead_reckoning_")
            base = METRIC_DESCRIPTIONS.get(f"odometry_{rest}")
            if base is not None:
                out[key] = base.replace("the wheel odometry", f"the {model} dead reckoning")
    return out


def _finite(value: float) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def run_metrics(result: Result, tracks: list[PathTrack] | None = None) -> dict[str, Any]:
    """metrics.json of a run (NaN becomes null). ``tracks`` are the dead-reckoning paths
    (default: :func:`dead_reckoning_tracks` without a separate wheel odometry); each gets its
    ``{name}_ate_rmse_m`` against the truth."""
    tracks = dead_reckoning_tracks(result, None) if tracks is None else tracks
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
        for track in tracks:
            metrics[f"{track.name}_ate_rmse_m"] = _finite(ate_rmse(track.poses, truth))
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


# -- revisits: drift over distance, consistency, duplicate walls, loop closures ---------------


def path_lengths(poses: FloatArray) -> FloatArray:
    """Cumulative path length at each pose (0 at the first)."""
    steps = np.hypot(*np.diff(np.asarray(poses, dtype=float)[:, :2], axis=0).T)
    return np.concatenate([[0.0], np.cumsum(steps)])


def rpe_over_distance(
    estimate: FloatArray, reference: FloatArray, distance_m: float = 10.0
) -> dict[str, float | int]:
    """Relative pose error over ``distance_m`` of reference path (Geiger et al.'s KITTI metric
    with one segment length): for every pose i, the first j whose reference path length from
    i reaches ``distance_m``, ε = ⊖δ_ref ⊕ δ_est with δ = ⊖x_i ⊕ x_j. Returns the RMSE of
    |ε_trans| (m) and |ε_rot| (deg) and the number of pairs. Rows with a NaN reference skip."""
    est = np.asarray(estimate, dtype=float)
    ref = np.asarray(reference, dtype=float)
    ok = np.all(np.isfinite(ref), axis=1) & np.all(np.isfinite(est), axis=1)
    est, ref = est[ok], ref[ok]
    nan = {"rpe_trans_m": float("nan"), "rpe_rot_deg": float("nan"), "pairs": 0}
    if est.shape[0] < 2:
        return nan
    s = path_lengths(ref)
    ends = np.searchsorted(s, s + distance_m, side="left")
    trans, rot = [], []
    for i, j in enumerate(ends):
        if j >= s.size:
            break
        err = between(between(ref[i], ref[j]), between(est[i], est[j]))
        trans.append(float(np.hypot(err[0], err[1])))
        rot.append(float(wrap_angle(err[2])))
    if not trans:
        return nan
    return {
        "rpe_trans_m": float(np.sqrt(np.mean(np.square(trans)))),
        "rpe_rot_deg": float(np.rad2deg(np.sqrt(np.mean(np.square(rot))))),
        "pairs": len(trans),
    }


def anchor_to_start(reference: FloatArray, start: FloatArray) -> FloatArray:
    """The reference moved rigidly so that its first valid pose is ``start`` (no fitting: for
    references in another frame than the run, such as GMapping's, whose first pose differs)."""
    ref = np.asarray(reference, dtype=float)
    ok = np.flatnonzero(np.all(np.isfinite(ref), axis=1))
    if ok.size == 0:
        return ref.copy()
    offset = compose(np.asarray(start, dtype=float), inverse(ref[ok[0]])[0])
    out = np.full_like(ref, np.nan)
    for k in ok:
        out[k] = compose(offset, ref[k])
    return out


def anchored_reference_covariance(
    reference: FloatArray, sigma_xy_m: float, sigma_theta_rad: float
) -> FloatArray:
    """Covariance (n, 3, 3) of each pose of a reference anchored at its first valid pose
    (:func:`anchor_to_start`), when every reference pose carries its own independent error
    ("jitter", σ_xy isotropic, σ_θ): the pose's own jitter plus the anchor's, whose heading
    error swings the whole trajectory about the first pose (a lever arm that grows with the
    distance from it). Rows with a NaN reference are NaN."""
    ref = np.asarray(reference, dtype=float)
    out = np.full((len(ref), 3, 3), np.nan)
    ok = np.flatnonzero(np.all(np.isfinite(ref), axis=1))
    if ok.size == 0:
        return out
    offset = ref[ok] - ref[ok[0]]
    # ∂(anchored pose)/∂(anchor's heading) = (−Δy, Δx, −1); its x, y error moves all poses.
    lever = np.column_stack([-offset[:, 1], offset[:, 0], -np.ones(ok.size)])
    own = np.diag([sigma_xy_m**2, sigma_xy_m**2, sigma_theta_rad**2])
    anchor_xy = np.diag([sigma_xy_m**2, sigma_xy_m**2, 0.0])
    cov = own + anchor_xy + sigma_theta_rad**2 * np.einsum("ni,nj->nij", lever, lever)
    cov[0] = 0.0  # the anchor itself is where the run starts, by construction
    out[ok] = cov
    return out


def nees_inside_fraction(
    estimate: FloatArray,
    covariances: FloatArray,
    reference: FloatArray,
    confidence: float = 0.99,
    reference_covariances: FloatArray | None = None,
) -> dict[str, float | int]:
    """Fraction of steps whose pose NEES against the reference is inside the ``confidence``
    χ²(3) bound (unaligned: the reference must be in the run's frame), and the mean NEES.
    ``reference_covariances``: the reference's own error, added to the estimate's (e.g.
    :func:`anchored_reference_covariance`). Steps with a NaN reference or a singular covariance
    do not count."""
    est = np.asarray(estimate, dtype=float)
    cov = np.asarray(covariances, dtype=float)
    ref = np.asarray(reference, dtype=float)
    if reference_covariances is not None:
        cov = cov + np.nan_to_num(np.asarray(reference_covariances, dtype=float))
    ok = np.all(np.isfinite(ref), axis=1) & (np.linalg.det(cov) > 1e-300)
    if not ok.any():
        return {"inside_fraction": float("nan"), "mean_nees": float("nan"), "steps": 0}
    values = nees(pose_errors(est[ok], ref[ok]), cov[ok])
    bound = float(chi2.ppf(confidence, 3))
    return {
        "inside_fraction": float(np.mean(values <= bound)),
        "mean_nees": float(np.mean(values)),
        "steps": int(values.size),
    }


def _extent_interval(extent: FloatArray, direction: FloatArray) -> tuple[float, float]:
    t = np.asarray(extent, dtype=float) @ direction
    return float(t.min()), float(t.max())


def duplicate_walls(
    snapshot: MapSnapshot,
    sigmas: float = 2.0,
    min_overlap_m: float = 0.0,
    floor: tuple[float, float] | None = None,
    joint: bool = False,
) -> list[tuple[int, int]]:
    """Pairs of confirmed line features (ids) that look like two copies of one wall.

    Two lines are copies when their difference (ρ, φ) is within ``sigmas`` standard deviations
    of zero, and their observed extents, projected on the first line, overlap by more than
    ``min_overlap_m``. The difference's covariance is the sum of the two marginal
    covariances, cross-correlations ignored (the default), or with ``joint`` the covariance
    of the difference itself, Pa + Pb − Pab − Pba (the snapshot's ``joint_covariance``): two
    lines mapped from nearby poses share the pose's error, so their separation is known far
    better than either line's place. Optionally a per-axis σ ``floor``² (m, rad) is added so
    that overconfident features cannot hide an obvious copy. Lines whose normals point
    opposite ways (two faces of a thin wall, or ρ ≈ 0) are compared in one chart."""
    if joint and snapshot.joint_covariance is None:
        raise ValueError("duplicate_walls(joint=True) needs a snapshot with joint_covariance")
    is_line = snapshot.kinds == FeatureKind.LINE
    idx = np.flatnonzero(is_line & np.all(np.isfinite(snapshot.extents), axis=(1, 2)))
    out: list[tuple[int, int]] = []
    limit = sigmas**2
    extra = np.zeros((2, 2)) if floor is None else np.diag(np.square(floor))
    for a_pos, a in enumerate(idx):
        rho_a, phi_a = snapshot.values[a]
        direction = line_direction([rho_a, phi_a])
        span_a = _extent_interval(snapshot.extents[a], direction)
        for b in idx[a_pos + 1 :]:
            rho_b, phi_b = snapshot.values[b]
            dphi = float(wrap_angle(phi_b - phi_a))
            sign = 1.0
            if abs(dphi) > np.pi / 2:  # the same line in the other chart: (−ρ, φ + π)
                rho_b, dphi, sign = -rho_b, float(wrap_angle(dphi - np.pi)), -1.0
            diff = np.array([rho_b - rho_a, dphi])
            s = _difference_covariance(snapshot, int(a), int(b), sign, joint) + extra
            try:
                d2 = float(diff @ np.linalg.solve(s, diff))
            except np.linalg.LinAlgError:
                continue
            if d2 > limit:
                continue
            lo_b, hi_b = _extent_interval(snapshot.extents[b], direction)
            overlap = min(span_a[1], hi_b) - max(span_a[0], lo_b)
            if overlap > min_overlap_m:
                out.append((int(snapshot.ids[a]), int(snapshot.ids[b])))
    return out


def _difference_covariance(
    snapshot: MapSnapshot, a: int, b: int, sign: float, joint: bool
) -> FloatArray:
    """Covariance of J·f_b − f_a, J = diag(sign, 1): marginals only, or with the cross terms."""
    if not joint:  # the metric as it always was (the ρφ term's chart sign ignored too)
        return snapshot.covariances[a] + snapshot.covariances[b]
    j = np.diag([sign, 1.0])
    assert snapshot.joint_covariance is not None
    p = snapshot.joint_covariance
    p_ab = p[2 * a : 2 * a + 2, 2 * b : 2 * b + 2]
    cov = snapshot.covariances[a] + j @ snapshot.covariances[b] @ j - p_ab @ j - j @ p_ab.T
    return 0.5 * (cov + cov.T)


def duplicate_fraction(snapshot: MapSnapshot, pairs: list[tuple[int, int]]) -> float:
    """Share of the map's lines that are a redundant copy: lines in duplicate pairs, minus one
    per group of mutually connected copies, over the number of confirmed lines."""
    n_lines = int(np.sum(snapshot.kinds == FeatureKind.LINE))
    if n_lines == 0:
        return 0.0
    parent: dict[int, int] = {}

    def root(i: int) -> int:
        while parent.setdefault(i, i) != i:
            i = parent[i]
        return i

    for a, b in pairs:
        parent[root(a)] = root(b)
    members = set(parent)
    groups = {root(i) for i in members}
    return (len(members) - len(groups)) / n_lines


class LineSightings:
    """Every line sighting of a run, by feature: (step, the segment's end points in the robot
    frame), from each StepOutput's line associations and ``line_sightings`` (creations and
    tentative sightings) — what :func:`reference_duplicates` places with the reference."""

    def __init__(self) -> None:
        self.by_feature: dict[int, list[tuple[int, FloatArray]]] = {}
        self.steps = 0

    def add(self, step: StepOutput) -> None:
        lines = step.observations
        k, self.steps = self.steps, self.steps + 1
        if lines is None or len(lines) == 0:
            return
        pairs = np.concatenate([step.associations.reshape(-1, 2), step.line_sightings])
        for obs, fid in pairs[pairs[:, 0] < len(lines)].tolist():
            self.by_feature.setdefault(int(fid), []).append((k, lines.endpoints[obs].copy()))


def _placed_fit(
    seen: list[tuple[int, FloatArray]], reference: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """A line's sightings placed by the reference poses of their steps: the length-weighted
    total-least-squares line (centroid, unit normal) and the placed end points (2k, 2)."""
    placed, weights = [], []
    for k, ends in seen:
        pose = reference[k] if k < len(reference) else np.full(3, np.nan)
        length = float(np.linalg.norm(ends[1] - ends[0]))
        if not np.all(np.isfinite(pose)) or length <= 0.0:
            continue
        c, s = np.cos(pose[2]), np.sin(pose[2])
        placed.append(ends @ np.array([[c, s], [-s, c]]) + pose[:2])
        weights += [length, length]
    if not placed:
        return None
    points, w = np.concatenate(placed), np.array(weights)
    centre = w @ points / w.sum()
    q = points - centre
    _, vectors = np.linalg.eigh((w[:, None] * q).T @ q)
    return centre, vectors[:, 0], points


def reference_duplicates(
    snapshot: MapSnapshot,
    sightings: dict[int, list[tuple[int, FloatArray]]],
    reference: FloatArray,
    max_separation_m: float = 0.05,
    max_angle_deg: float = 1.0,
) -> list[tuple[int, int]]:
    """Pairs of confirmed lines (ids) that are one physical wall by the reference: each line's
    own sightings (:class:`LineSightings`), placed by the reference poses of their steps
    (``reference`` (K, 3), NaN where unknown) rather than the filter's, fitted as a line; two
    fits within ``max_angle_deg``, whose placed segments overlap along the wall, and less than
    ``max_separation_m`` apart at the middle of the overlap are copies. Unlike
    :func:`duplicate_walls` this does not trust the filter's map or covariance: a copy that
    the filter placed metres from its twin (a revisit not recognized) counts, two walls that
    its σ cannot tell apart do not. Lines with no placeable sighting are left out."""
    ids = snapshot.ids[snapshot.kinds == FeatureKind.LINE]
    fits = {int(i): _placed_fit(sightings.get(int(i), []), reference) for i in ids}
    kept = [(i, f) for i, f in fits.items() if f is not None]
    if len(kept) < 2:
        return []
    normals = np.array([f[1] for _, f in kept])
    aligned = np.abs(normals @ normals.T) >= np.cos(np.deg2rad(max_angle_deg))
    out: list[tuple[int, int]] = []
    for a, b in zip(*np.nonzero(np.triu(aligned, 1)), strict=True):
        (id_a, (centre_a, normal_a, pts_a)), (id_b, (centre_b, normal_b, pts_b)) = kept[a], kept[b]
        along = np.array([-normal_a[1], normal_a[0]])
        t_a, t_b = (pts_a - centre_a) @ along, (pts_b - centre_a) @ along
        lo, hi = max(t_a.min(), t_b.min()), min(t_a.max(), t_b.max())
        if hi <= lo:
            continue
        middle = centre_a + 0.5 * (lo + hi) * along
        if abs(float((middle - centre_b) @ normal_b)) <= max_separation_m:
            out.append((min(id_a, id_b), max(id_a, id_b)))
    return out


class LoopClosureCounter:
    """Associations to a feature last seen more than ``gap_s`` before (a revisit).

    Feed it every step's stamp and the ids of the features the step's observations were paired
    with (StepOutput.associations[:, 1]); ``closures`` counts such associations and ``steps``
    the steps with at least one."""

    def __init__(self, gap_s: float = 30.0) -> None:
        self.gap_s = gap_s
        self.last_seen: dict[int, float] = {}
        self.closures = 0
        self.steps = 0

    def add(self, stamp: float, feature_ids: Iterable[int]) -> int:
        """Count this step's revisits; returns how many of its associations were revisits."""
        found = 0
        for fid in {int(f) for f in feature_ids}:
            last = self.last_seen.get(fid)
            if last is not None and stamp - last > self.gap_s:
                found += 1
            self.last_seen[fid] = stamp
        self.closures += found
        self.steps += int(found > 0)
        return found
