"""Calibrate the motion input's covariance on the development buildings, leave-one-building-out.

    python benchmarks/motion_calibration.py --cache DIR [--model icp] [--out DIR]

Reads what benchmarks/motion_record.py cached (one predict-stage run per building), and prints:

1. BEFORE: the motion input's consistency against the reference with today's covariance —
   the increment NEES (k = 1: mean, share inside the 99% χ²(3) bound), the NEES of its dead
   reckoning over windows of 10 and 50 steps, and of the whole dead reckoning from the start
   (the filter's view with no map: unaligned, anchored at the first pose);
2. the error of the increments against their size and against the matcher's own σ;
3. AFTER: the calibrated model (lineslam.calibration) fitted on the six other buildings,
   evaluated on the held-out one; with and without the reference's own jitter in the NEES;
4. the model fitted on all seven (the values to configure).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

import itertools

from lineslam.calibration import (
    CovarianceModel,
    Fit,
    Windows,
    _nll,
    consistency,
    correspondence_factor,
    fit_model,
    increments,
    make_windows,
    nees_values,
    pose_difference,
)

BUILDINGS = (
    "belgioioso",
    "csail",
    "freiburg-campus",
    "infinite-corridor",
    "orebro",
    "intel",
    "freiburg-079",
)
FIT_WINDOWS = (1, 4, 16, 64)
REPORT_WINDOWS = (10, 50)
VARIANTS: dict[str, dict[str, float]] = {
    "full": {},
    "floor": {"scale": 0.0},
    "scale": {
        "sigma_xy_m": 0.0,
        "xy_per_m": 0.0,
        "sigma_theta_rad": 0.0,
        "theta_per_rad": 0.0,
        "theta_per_m_rad": 0.0,
    },
    "scale+const": {"xy_per_m": 0.0, "theta_per_rad": 0.0, "theta_per_m_rad": 0.0},
}

#: Today's ICP covariance (frontend/icp.py defaults): 4 · H⁻¹ + (5 mm, 0.1°) floors.
ICP_DEFAULT = CovarianceModel(scale=4.0, sigma_xy_m=0.005, sigma_theta_rad=float(np.deg2rad(0.1)))


class Building:
    """One building's cached motion input: increments, raw covariances, reference."""

    def __init__(self, name: str, file: Path, exponent: float = 0.0) -> None:
        """``exponent``: β of (n / 200)^β on the raw covariance (ICP correspondences n)."""
        d = np.load(file)
        self.name = name
        self.u = d["u"]
        factor = correspondence_factor(d["correspondences"], exponent) if exponent else 1.0
        self.raw = d["cov"] * np.reshape(factor, (-1, 1, 1))
        self.u_odom = d["u_odom"]
        self.q_odom = d["q_odom"]
        self.matched = d["matched"]
        self.reference = d["reference"]
        self.ref_u = increments(self.reference)
        self.errors = pose_difference(self.u, self.ref_u)
        # Fallback steps (odometry) carry the odometry's Q, not a Hessian: out of the fit.
        self.fit_raw = np.where(self.matched[:, None, None], self.raw, np.nan)

    def covariances(self, model: CovarianceModel) -> np.ndarray:
        cal = model.apply(np.nan_to_num(self.raw), self.u)
        return np.where(self.matched[:, None, None], cal, self.q_odom)

    def inflation(self, cov: np.ndarray, confidence: float) -> np.ndarray:
        """frontend.icp.disagreement_inflation of each matched step (1 elsewhere)."""
        from lineslam.frontend.icp import disagreement_inflation

        diff = pose_difference(self.u, self.u_odom)
        out = np.ones(len(self.u))
        for k in np.flatnonzero(self.matched):
            out[k] = disagreement_inflation(diff[k], cov[k], self.q_odom[k], confidence)
        return out

    def windows(self, ks: tuple[int, ...]) -> list[Windows]:
        out = []
        for k in ks:
            if len(self.u) >= 3 * k:
                out.append(make_windows(self.u, self.fit_raw, self.reference, k))
        return out


