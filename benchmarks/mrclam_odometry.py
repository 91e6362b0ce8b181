"""MRCLAM commanded odometry and sighting errors against Vicon (issue 14): how the MRCLAM noise
model of sources/recommended.py was chosen.

Calibrated on the training robots (``--train``, default 1–3) and checked on the others:

- **Turn.** Over windows of T = 1…40 s (commands delayed by ``--delay``, 0.25 s), the Vicon
  heading change against the commanded one: least squares e_θ = b·T + s·Δθ_cmd gives the turn
  bias b (°/s) and scale 1 + s; the residual's variance, fitted by maximum likelihood as
  q_rot·|rotation| + q_d·distance + q_0, is the random walk of ``motion.theta_variance_*``.
  The z-RMS columns are the residual over its modelled σ per window length (1 is consistent).
- **Speed.** Vicon displacement over 2 s windows against the commanded one: the speed scale,
  and the residual variance per metre (``motion.xy_variance_per_m``).
- **Sightings.** Range / bearing residuals (σ_r = 0.01 + 0.04 r, σ_b 0.6°) of one landmark's
  consecutive sightings: their correlation by time gap, and the fit ρ(Δt) = ρ₀ exp(−Δt/τ) of
  ``points.repeat_*``.

    PYTHONPATH=src python benchmarks/mrclam_odometry.py [--data ../shared/data] [--train 1,2,3]
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np
from scipy.optimize import curve_fit, minimize

WINDOWS_S = (1.0, 2.0, 5.0, 10.0, 20.0, 40.0)
GAP_BINS = (0.0, 0.3, 0.6, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 10.0, 20.0, 40.0)
DEG2 = math.degrees(1.0) ** 2


def _load(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#", ndmin=2)


def dead_reckoning(od: np.ndarray, delay: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, [x, y, θ, path length, |rotation|]) of the commands integrated (arc model)."""
    t = od[:, 0] + delay
    dt = np.diff(t)
    v, w = od[:-1, 1], od[:-1, 2]
    dth = w * dt
    small = np.abs(dth) < 1e-6
    safe = np.where(small, 1.0, dth)
    a = np.where(small, 1.0 - dth**2 / 6.0, np.sin(dth) / safe)
    b = np.where(small, dth / 2.0, (1.0 - np.cos(dth)) / safe)
    th = np.concatenate([[0.0], np.cumsum(dth)])
    dx, dy = v * dt * a, v * dt * b
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    x = np.concatenate([[0.0], np.cumsum(c * dx - s * dy)])
    y = np.concatenate([[0.0], np.cumsum(s * dx + c * dy)])
    dist = np.concatenate([[0.0], np.cumsum(np.abs(v) * dt)])
    rot = np.concatenate([[0.0], np.cumsum(np.abs(dth))])
    return t, np.column_stack([x, y, th, dist, rot])


def _vicon_near(gt: np.ndarray, q: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(gt[:, 0], q), 1, len(gt) - 1)
    return np.minimum(np.abs(gt[i, 0] - q), np.abs(gt[i - 1, 0] - q)) < 0.05


def windows(folder: Path, robot: int, delay: float, length_s: float) -> dict[str, np.ndarray]:
    """Non-overlapping windows with Vicon at both ends: commanded and true motion over each."""
    od = _load(folder / f"Robot{robot}_Odometry.dat")
    gt = _load(folder / f"Robot{robot}_Groundtruth.dat")
    t, dr = dead_reckoning(od, delay)
    start = np.arange(max(t[0], gt[0, 0]) + 1.0, min(t[-1], gt[-1, 0]) - 1.0 - length_s, length_s)
    end = start + length_s
    ok = _vicon_near(gt, start) & _vicon_near(gt, end)
    start, end = start[ok], end[ok]
    heading = np.unwrap(gt[:, 3])

    def at(series: np.ndarray, stamps: np.ndarray, q: np.ndarray) -> np.ndarray:
        return np.interp(q, stamps, series)

    def delta(series: np.ndarray, stamps: np.ndarray) -> np.ndarray:
        return at(series, stamps, end) - at(series, stamps, start)

    true_disp = np.hypot(delta(gt[:, 1], gt[:, 0]), delta(gt[:, 2], gt[:, 0]))
    cmd_disp = np.hypot(delta(dr[:, 0], t), delta(dr[:, 1], t))
    return {
        "T": np.full(len(start), length_s),
        "true_turn": delta(heading, gt[:, 0]),
        "cmd_turn": delta(dr[:, 2], t),
        "dist": delta(dr[:, 3], t),
        "rot": delta(dr[:, 4], t),
        "true_disp": true_disp,
        "cmd_disp": cmd_disp,
    }


