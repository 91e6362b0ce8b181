"""Baseline: the dense EKF-SLAM step of PythonRobotics' ``ekf_slam()``, against lineslam's step.

    python benchmarks/dense_ekf_baseline.py [--sizes 100,400] [--repeats 5]

A small re-implementation written from the description of that public example (not copied
from it), keeping what makes it costly — the classic textbook formulation:

* prediction with full-size matrices: G = I + Fxᵀ J Fx (N×N) and P ← Gᵀ P G + Fxᵀ Q Fx;
* association: for every observation, the Mahalanobis distance to *every* landmark, each
  with a full-size H = G_low F (2×N, F the 5×N selector) and S = H P Hᵀ + R;
* update per observation, one at a time: K = P Hᵀ S⁻¹, x ← x + K y, P ← (I − K H) P;
* a new landmark appends a row and a column (np.vstack / np.hstack of P).

Range–bearing point landmarks (as in the example), n landmarks and 5 observations of mapped
ones. lineslam's step (``lineslam.jobs.bench.filter_step_row``: predict, associate, update, augment,
m = 5 line observations + 1 new) is measured in the same run at the same n: the ratio of the
two is what the table shows (issue 13: ≥ 600× at n = 400).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

POSE = 2 + 1
LM = 2


class DenseEkfSlam:
    """State x (3 + 2n) and a dense P, updated the textbook way."""

    def __init__(self, x: np.ndarray, p: np.ndarray, q: np.ndarray, r: np.ndarray, gate: float):
        self.x, self.p, self.q, self.r, self.gate = x, p, q, r, gate

    @property
    def n_landmarks(self) -> int:
        return (self.x.shape[0] - POSE) // LM

    def predict(self, u: np.ndarray, dt: float) -> None:
        """Velocity model (v, ω): only the pose moves, but G is formed N×N."""
        dim = self.x.shape[0]
        fx = np.hstack([np.eye(POSE), np.zeros((POSE, dim - POSE))])
        theta = self.x[2]
        self.x[0] += u[0] * dt * math.cos(theta)
        self.x[1] += u[0] * dt * math.sin(theta)
        self.x[2] += u[1] * dt
        jf = np.array(
            [
                [0.0, 0.0, -dt * u[0] * math.sin(theta)],
                [0.0, 0.0, dt * u[0] * math.cos(theta)],
                [0.0, 0.0, 0.0],
            ]
        )
        g = np.eye(dim) + fx.T @ jf @ fx
        self.p = g.T @ self.p @ g + fx.T @ self.q @ fx

    def _jacobian(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Predicted (range, bearing) of landmark i and its full-size H (2×N)."""
        dim = self.x.shape[0]
        lm = self.x[POSE + LM * i : POSE + LM * (i + 1)]
        delta = lm - self.x[:2]
        q = float(delta @ delta)
        sq = math.sqrt(q)
        z = np.array([sq, math.atan2(delta[1], delta[0]) - self.x[2]])
        g = (
            np.array(
                [
                    [-sq * delta[0], -sq * delta[1], 0.0, sq * delta[0], sq * delta[1]],
                    [delta[1], -delta[0], -q, -delta[1], delta[0]],
                ]
            )
            / q
        )
        f = np.zeros((5, dim))
        f[:3, :3] = np.eye(3)
        f[3:, POSE + LM * i : POSE + LM * (i + 1)] = np.eye(2)
        return z, g @ f

    def _innovation(self, z: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        zp, h = self._jacobian(i)
        y = z - zp
        y[1] = (y[1] + math.pi) % (2 * math.pi) - math.pi
        s = h @ self.p @ h.T + self.r
        return y, s, h

    def _augment(self, z: np.ndarray) -> None:
        theta = self.x[2] + z[1]
        lm = self.x[:2] + z[0] * np.array([math.cos(theta), math.sin(theta)])
        dim = self.x.shape[0]
        self.x = np.hstack([self.x, lm])
        self.p = np.vstack(
            [
                np.hstack([self.p, np.zeros((dim, LM))]),
                np.hstack([np.zeros((LM, dim)), np.eye(LM)]),
            ]
        )

    def update(self, observations: np.ndarray) -> None:
        """Nearest neighbour over all landmarks, then one dense update per observation."""
        for z in observations:
            d2 = []
            for i in range(self.n_landmarks):
                y, s, _ = self._innovation(z, i)
                d2.append(float(y @ np.linalg.inv(s) @ y))
            d2.append(self.gate)
            best = int(np.argmin(d2))
            if best == self.n_landmarks:
                self._augment(z)
            y, s, h = self._innovation(z, best)
            k = self.p @ h.T @ np.linalg.inv(s)
            self.x = self.x + k @ y
            self.p = (np.eye(self.x.shape[0]) - k @ h) @ self.p

    def step(self, u: np.ndarray, dt: float, observations: np.ndarray) -> None:
        self.predict(u, dt)
        self.update(observations)


def dense_map(n: int, rng: np.random.Generator) -> DenseEkfSlam:
    """n landmarks around the robot, mapped with correlated uncertainty."""
    pts = rng.uniform(-30.0, 30.0, (n, 2))
    x = np.concatenate([np.zeros(3), pts.ravel()])
    a = rng.normal(size=(x.shape[0], x.shape[0])) * 1e-3
    p = a @ a.T + 1e-4 * np.eye(x.shape[0])
    q = np.diag([0.1, 0.1, np.deg2rad(1.0)]) ** 2
    r = np.diag([0.1, np.deg2rad(1.0)]) ** 2
    return DenseEkfSlam(x, p, q, r, gate=2.0)


def observations_of(slam: DenseEkfSlam, which: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = []
    for i in which:
        z, _ = slam._jacobian(int(i))
        out.append(z + rng.normal(size=2) * [0.05, 0.005])
    return np.array(out)


def compare(n: int, repeats: int, seed: int = 0) -> dict[str, Any]:
    from lineslam.jobs.bench import filter_step_row

    rng = np.random.default_rng(seed)
    base = dense_map(n, rng)
    u, dt = np.array([1.0, 0.1]), 0.1
    z = observations_of(base, rng.choice(n, 5, replace=False), rng)
    times, walls = [], []
    for _ in range(repeats):
        slam = DenseEkfSlam(base.x.copy(), base.p.copy(), base.q, base.r, base.gate)
        w0, t0 = time.perf_counter(), time.process_time()
        slam.step(u, dt, z)
        times.append(time.process_time() - t0)
        walls.append(time.perf_counter() - w0)
    # CPU time, the clock filter_step_row uses: on a shared machine wall time also counts
    # the time other processes hold the core (the wall figure is shown for reference).
    dense_ms = float(np.median(times) * 1e3)
    row = filter_step_row(n, repeats=max(30, repeats))
    return {
        "n": n,
        "N": 3 + 2 * n,
        "dense_step_ms": dense_ms,
        "dense_wall_ms": float(np.median(walls) * 1e3),
        "lineslam_step_ms": row["step_ms"],
        "speedup": dense_ms / row["step_ms"],
        "target_ratio": dense_ms / row["step_ms"] / 600.0,
    }


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="400")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rows = [compare(int(s), args.repeats) for s in args.sizes.split(",")]
    table = Table(title="dense textbook EKF-SLAM step vs lineslam, 5 observations (median CPU ms)")
    for col in rows[0]:
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(*[f"{v:.3f}" if isinstance(v, float) else str(v) for v in r.values()])
    Console().print(table)


if __name__ == "__main__":
    main()
