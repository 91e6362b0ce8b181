"""Can one MRCLAM sighting tell a landmark from its cluster neighbour? (issue 14 diagnosis)

MRCLAM 6's 15 landmarks stand in six clusters of 2–3, 0.15–0.25 m apart, and are seen at a
median range of 3.4–3.7 m. For every landmark sighting (barcode → subject, robots dropped) this
predicts, from the Vicon pose, the range and bearing of every *other* landmark and takes the
smallest Mahalanobis distance d² to the sighting's own landmark under the sensor model
σ_r = σ₀ + k·r, σ_b (benchmarks/mrclam_calibration.py measured σ₀ ≈ 0.02 m, k ≈ 0.045,
σ_b ≈ 0.6°) plus a robot heading uncertainty σ_θ added to the bearing. The table gives the
share of sightings with a neighbour inside the χ²(2) pairing gate (95%: d² < 5.99): those a
single sighting cannot assign, even on a perfect map and a perfect position, for each σ_θ.
It also prints the commanded odometry's heading error against Vicon over 2 s and 10 s windows
(the heading uncertainty the filter accumulates between sightings) and the scans' sizes.

    PYTHONPATH=src python benchmarks/mrclam_separability.py [--data ../shared/data]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from mrclam_calibration import _load

HEADING_SIGMAS_DEG = (0.0, 0.5, 1.0, 2.0)
GATE_95 = 5.991


def neighbour_d2(
    folder: Path, robot: int, sigma_r0: float, per_m: float, sigma_b_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """(k, len(HEADING_SIGMAS_DEG)) smallest d² of another landmark for each sighting, and
    the sightings' stamps."""
    barcode_to_subject = {int(b): int(s) for s, b in _load(folder / "Barcodes.dat")}
    landmarks = {int(r[0]): r[1:3] for r in _load(folder / "Landmark_Groundtruth.dat")}
    ids = np.array(sorted(landmarks))
    where = np.array([landmarks[i] for i in ids])
    gt = _load(folder / f"Robot{robot}_Groundtruth.dat")
    me = _load(folder / f"Robot{robot}_Measurement.dat")
    subject = np.array([barcode_to_subject.get(int(b), -1) for b in me[:, 1]])
    keep = np.isin(subject, ids) & (me[:, 0] >= gt[0, 0]) & (me[:, 0] <= gt[-1, 0])
    me, subject = me[keep], subject[keep]
    x = np.interp(me[:, 0], gt[:, 0], gt[:, 1])
    y = np.interp(me[:, 0], gt[:, 0], gt[:, 2])
    th = np.interp(me[:, 0], gt[:, 0], np.unwrap(gt[:, 3]))
    dx, dy = where[None, :, 0] - x[:, None], where[None, :, 1] - y[:, None]  # (k, L)
    rng = np.hypot(dx, dy)
    bearing = np.arctan2(dy, dx) - th[:, None]
    own = np.searchsorted(ids, subject)
    rows = np.arange(len(me))
    r_own, b_own = rng[rows, own][:, None], bearing[rows, own][:, None]
    sigma_r = sigma_r0 + per_m * r_own
    db = (bearing - b_own + np.pi) % (2 * np.pi) - np.pi
    out = np.empty((len(me), len(HEADING_SIGMAS_DEG)))
    for col, sigma_th in enumerate(HEADING_SIGMAS_DEG):
        sigma_b = np.radians(np.hypot(sigma_b_deg, sigma_th))
        d2 = ((rng - r_own) / sigma_r) ** 2 + (db / sigma_b) ** 2
        d2[rows, own] = np.inf
        out[:, col] = d2.min(axis=1)
    return out, me[:, 0]


def heading_drift(folder: Path, robot: int, delay_s: float, window_s: float) -> float:
    """RMS heading error (degrees) of the integrated commands over windows of ``window_s``."""
    gt = _load(folder / f"Robot{robot}_Groundtruth.dat")
    od = _load(folder / f"Robot{robot}_Odometry.dat")
    t = od[:, 0] + delay_s
    theta = np.concatenate([[0.0], np.cumsum(od[:-1, 2] * np.diff(t))])
    start = np.arange(max(t[0], gt[0, 0]) + 5, min(t[-1], gt[-1, 0]) - window_s - 5, window_s / 2)
    odo = np.interp(start + window_s, t, theta) - np.interp(start, t, theta)
    th_gt = np.unwrap(gt[:, 3])
    vicon = np.interp(start + window_s, gt[:, 0], th_gt) - np.interp(start, gt[:, 0], th_gt)
    return float(np.degrees(np.sqrt(np.mean((odo - vicon) ** 2))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=Path(os.environ.get("LINESLAM_DATA", "../shared/data"))
    )
    parser.add_argument("--dataset", type=int, default=6)
    parser.add_argument("--range-sigma", type=float, default=0.02)
    parser.add_argument("--range-sigma-per-m", type=float, default=0.045)
    parser.add_argument("--bearing-sigma-deg", type=float, default=0.6)
    args = parser.parse_args()
    folder = args.data / "mrclam" / f"MRCLAM_Dataset{args.dataset}"
    heads = " | ".join(f"neighbour in gate, σθ {s:g}°" for s in HEADING_SIGMAS_DEG)
    scans = "scans with 1 / ≥2 landmark sightings"
    print(f"| robot | sightings | {scans} | {heads} | heading error 2 s / 10 s |")
    print("|---" * (4 + len(HEADING_SIGMAS_DEG)) + "|")
    for robot in range(1, 6):
        d2, stamps = neighbour_d2(
            folder, robot, args.range_sigma, args.range_sigma_per_m, args.bearing_sigma_deg
        )
        _, sizes = np.unique(stamps, return_counts=True)
        shares = " | ".join(f"{np.mean(d2[:, c] < GATE_95):.0%}" for c in range(d2.shape[1]))
        drift = [heading_drift(folder, robot, 0.25, w) for w in (2.0, 10.0)]
        print(
            f"| {robot} | {len(d2)} | {np.sum(sizes == 1)} / {np.sum(sizes >= 2)} | {shares} | "
            f"{drift[0]:.1f}° / {drift[1]:.1f}° |"
        )


if __name__ == "__main__":
    main()