def _stack(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def fit_turn(w: dict[str, np.ndarray]) -> tuple[float, float]:
    """(bias rad/s, scale error s): e_θ = b·T + s·Δθ_cmd by least squares."""
    e = w["true_turn"] - w["cmd_turn"]
    a = np.column_stack([w["T"], w["cmd_turn"]])
    b, s = np.linalg.lstsq(a, e, rcond=None)[0]
    return float(b), float(s)


def turn_residual(w: dict[str, np.ndarray], bias: float, scale_error: float) -> np.ndarray:
    return w["true_turn"] - w["cmd_turn"] - bias * w["T"] - scale_error * w["cmd_turn"]


def fit_variance(w: dict[str, np.ndarray], res: np.ndarray) -> np.ndarray:
    """(q_rot rad²/rad, q_dist rad²/m, q_0 rad²) by Gaussian maximum likelihood."""

    def nll(p: np.ndarray) -> float:
        q = np.exp(p)
        v = q[0] * w["rot"] + q[1] * w["dist"] + q[2]
        return float(0.5 * np.sum(np.log(v) + res**2 / v))

    start = np.log([1e-2, 1e-3, 1e-5])
    return np.exp(minimize(nll, start, method="Nelder-Mead", options={"maxiter": 4000}).x)


def _z_rms(w: dict[str, np.ndarray], res: np.ndarray, q: np.ndarray) -> str:
    z = res / np.sqrt(q[0] * w["rot"] + q[1] * w["dist"] + q[2])
    return " | ".join(f"{np.sqrt(np.mean(z[w['T'] == t] ** 2)):.2f}" for t in WINDOWS_S)


def sighting_residuals(folder: Path, robot: int) -> tuple[np.ndarray, ...]:
    """(stamp, subject, z_range, z_bearing) of every landmark sighting with Vicon."""
    barcode_to_subject = {int(b): int(s) for s, b in _load(folder / "Barcodes.dat")}
    landmarks = {int(r[0]): r[1:3] for r in _load(folder / "Landmark_Groundtruth.dat")}
    gt = _load(folder / f"Robot{robot}_Groundtruth.dat")
    me = _load(folder / f"Robot{robot}_Measurement.dat")
    subject = np.array([barcode_to_subject.get(int(b), -1) for b in me[:, 1]])
    keep = np.isin(subject, list(landmarks)) & (me[:, 0] > gt[0, 0]) & (me[:, 0] < gt[-1, 0])
    me, subject = me[keep], subject[keep]
    t = me[:, 0]
    x, y = np.interp(t, gt[:, 0], gt[:, 1]), np.interp(t, gt[:, 0], gt[:, 2])
    th = np.interp(t, gt[:, 0], np.unwrap(gt[:, 3]))
    p = np.array([landmarks[s] for s in subject]).reshape(-1, 2)
    r = np.hypot(p[:, 0] - x, p[:, 1] - y)
    b = np.arctan2(p[:, 1] - y, p[:, 0] - x) - th
    z_r = (me[:, 2] - r) / (0.01 + 0.04 * r)
    z_b = ((me[:, 3] - b + np.pi) % (2 * np.pi) - np.pi) / math.radians(0.6)
    good = (np.abs(z_r) < 5.0) & (np.abs(z_b) < 5.0)  # misread barcodes are not noise samples
    return t[good], subject[good], z_r[good], z_b[good]


def gap_correlations(folder: Path, robots: list[int]) -> list[tuple[float, float, float, int]]:
    """(gap middle s, ρ range, ρ bearing, pairs) of one landmark's consecutive sightings."""
    pairs: dict[int, list[list[float]]] = {k: [[], [], [], []] for k in range(len(GAP_BINS) - 1)}
    for robot in robots:
        t, subject, z_r, z_b = sighting_residuals(folder, robot)
        for s in np.unique(subject):
            idx = np.flatnonzero(subject == s)
            which = np.digitize(np.diff(t[idx]), GAP_BINS) - 1
            for k, acc in pairs.items():
                m = which == k
                for column, values in enumerate(
                    (z_r[idx[:-1]], z_r[idx[1:]], z_b[idx[:-1]], z_b[idx[1:]])
                ):
                    acc[column].extend(values[m])
    out = []
    for k, (r0, r1, b0, b1) in pairs.items():
        if len(r0) > 30:
            mid = 0.5 * (GAP_BINS[k] + GAP_BINS[k + 1])
            rho_r = float(np.corrcoef(r0, r1)[0, 1])
            out.append((mid, rho_r, float(np.corrcoef(b0, b1)[0, 1]), len(r0)))
    return out


def _exp_fit(gaps: list[tuple[float, float, float, int]], column: int) -> tuple[float, float]:
    mid = np.array([g[0] for g in gaps])
    rho = np.array([g[column] for g in gaps])
    n = np.array([g[3] for g in gaps], dtype=float)
    popt, _ = curve_fit(
        lambda t, r0, tau: r0 * np.exp(-t / tau), mid, rho, p0=[0.9, 5.0], sigma=1 / np.sqrt(n)
    )
    return float(popt[0]), float(popt[1])


def _turn_rows(name: str, w: dict[str, np.ndarray], turn: tuple[float, float]) -> str:
    res = turn_residual(w, *turn)
    q = fit_variance(w, res)
    return (
        f"| {name} | {math.degrees(turn[0]):+.3f} | {1 + turn[1]:.3f} | {q[0] * DEG2:.1f} "
        f"| {q[1] * DEG2:.2f} | {q[2] * DEG2:.3f} | {_z_rms(w, res, q)} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=Path(os.environ.get("LINESLAM_DATA", "../shared/data"))
    )
    parser.add_argument("--dataset", default="MRCLAM_Dataset6")
    parser.add_argument("--train", default="1,2,3")
    parser.add_argument("--delay", type=float, default=0.25)
    args = parser.parse_args()
    folder = args.data / "mrclam" / args.dataset
    robots = [r for r in range(1, 6) if (folder / f"Robot{r}_Groundtruth.dat").exists()]
    train = [int(r) for r in args.train.split(",")]
    test = [r for r in robots if r not in train]
    per = {r: _stack([windows(folder, r, args.delay, t) for t in WINDOWS_S]) for r in robots}
    w_train = _stack([per[r] for r in train])
    turn = fit_turn(w_train)
    header = " | ".join(f"z {t:g} s" for t in WINDOWS_S)
    print(f"turn (commands delayed {args.delay} s): bias, scale, residual variance, z-RMS")
    print(f"| robots | bias °/s | turn scale | °²/rad | °²/m | °² | {header} |")
    print("|" + " --- |" * (6 + len(WINDOWS_S)))
    for r in robots:
        print(_turn_rows(f"{r} (own fit)", per[r], fit_turn(per[r])))
    print(_turn_rows(f"{args.train} (fit)", w_train, turn))
    if test:
        w_test = _stack([per[r] for r in test])
        print(_turn_rows(f"{test} with the fit of {args.train}", w_test, turn))
        print(_turn_rows(f"{test} uncalibrated", w_test, (0.0, 0.0)))
    print("\nspeed: Vicon / commanded displacement over 2 s windows, residual variance per m")
    for r in robots:
        w = windows(folder, r, args.delay, 2.0)
        m = w["cmd_disp"] > 0.05
        k = float(np.sum(w["true_disp"][m] * w["cmd_disp"][m]) / np.sum(w["cmd_disp"][m] ** 2))
        res = w["true_disp"][m] - k * w["cmd_disp"][m]
        print(f"robot {r}: scale {k:.3f}, {np.sum(res**2) / np.sum(w['cmd_disp'][m]):.4f} m²/m")
    print("\nsightings: correlation of one landmark's consecutive residuals by time gap")
    for name, group in ((f"train {train}", train), (f"test {test}", test)):
        if not group:
            continue
        gaps = gap_correlations(folder, group)
        (r0, rt), (b0, bt) = _exp_fit(gaps, 1), _exp_fit(gaps, 2)
        print(f"{name}: range ρ0 {r0:.3f} τ {rt:.1f} s; bearing ρ0 {b0:.3f} τ {bt:.1f} s")
        print("  " + " ".join(f"{g:.2g}s: {a:+.2f}/{b:+.2f} (n {n})" for g, a, b, n in gaps))


if __name__ == "__main__":
    main()