def dead_reckoning_nees(b: Building, cov: np.ndarray, ref_xy: float, ref_th: float) -> np.ndarray:
    """NEES of the whole dead reckoning from the first pose (the reference anchored there, with
    its own jitter as in benchmarks/buildings.py --reference-sigma)."""
    from lineslam.calibration import _compose_rows, _compound_jacobians, relative_poses
    from lineslam.evaluate import anchored_reference_covariance

    n = len(b.u)
    refs = relative_poses(b.reference, np.zeros(n, dtype=np.int64), np.arange(1, n + 1))
    ref_cov = anchored_reference_covariance(np.vstack([np.zeros(3), refs]), ref_xy, ref_th)[1:]
    pose = np.zeros((1, 3))
    p = np.zeros((3, 3))
    out = np.full(n, np.nan)
    for k in range(n):
        j1, j2 = _compound_jacobians(pose, b.u[k : k + 1])
        p = j1[0] @ p @ j1[0].T + j2[0] @ cov[k] @ j2[0].T
        pose = _compose_rows(pose, b.u[k : k + 1])
        e = pose_difference(pose[0], refs[k])
        out[k] = float(e @ np.linalg.solve(p + np.nan_to_num(ref_cov[k]), e))
    return out


def evaluate(
    b: Building, model: CovarianceModel, ref_xy: float, ref_th: float, confidence: float = 0.0
) -> dict[str, Any]:
    """Consistency of the building's motion input under ``model`` (and, with ``confidence``,
    the covariance inflated where match and odometry disagree: frontend.icp)."""
    cov = b.covariances(model)
    factors = b.inflation(cov, confidence) if confidence else np.ones(len(cov))
    cov = cov * factors[:, None, None]
    row: dict[str, Any] = {"building": b.name, "inflated_steps": int(np.sum(factors > 1.0))}
    unit = CovarianceModel(scale=1.0)  # windows compound the step covariances as they are
    for k in (1, *REPORT_WINDOWS):
        w = make_windows(b.u, cov, b.reference, k)
        if w.errors.shape[0] < 3:
            row[f"k{k}"] = row[f"k{k}_ref"] = consistency(np.zeros(0))
            continue
        row[f"k{k}"] = consistency(nees_values(w.errors, w.covariance(unit, 0.0, 0.0)))
        row[f"k{k}_ref"] = consistency(nees_values(w.errors, w.covariance(unit, ref_xy, ref_th)))
    row["dr"] = consistency(dead_reckoning_nees(b, cov, 0.0, 0.0))
    row["dr_ref"] = consistency(dead_reckoning_nees(b, cov, ref_xy, ref_th))
    return row


def error_profile(b: Building, model: CovarianceModel) -> list[dict[str, Any]]:
    """Increment error against step size, and against the matcher's own σ (terciles)."""
    cov = b.covariances(model)
    d = np.hypot(b.ref_u[:, 0], b.ref_u[:, 1])
    turn = np.degrees(np.abs(b.ref_u[:, 2]))
    sd_xy = np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]))
    sd_th = np.degrees(np.sqrt(cov[:, 2, 2]))
    e_xy = np.abs(b.errors[:, :2])
    e_th = np.degrees(np.abs(b.errors[:, 2]))
    rows = []
    for label, key in (("step m", d), ("turn °", turn), ("own σxy m", sd_xy), ("own σθ °", sd_th)):
        edges = np.quantile(key, [0, 1 / 3, 2 / 3, 1])
        for lo, hi in itertools.pairwise(edges):
            sel = (key >= lo) & (key <= hi) & b.matched
            if not sel.any():
                continue
            rows.append(
                {
                    "building": b.name,
                    "by": label,
                    "lo": float(lo),
                    "hi": float(hi),
                    # robust σ per axis (x, y pooled): median |e| / 0.6745
                    "err_xy_m": float(np.median(e_xy[sel]) / 0.6745),
                    "err_th_deg": float(np.median(e_th[sel]) / 0.6745),
                    "own_xy_m": float(np.median(sd_xy[sel])),
                    "own_th_deg": float(np.median(sd_th[sel])),
                    "n": int(sel.sum()),
                }
            )
    return rows


