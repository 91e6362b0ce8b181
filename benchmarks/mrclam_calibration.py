"""MRCLAM sensor and odometry against Vicon (issue 14): how the point noise model was chosen.

For every robot of a dataset folder:

- **Sightings vs the surveyed landmarks.** Each landmark sighting (barcode → subject; robots
  dropped) is compared with the range and bearing predicted from the Vicon pose interpolated at
  its stamp (only where Vicon has a sample within 50 ms). Rows by true range: median range
  error, robust σ (1.4826 · MAD), the 95% quantile of |error| and the bearing quantiles. The
  pooled table is what ``source.mrclam_range_sigma_m`` / ``mrclam_range_sigma_per_m`` /
  ``mrclam_bearing_sigma_deg`` are compared with: σ_r = σ₀ + k·r should put 1.96 σ_r near the
  95% column.
- **Command latency.** The commanded (v, ω), delayed by τ and smoothed over 0.5 s, against
  the Vicon rates: the RMS difference for each τ; the smallest is the latency that
  ``source.mrclam_command_delay_s`` would remove.

    PYTHONPATH=src python benchmarks/mrclam_calibration.py [--data ../shared/data]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

RANGE_BINS = [
    (0.5, 1.5),
    (1.5, 2.0),
    (2.0, 2.5),
    (2.5, 3.0),
    (3.0, 3.5),
    (3.5, 4.0),
    (4.0, 5.0),
    (5.0, 7.0),
]
DELAYS = np.round(np.arange(-0.2, 0.61, 0.05), 2)


def _load(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#", ndmin=2)


def sighting_errors(folder: Path, robot: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(true range, range error, bearing error) of every landmark sighting with Vicon."""
    barcode_to_subject = {int(b): int(s) for s, b in _load(folder / "Barcodes.dat")}
    landmarks = {int(r[0]): r[1:3] for r in _load(folder / "Landmark_Groundtruth.dat")}
    gt = _load(folder / f"Robot{robot}_Groundtruth.dat")
    me = _load(folder / f"Robot{robot}_Measurement.dat")
    subject = np.array([barcode_to_subject.get(int(b), -1) for b in me[:, 1]])
    keep = np.isin(subject, list(landmarks)) & (me[:, 0] >= gt[0, 0]) & (me[:, 0] <= gt[-1, 0])
    me, subject = me[keep], subject[keep]
    i = np.searchsorted(gt[:, 0], me[:, 0])
    near = np.minimum(
        np.abs(gt[np.clip(i, 0, len(gt) - 1), 0] - me[:, 0]),
        np.abs(gt[np.clip(i - 1, 0, len(gt) - 1), 0] - me[:, 0]),
    )
    me, subject = me[near < 0.05], subject[near < 0.05]
    x = np.interp(me[:, 0], gt[:, 0], gt[:, 1])
    y = np.interp(me[:, 0], gt[:, 0], gt[:, 2])
    th = np.interp(me[:, 0], gt[:, 0], np.unwrap(gt[:, 3]))
    p = np.array([landmarks[s] for s in subject]).reshape(-1, 2)
    r_true = np.hypot(p[:, 0] - x, p[:, 1] - y)
    b_true = np.arctan2(p[:, 1] - y, p[:, 0] - x) - th
    b_err = (me[:, 3] - b_true + np.pi) % (2 * np.pi) - np.pi
    return r_true, me[:, 2] - r_true, b_err


def latency_rms(folder: Path, robot: int) -> tuple[np.ndarray, np.ndarray]:
    """RMS of (commanded − Vicon) ω and v for each delay in DELAYS (rad/s, m/s)."""
    gt = _load(folder / f"Robot{robot}_Groundtruth.dat")
    od = _load(folder / f"Robot{robot}_Odometry.dat")
    t = np.arange(max(gt[0, 0], od[0, 0]) + 2, min(gt[-1, 0], od[-1, 0]) - 2, 0.05)
    i = np.searchsorted(gt[:, 0], t)
    ok = (gt[np.clip(i, 0, len(gt) - 1), 0] - gt[np.clip(i - 1, 0, len(gt) - 1), 0]) < 0.1
    smooth = np.ones(10) / 10
    th = np.interp(t, gt[:, 0], np.unwrap(gt[:, 3]))
    x, y = np.interp(t, gt[:, 0], gt[:, 1]), np.interp(t, gt[:, 0], gt[:, 2])
    w_v = np.convolve(np.gradient(th, t), smooth, "same")
    v_v = np.convolve(np.hypot(np.gradient(x, t), np.gradient(y, t)), smooth, "same")
    w_rms, v_rms = [], []
    for tau in DELAYS:
        w_c = np.convolve(np.interp(t - tau, od[:, 0], od[:, 2]), smooth, "same")
        v_c = np.convolve(np.interp(t - tau, od[:, 0], od[:, 1]), smooth, "same")
        w_rms.append(np.sqrt(np.mean((w_c - w_v)[ok] ** 2)))
        v_rms.append(np.sqrt(np.mean((v_c - v_v)[ok] ** 2)))
    return np.array(w_rms), np.array(v_rms)


def _range_table(r_true: np.ndarray, r_err: np.ndarray, b_err: np.ndarray) -> list[str]:
    rows = [
        "| true range (m) | n | median error (m) | robust σ (m) | 95% of abs error (m) "
        "| bearing 68% / 95% (°) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    right = np.abs(b_err) < np.radians(5.0)  # a misread barcode is not a noise sample
    for lo, hi in RANGE_BINS:
        s = right & (r_true >= lo) & (r_true < hi)
        if s.sum() < 10:
            continue
        e = r_err[s]
        med = float(np.median(e))
        robust = 1.4826 * float(np.median(np.abs(e - med)))
        q95 = float(np.percentile(np.abs(e - med), 95))
        b68, b95 = np.degrees(np.percentile(np.abs(b_err[s]), [68, 95]))
        rows.append(
            f"| {lo}–{hi} | {s.sum()} | {med:+.3f} | {robust:.3f} | {q95:.3f} "
            f"| {b68:.2f} / {b95:.2f} |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=Path(os.environ.get("LINESLAM_DATA", "../shared/data"))
    )
    parser.add_argument("--dataset", default="MRCLAM_Dataset6")
    args = parser.parse_args()
    folder = args.data / "mrclam" / args.dataset
    pooled: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    latency = ["| robot | best ω delay (s) | best v delay (s) | ω RMS at 0 / best (rad/s) |"]
    latency.append("| --- | --- | --- | --- |")
    for robot in range(1, 6):
        if not (folder / f"Robot{robot}_Groundtruth.dat").exists():
            continue
        errors = sighting_errors(folder, robot)
        pooled.append(errors)
        print(f"\nrobot {robot}")
        print("\n".join(_range_table(*errors)))
        w, v = latency_rms(folder, robot)
        zero = int(np.flatnonzero(DELAYS == 0.0)[0])
        latency.append(
            f"| {robot} | {DELAYS[w.argmin()]:.2f} | {DELAYS[v.argmin()]:.2f} "
            f"| {w[zero]:.3f} / {w.min():.3f} |"
        )
    if not pooled:
        raise SystemExit(f"{folder}: no robot with ground truth")
    print("\nall robots")
    print("\n".join(_range_table(*(np.concatenate(c) for c in zip(*pooled, strict=True)))))
    print("\ncommand latency")
    print("\n".join(latency))


if __name__ == "__main__":
    main()