def profile_table(rows: list[dict[str, Any]]) -> str:
    """The increment error (robust σ per axis) against step size, turn and the matcher's own σ."""
    head = (
        "| building | by | tercile | steps | error σ xy mm | own σ xy mm | error σ θ ° |"
        " own σ θ ° |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lo, hi = (1e3 * r["lo"], 1e3 * r["hi"]) if r["by"] == "own σxy m" else (r["lo"], r["hi"])
        lines.append(
            f"| {r['building']} | {r['by'].replace('own σxy m', 'own σxy mm')} |"
            f" {_f(lo)}–{_f(hi)} | {r['n']} | {_f(1e3 * r['err_xy_m'])} |"
            f" {_f(1e3 * r['own_xy_m'])} | {_f(r['err_th_deg'])} | {_f(r['own_th_deg'])} |"
        )
    return "\n".join(lines)


def _f(x: float, digits: int = 3) -> str:
    return "nan" if x != x else f"{x:.{digits}g}"


def nees_table(rows: list[dict[str, Any]], title: str) -> str:
    head = (
        "| building | k=1 mean | k=1 in99 | k=1+ref mean | k=1+ref in99 | k=10 mean | k=10 in99 |"
        " k=10+ref in99 | k=50 mean | k=50 in99 | DR mean | DR in99 | DR+ref in99 | inflated |"
    )
    lines = [f"**{title}**", "", head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                [
                    r["building"],
                    _f(r["k1"]["mean"]),
                    _f(r["k1"]["inside"], 2),
                    _f(r["k1_ref"]["mean"]),
                    _f(r["k1_ref"]["inside"], 2),
                    _f(r["k10"]["mean"]),
                    _f(r["k10"]["inside"], 2),
                    _f(r["k10_ref"]["inside"], 2),
                    _f(r["k50"]["mean"]),
                    _f(r["k50"]["inside"], 2),
                    _f(r["dr"]["mean"]),
                    _f(r["dr"]["inside"], 2),
                    _f(r["dr_ref"]["inside"], 2),
                    str(r["inflated_steps"]),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def fit_table(fits: dict[str, Fit]) -> str:
    head = (
        "| held out | scale | σxy0 mm | σxy/m mm | σθ0 ° | σθ/rad ° | σθ/m ° | ref jitter xy mm |"
        " ref jitter θ ° |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, fit in fits.items():
        m = fit.model
        lines.append(
            "| "
            + " | ".join(
                [
                    name,
                    _f(m.scale),
                    _f(1e3 * m.sigma_xy_m),
                    _f(1e3 * m.xy_per_m),
                    _f(np.degrees(m.sigma_theta_rad)),
                    _f(np.degrees(m.theta_per_rad)),
                    _f(np.degrees(m.theta_per_m_rad)),
                    _f(1e3 * fit.reference_xy_m),
                    _f(np.degrees(fit.reference_theta_rad)),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--model", default="icp")
    parser.add_argument("--buildings", default=",".join(BUILDINGS))
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--correspondence-exponent",
        type=float,
        default=0.0,
        help="β: the calibrated model's Hessian covariance × (n / 200)^β (motion.icp.*)",
    )
    parser.add_argument(
        "--disagreement-confidence",
        type=float,
        default=0.0,
        help="AFTER: also inflate where match and odometry disagree (motion.icp.*, 0: off)",
    )
    parser.add_argument(
        "--variant",
        choices=tuple(VARIANTS),
        default="full",
        help="full model, floor only (no Hessian), or Hessian × scale only",
    )
    parser.add_argument(
        "--no-reference-jitter",
        action="store_true",
        help="fit as if the reference were truth (jitter fixed at 0)",
    )
    args = parser.parse_args()
    names = [n for n in BUILDINGS if n in args.buildings.split(",")]
    files = {n: args.cache / f"{n}-{args.model}.npz" for n in names}
    plain = {n: Building(n, files[n]) for n in names}
    data = {n: Building(n, files[n], args.correspondence_exponent) for n in names}
    fixed = {"reference_xy_m": 0.0, "reference_theta_rad": 0.0} if args.no_reference_jitter else {}
    fixed |= VARIANTS[args.variant]
    before_model = ICP_DEFAULT if args.model == "icp" else CovarianceModel()
    report: list[str] = []

    # Before (and the reference jitter fitted with today's model fixed, for the +ref columns).
    windows = {n: data[n].windows(FIT_WINDOWS) for n in names}
    all_windows = [w for n in names for w in windows[n]]
    for n in names:  # each building counts once, whatever its number of window sets
        for w in windows[n]:
            w.weight = 1.0 / len(windows[n])
    # The reference's jitter is a property of the reference: the BEFORE rows' "+ref" columns
    # use the one fitted jointly with the model on all buildings.
    overall = fit_model(all_windows, fixed=fixed)
    before = [
        evaluate(plain[n], before_model, overall.reference_xy_m, overall.reference_theta_rad)
        for n in names
    ]
    report.append(nees_table(before, f"BEFORE ({args.model}, today's covariance)"))
    profile = [r for n in names for r in error_profile(plain[n], before_model)]

    fits: dict[str, Fit] = {}
    held_nll: dict[str, float] = {}
    after = []
    for held in names:
        train = [w for n in names if n != held for w in windows[n]]
        fit = fit_model(train, fixed=fixed)
        fits[held] = fit
        held_nll[held] = _nll(
            windows[held],
            np.array([*fit.model.vector(), fit.reference_xy_m, fit.reference_theta_rad]),
        )
        after.append(
            evaluate(
                data[held],
                fit.model,
                fit.reference_xy_m,
                fit.reference_theta_rad,
                args.disagreement_confidence,
            )
        )
        print(f"fitted without {held}: {fit}", flush=True)
    fits["(none: all seven)"] = overall
    beta = args.correspondence_exponent
    inflated = (f", × (n/200)^{beta:g}" if beta else "") + (
        f", inflated where match and odometry disagree beyond χ²(3) {args.disagreement_confidence}"
        if args.disagreement_confidence
        else ""
    )
    report.append(
        nees_table(after, f"AFTER ({args.model}, calibrated, each building held out{inflated})")
    )
    report.append("**Fits** (leave-one-building-out; last row on all)\n\n" + fit_table(fits))
    report.append(
        "held-out NLL per building (lower is better; compare variants): "
        + ", ".join(f"{k} {v:.3f}" for k, v in held_nll.items())
        + f"; sum {sum(held_nll.values()):.3f}"
    )
    report.append(
        "**Increment error against step size, turn and the matcher's own σ** (today's covariance;"
        " robust σ = median |e| / 0.6745; the reference's own jitter is in the error)\n\n"
        + profile_table(profile)
    )
    text = "\n\n".join(report)
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        suffix = (
            ("-truthref" if args.no_reference_jitter else "")
            + ("" if args.variant == "full" else f"-{args.variant}")
            + (f"-inflate{args.disagreement_confidence:g}" if args.disagreement_confidence else "")
            + (f"-beta{args.correspondence_exponent:g}" if args.correspondence_exponent else "")
        )
        (args.out / f"{args.model}-calibration{suffix}.md").write_text(text + "\n")
        (args.out / f"{args.model}-calibration{suffix}.json").write_text(
            json.dumps(
                {
                    "before": before,
                    "after": after,
                    "profile": profile,
                    "held_out_nll": held_nll,
                    "fits": {
                        k: {
                            "model": asdict(f.model),
                            "reference_xy_m": f.reference_xy_m,
                            "reference_theta_rad": f.reference_theta_rad,
                            "nll": f.nll,
                        }
                        for k, f in fits.items()
                    },
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
